"""Process supervision for `promptservo up`: start, prefix logs, readiness, clean stop."""

from __future__ import annotations

import io
import os
import signal
import sys
import threading
import time
from pathlib import Path

import pytest

from services.launcher.supervisor import ProcessSpec, StartupError, Supervisor, port_open

pytestmark = pytest.mark.timeout(60)
PY = sys.executable


def child(code: str) -> list[str]:
    return [PY, "-u", "-c", code]


SERVE = """
import signal, sys, time
signal.signal(signal.SIGTERM, lambda *a: (print("bye", flush=True), sys.exit(0)))
print("hello from", sys.argv[0], flush=True)
while True:
    time.sleep(0.05)
"""


def test_logs_are_prefixed_and_stop_terminates_cleanly() -> None:
    sink = io.StringIO()
    sup = Supervisor(sink, grace_s=5.0)
    sup.start(ProcessSpec("alpha", child(SERVE)))
    sup.start(ProcessSpec("beta", child(SERVE)))
    sup.wait_ready(10)
    deadline = time.monotonic() + 10
    while sink.getvalue().count("hello") < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    codes = sup.stop()
    assert codes == {"alpha": 0, "beta": 0}
    text = sink.getvalue()
    assert "[alpha] hello from -c" in text and "[beta] hello from -c" in text
    assert "[alpha] bye" in text and "[beta] bye" in text


def test_each_child_has_its_own_process_group() -> None:
    sup = Supervisor(io.StringIO())
    sup.start(ProcessSpec("a", child(SERVE)))
    try:
        pid = sup.pid("a")
        assert os.getpgid(pid) == pid != os.getpgid(0)
    finally:
        sup.stop()


def test_stragglers_are_killed_after_the_grace_period() -> None:
    stubborn = "import signal, time\nsignal.signal(signal.SIGTERM, signal.SIG_IGN)\n"
    stubborn += "print('up', flush=True)\nwhile True: time.sleep(0.05)\n"
    sink = io.StringIO()
    sup = Supervisor(sink, grace_s=0.5)
    sup.start(ProcessSpec("mule", child(stubborn)))
    deadline = time.monotonic() + 10
    while "[mule] up" not in sink.getvalue() and time.monotonic() < deadline:
        time.sleep(0.05)
    t0 = time.monotonic()
    codes = sup.stop()
    assert codes["mule"] == -signal.SIGKILL
    assert time.monotonic() - t0 < 5
    assert "killing it" in sink.getvalue()


def test_a_child_that_exits_early_is_named_with_its_last_lines() -> None:
    sup = Supervisor(io.StringIO())
    sup.start(ProcessSpec("ok", child(SERVE)))
    bad = "import sys\nprint('loading model')\nprint('no model at /x', flush=True)\nsys.exit(3)"
    sup.start(ProcessSpec("broken", child(bad), ready=lambda: False))
    try:
        with pytest.raises(StartupError) as exc:
            sup.wait_ready(10)
        msg = str(exc.value)
        assert msg.startswith("broken exited with status 3 before it was ready")
        assert "no model at /x" in msg and "loading model" in msg
    finally:
        sup.stop()


def test_readiness_timeout_names_the_child_that_did_not_come_up() -> None:
    sup = Supervisor(io.StringIO())
    sup.start(ProcessSpec("fast", child(SERVE)))
    sup.start(ProcessSpec("slow", child(SERVE), ready=lambda: False))
    try:
        t0 = time.monotonic()
        with pytest.raises(StartupError, match=r"slow did not come up within 0.5 s"):
            sup.wait_ready(0.5)
        assert time.monotonic() - t0 < 3
    finally:
        sup.stop()


def test_readiness_probe_and_watch_report_a_dying_child(tmp_path: Path) -> None:
    flag = tmp_path / "ready"
    code = f"import pathlib, time\ntime.sleep(0.3)\npathlib.Path({str(flag)!r}).touch()\n"
    code += "time.sleep(0.5)\nraise SystemExit(4)\n"
    sup = Supervisor(io.StringIO())
    sup.start(ProcessSpec("svc", child(code), ready=flag.exists))
    try:
        sup.wait_ready(10)
        gone = sup.watch(threading.Event(), poll_s=0.05)
        assert gone == ("svc", 4)
    finally:
        sup.stop()


def test_watch_returns_when_stopped() -> None:
    sup = Supervisor(io.StringIO())
    sup.start(ProcessSpec("svc", child(SERVE)))
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    try:
        assert sup.watch(stop, poll_s=0.05) is None
    finally:
        sup.stop()


def test_start_failure_and_duplicate_names_are_clear() -> None:
    sup = Supervisor(io.StringIO())
    with pytest.raises(StartupError, match="cannot start ghost"):
        sup.start(ProcessSpec("ghost", ["/nonexistent/binary"]))
    sup.start(ProcessSpec("a", child(SERVE)))
    try:
        with pytest.raises(ValueError, match="already started"):
            sup.start(ProcessSpec("a", child(SERVE)))
    finally:
        sup.stop()


def test_port_open() -> None:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert port_open("127.0.0.1", port)
    assert not port_open("127.0.0.1", port)
