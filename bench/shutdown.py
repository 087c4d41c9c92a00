"""How long each service takes to exit after SIGTERM, with a router beside it.

    python bench/shutdown.py [--services segmenter,composer,servo,sim,gateway] [--runs 3]
                             [--kill-router] [--json]

Starts a router and one service at a time as separate processes (loopback, multicast off),
waits until the service's liveliness token is on the bus, then sends it SIGTERM (and the router
too with ``--kill-router``, as ``docker compose down`` or a supervisor stopping everything at
once does) and times the exit. Docker gives a container 10 s before SIGKILL; the services'
own watchdog (``SHUTDOWN_DEADLINE_S``) dumps their stacks and exits 1 at 8 s.

Reports per service: the exit statuses and the median / max seconds from SIGTERM to exit.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.bus.runtime.liveliness import live_instances  # noqa: E402
from services.bus.session import BusSettings, open_session  # noqa: E402

SERVICES = ("segmenter", "composer", "servo", "sim", "gateway")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def spawn(argv: list[str]) -> tuple[subprocess.Popen[bytes], list[str]]:
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=ROOT, start_new_session=True
    )
    lines: list[str] = []

    def pump() -> None:
        assert proc.stdout is not None
        for raw in proc.stdout:
            lines.append(raw.decode(errors="replace").rstrip())

    threading.Thread(target=pump, daemon=True).start()
    return proc, lines


def one_run(service: str, kill_router: bool) -> tuple[int, float, list[str]]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    bus = ["--connect", endpoint, "--mode", "client", "--no-multicast", "--connect-wait", "30"]
    router, _ = spawn([sys.executable, "-m", "services", "router", "--listen", endpoint,
                       "--no-multicast"])  # fmt: skip
    instance = f"{service}-bench"
    tmp = tempfile.mkdtemp(prefix=f"shutdown-{service}-")
    command = {
        "sim": ["sim", "serve", "--robots", "1", "--out", tmp],
        "gateway": ["gateway", "--port", str(free_port()), "--no-auth", "--db", f"{tmp}/gw.db"],
    }.get(service, [service])
    proc, lines = spawn([sys.executable, "-m", "services", *command, "--instance", instance, *bus])
    session = None
    try:
        deadline = time.monotonic() + 90
        while True:
            if proc.poll() is not None:
                raise SystemExit(f"{service} exited {proc.returncode}:\n" + "\n".join(lines[-20:]))
            if time.monotonic() > deadline:
                raise SystemExit(f"{service} never came up:\n" + "\n".join(lines[-20:]))
            try:
                if session is None:
                    session = open_session(BusSettings(mode="client", connect=(endpoint,),
                                                       multicast=False))  # fmt: skip
                if instance in live_instances(session, service):
                    break
            except Exception:  # the router is not listening yet
                time.sleep(0.2)
            time.sleep(0.2)
        time.sleep(1.0)  # let it settle into its loop
        t0 = time.monotonic()
        os.killpg(proc.pid, signal.SIGTERM)
        if kill_router:
            os.killpg(router.pid, signal.SIGTERM)
        try:
            code = proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            code = proc.wait()
        return code, time.monotonic() - t0, lines
    finally:
        if session is not None:
            session.close()
        for p in (proc, router):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
        shutil.rmtree(tmp, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--services", default=",".join(SERVICES), help="comma-separated (all five)")
    ap.add_argument("--runs", type=int, default=3, help="stops per service (3)")
    ap.add_argument("--kill-router", action="store_true", help="SIGTERM the router at once too")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of a table")
    args = ap.parse_args()
    names = [s.strip() for s in args.services.split(",") if s.strip()]
    for name in names:
        if name not in SERVICES:
            ap.error(f"unknown service {name!r}: pick from {', '.join(SERVICES)}")
    out: dict[str, dict[str, object]] = {}
    for name in names:
        codes, times = [], []
        for _ in range(args.runs):
            code, took, lines = one_run(name, args.kill_router)
            codes.append(code)
            times.append(took)
            if code != 0:
                print(f"{name} exited {code}; its last lines:", *lines[-30:], sep="\n",
                      file=sys.stderr)  # fmt: skip
        out[name] = {
            "codes": codes,
            "median_s": round(statistics.median(times), 2),
            "max_s": round(max(times), 2),
        }
        if not args.json:
            print(f"{name:10s} exit {codes}  median {out[name]['median_s']:.2f} s  "
                  f"max {out[name]['max_s']:.2f} s", flush=True)  # fmt: skip
    if args.json:
        print(json.dumps({"kill_router": args.kill_router, "runs": args.runs, "services": out}))
    return 0 if all(c == 0 for v in out.values() for c in v["codes"]) else 1  # type: ignore[attr-defined]


if __name__ == "__main__":
    raise SystemExit(main())
