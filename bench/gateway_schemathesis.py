"""Schemathesis against the REST gateway: every phase, every check, on the in-memory bus.

    python bench/gateway_schemathesis.py [--max-examples 600] [--seed 1] [--report DIR]

The gateway app (auth on, rate limit off) runs under uvicorn in this process on a free loopback
port, over an :class:`~services.gateway.bus.InMemoryBus` that stands in for the services: the
segmenter, composer and servo are live, two robots keep sending joint states, and a stand-in
segmenter answers ``POST /v1/segment``. ``schemathesis run`` then drives the OpenAPI schema with
the phases examples, coverage, fuzzing and stateful and ``--checks all``. It prints
schemathesis's summary and exits with its status (0: no failure); tests/test_gateway_schema.py
runs a small version in CI and docs/reliability.md has the measured full run.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

KEY = "schemathesis-key-0123456789abcdef"
ROBOTS = ("robot-0", "robot-1")
PHASES = "examples,coverage,fuzzing,stateful"
EXCLUDED_CHECKS: dict[str, str] = {
    "positive_data_acceptance": (
        "whether a schema-valid request may succeed depends on state the schema cannot hold: "
        "POST /v1/tasks needs `robot` to name a connected robot (and may omit it only while "
        "exactly one is connected), and POST /v1/segment needs the prompt in the form or in "
        "?prompt=, a rule across body and query that OpenAPI cannot state; both answer a 422 "
        "naming the field. Every other check, negative_data_rejection included, stays on"
    ),
    "use_after_free": (
        "DELETE /v1/tasks/{id} cancels a task, it does not delete its record: the task stays "
        "readable, in state cancelled, as docs/api.md documents (a 404 would lose its outcome)"
    ),
}
EXCLUDED_PATHS: dict[str, str] = {
    "/v1/robots/{robot}/stream": (
        "a Server-Sent Events stream that lasts max_s seconds (up to an hour) by design; every "
        "generated request would hold a worker until the request timeout. Its 422s, 404s and "
        "401s are covered by tests/test_gateway_hardening.py and tests/test_dashboard.py"
    ),
}
"""Checks left out of ``--checks all``, each with the reason (docs/reliability.md repeats it)."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def serve_gateway() -> Iterator[str]:
    """The gateway on a free port, its robots kept connected; yields its base URL."""
    import uvicorn

    from services.bus.messages import JointState, SegmentReply, SegmentRequest
    from services.gateway.app import create_app
    from services.gateway.bus import InMemoryBus
    from services.gateway.security import SecuritySettings

    bus = InMemoryBus()
    for service in ("segmenter", "composer", "servo"):
        bus.set_instances(service, f"{service}-0")

    def segment(req: SegmentRequest) -> SegmentReply:
        return SegmentReply(
            frame_id=1,
            request_frame_id=req.frame_id,
            prob=np.ascontiguousarray(req.image[..., 0]),
            prompt=req.prompt,
            segmenter="segmenter-0",
            latency_ms=1.0,
        )

    bus.serve_segment("segmenter-0", segment)
    stop = threading.Event()

    def see() -> None:
        for i, robot in enumerate(ROBOTS):
            bus.see_joints(JointState(robot=robot, frame_id=i, q=np.zeros(3)))

    def joints() -> None:
        while not stop.wait(0.5):
            see()

    see()  # once at once, then twice a second
    threading.Thread(target=joints, daemon=True).start()
    security = SecuritySettings(api_keys=(KEY,), rate_limit=None)
    app = create_app(bus, security=security, db=":memory:")
    port = free_port()
    config = uvicorn.Config(app, host="127.0.0.1", port=port, log_level="error")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline:
            raise RuntimeError("the gateway did not start within 30 s")
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        stop.set()
        server.should_exit = True
        thread.join(15)


def schemathesis_argv(base: str, max_examples: int, seed: int, report: Path | None) -> list[str]:
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent)) or "schemathesis"
    argv = [exe, "run", f"{base}/openapi.json", "--phases", PHASES, "--checks", "all"]
    if EXCLUDED_CHECKS:
        argv += ["--exclude-checks", ",".join(EXCLUDED_CHECKS)]
    for path in EXCLUDED_PATHS:
        argv += ["--exclude-path", path]
    argv += ["-n", str(max_examples), "--seed", str(seed), "-H", f"Authorization: Bearer {KEY}"]
    argv += ["--continue-on-failure", "--workers", "1", "--request-timeout", "30"]
    argv += ["--suppress-health-check", "all", "--warnings", "off"]
    if report is not None:
        argv += ["--report", "ndjson", "--report-dir", str(report.resolve())]
    return argv


def run(
    max_examples: int, seed: int, report: Path | None = None, *, capture: bool = True
) -> tuple[int, str, float]:
    """``(exit status, schemathesis output, seconds)`` of one run (output "" unless captured)."""
    with serve_gateway() as base, tempfile.TemporaryDirectory() as scratch:
        t0 = time.perf_counter()
        proc = subprocess.run(  # in a scratch folder: schemathesis keeps a cache in its cwd
            schemathesis_argv(base, max_examples, seed, report),
            capture_output=capture,
            text=True,
            timeout=3600,
            cwd=scratch,
        )
        out = (proc.stdout or "") + (proc.stderr or "")
        return proc.returncode, out, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--max-examples", type=int, default=600, help="per operation and phase (600)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--report", type=Path, default=None, help="write an NDJSON report here")
    args = p.parse_args(argv)
    code, _, seconds = run(args.max_examples, args.seed, args.report, capture=False)
    print(f"schemathesis exit status {code} after {seconds:.1f} s")
    for what, why in {**EXCLUDED_CHECKS, **EXCLUDED_PATHS}.items():
        print(f"left out: {what}: {why}")
    return code


if __name__ == "__main__":
    sys.exit(main())
