#!/usr/bin/env python3
"""Print one JSON line per mask on the bus: when it arrived, for which robot, from which
segmenter instance. compose-test's fault checks (deploy/faults/run_faults.py) run it in a
promptservo container joined to the router like any service (here: the ``monitor`` identity
of deploy/zenoh/, which may subscribe to masks) and measure from it how long masks stop
flowing after a fault.

Usage: ``python mask_probe.py [BUS FLAGS]``, e.g. ``--zenoh-config
deploy/zenoh/client-monitor.json5 --connect tls/router:7447 --connect-wait 60``. A line
``{"ready": true}`` comes first, once the subscriber is declared; it runs until SIGTERM.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from services.bus import keys
from services.bus.messages import MaskFrame, decode
from services.bus.runtime import install_signal_handlers
from services.bus.session import BusSettings, add_bus_arguments, open_session


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    add_bus_arguments(parser)
    args = parser.parse_args(argv)
    stop = install_signal_handlers()
    lock = threading.Lock()

    def emit(record: dict[str, object]) -> None:
        with lock:
            sys.stdout.write(json.dumps(record) + "\n")
            sys.stdout.flush()

    def on_mask(sample: object) -> None:
        t = time.time()
        try:
            mask = decode(sample.payload.to_bytes(), MaskFrame)  # type: ignore[attr-defined]
        except Exception as exc:  # a bad message is reported, not fatal
            emit({"t": t, "key": str(sample.key_expr), "error": str(exc)})  # type: ignore[attr-defined]
            return
        emit(
            {
                "t": t,
                "key": str(sample.key_expr),
                "segmenter": mask.segmenter,
                "task": mask.task_id,
                "frame": mask.source_frame_id,
            }
        )

    session = open_session(BusSettings.from_args(args))
    try:
        sub = session.declare_subscriber(f"{keys.ROBOTS}/*/mask", on_mask)
        emit({"ready": True, "t": time.time()})
        while not stop.wait(0.5):
            pass
        sub.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
