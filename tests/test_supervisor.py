"""Process supervision for `promptservo up`: start, prefix logs, readiness, clean stop."""

from __future__ import annotations

import contextlib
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


# ------------------------------------------------------------------------------ restarts


def test_restart_policy_doubles_up_to_its_cap() -> None:
    from services.launcher.supervisor import RestartPolicy

    p = RestartPolicy(initial_s=0.5, factor=2.0, max_s=3.0)
    assert [p.delay(n) for n in (1, 2, 3, 4, 9)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    with pytest.raises(ValueError):
        RestartPolicy(initial_s=0)


def test_a_dead_child_is_restarted_with_backoff_and_reported(tmp_path: Path) -> None:
    """A child that dies at once is started again, later each time; the others keep running;
    every exit and restart is in the log and in the statuses handed to the callback."""
    from services.launcher.supervisor import ChildStatus, RestartPolicy

    count = tmp_path / "starts"
    code = f"import pathlib\np = pathlib.Path({str(count)!r})\n"
    code += "p.write_text(p.read_text() + 'x' if p.exists() else 'x')\nraise SystemExit(3)\n"
    sink = io.StringIO()
    sup = Supervisor(sink)
    sup.start(ProcessSpec("flaky", child(code)))
    sup.start(ProcessSpec("steady", child(SERVE)))
    steady_pid = sup.pid("steady")
    reports: list[list[ChildStatus]] = []
    stop = threading.Event()
    policy = RestartPolicy(initial_s=0.2, factor=2.0, max_s=0.8, stable_s=30)
    t = threading.Timer(3.0, stop.set)
    t.start()
    try:
        sup.supervise(stop, policy, on_change=reports.append, poll_s=0.02)
    finally:
        sup.stop()
    starts = len(count.read_text())
    # 0.2 + 0.4 + 0.8 + 0.8 ... within 3 s: 4 or 5 starts, never a tight loop
    assert 3 <= starts <= 6, starts
    last = {s.name: s for s in reports[-1]}
    # the last restart may be stopped before it wrote its mark
    assert last["flaky"].restarts in (starts - 1, starts) and last["flaky"].last_exit_code == 3
    assert last["steady"].restarts == 0 and last["steady"].pid == steady_pid
    text = sink.getvalue()
    assert "[up] flaky" in text and "exited with status 3" in text
    assert "restarted flaky (restart #1" in text
    assert "restart #2 in 0.4 s" in text and "in 0.8 s" in text
    assert all(s.to_json()["name"] for s in reports[-1])


def test_a_restarted_child_is_reported_live_again(tmp_path: Path) -> None:
    from services.launcher.supervisor import RestartPolicy

    sink = io.StringIO()
    sup = Supervisor(sink)
    sup.start(ProcessSpec("svc", child(SERVE), ready=lambda: True))
    sup.wait_ready(10)
    stop = threading.Event()
    # supervise from this thread (it started the child: see deathsig); kill from a timer
    killer = threading.Timer(0.3, lambda: os.kill(sup.pid("svc"), signal.SIGKILL))
    killer.start()
    threading.Timer(2.5, stop.set).start()
    try:
        sup.supervise(stop, RestartPolicy(initial_s=0.1), poll_s=0.02)
    finally:
        sup.stop()
    text = sink.getvalue()
    assert "exited with status -9" in text and "svc is live again" in text


def test_children_die_with_the_supervisor_even_on_sigkill(tmp_path: Path) -> None:
    """PR_SET_PDEATHSIG: SIGKILL the supervising process; its child goes at once."""
    if not sys.platform.startswith("linux"):
        pytest.skip("parent-death signals are Linux-only")
    pidfile = tmp_path / "pid"
    code = (
        "import io, sys, time\n"
        "from services.launcher.supervisor import ProcessSpec, Supervisor\n"
        "sup = Supervisor(io.StringIO())\n"
        f"sup.start(ProcessSpec('c', [sys.executable, '-c', 'import time; time.sleep(120)']))\n"
        f"open({str(pidfile)!r}, 'w').write(str(sup.pid('c')))\n"
        "time.sleep(120)\n"
    )

    _child_dies_with_its_killed_parent(code, pidfile)


def test_a_command_behind_dying_with_this_process_dies_with_its_starter(tmp_path: Path) -> None:
    """What the tests that start `up` use, so a pytest killed mid-run leaves no stack behind."""
    if not sys.platform.startswith("linux"):
        pytest.skip("parent-death signals are Linux-only")

    from services.launcher.deathsig import dying_with_this_process

    assert dying_with_this_process(["x"])[-1] == "x"
    pidfile = tmp_path / "pid"
    code = (
        "import subprocess, sys, time\n"
        "from services.launcher.deathsig import dying_with_this_process\n"
        "p = subprocess.Popen(dying_with_this_process([sys.executable, '-c', "
        "'import time; time.sleep(120)']))\n"
        f"open({str(pidfile)!r}, 'w').write(str(p.pid))\n"
        "time.sleep(120)\n"
    )
    _child_dies_with_its_killed_parent(code, pidfile, settle_s=0.3)  # past prctl and exec


def _child_dies_with_its_killed_parent(code: str, pidfile: Path, settle_s: float = 0.0) -> None:
    """Run ``code`` (which starts a child and writes its pid to ``pidfile``), SIGKILL it, and
    check that the child is gone within 5 s."""
    import subprocess

    parent = subprocess.Popen([PY, "-c", code], cwd=Path(__file__).resolve().parents[1])
    try:
        deadline = time.monotonic() + 20
        while not (pidfile.exists() and pidfile.read_text()) and time.monotonic() < deadline:
            time.sleep(0.05)
        pid = int(pidfile.read_text())
        time.sleep(settle_s)
        os.kill(pid, 0)  # alive
        parent.kill()
        parent.wait(5)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            try:
                os.kill(pid, 0)
            except ProcessLookupError:
                break
            with contextlib.suppress(ChildProcessError):
                os.waitpid(pid, os.WNOHANG)
            time.sleep(0.02)
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    finally:
        parent.kill()
