"""A service that hangs while shutting down says where, and still ends.

``install_signal_handlers`` arms a faulthandler watchdog on the first SIGTERM and prints every
thread's stack on SIGUSR1; the supervisor asks a straggler for its stacks before SIGKILL.
Each child here is a real process: the point is what a hung native call or exit does.
"""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import IO

import pytest

from services.bus.runtime.lifecycle import STACK_DUMP_SIGNAL, ShutdownFlag
from services.launcher.supervisor import STACK_DUMP_SIGNAL as SUPERVISOR_DUMP_SIGNAL
from services.launcher.supervisor import ProcessSpec, Supervisor

pytestmark = pytest.mark.timeout(60)
ROOT = Path(__file__).resolve().parents[1]

PRELUDE = f"""
import atexit, sys, time
sys.path.insert(0, {str(ROOT)!r})
from services.bus.runtime.lifecycle import install_signal_handlers
"""


def spawn(body: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-u", "-c", PRELUDE + body],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    return proc


def test_a_sigterm_that_lands_inside_the_loops_wait_never_deadlocks_it() -> None:
    """The main loop spends nearly all its time inside ``stop.wait(0)``. With a
    ``threading.Event`` behind the flag, a handler that set it there took the lock that the
    interrupted ``wait`` held: 5 of 12 such children hung. Eight must all stop."""
    body = (
        "stop = install_signal_handlers(deadline_s=None)\n"
        "print('ready', flush=True)\n"
        "while not stop.wait(0):\n"
        "    pass\n"
        "print('stopped', flush=True)\n"
    )
    procs = [spawn(body) for _ in range(8)]
    time.sleep(0.3)
    for proc in procs:
        proc.send_signal(signal.SIGTERM)
    hung = 0
    for proc in procs:
        try:
            out, _ = proc.communicate(timeout=10)
            assert proc.returncode == 0 and "stopped" in out
        except subprocess.TimeoutExpired:
            hung += 1
            proc.kill()
            proc.communicate()
    assert hung == 0, f"{hung} of 8 deadlocked on SIGTERM"


def test_the_flag_waits_wakes_and_times_out_like_an_event() -> None:
    flag = ShutdownFlag()
    t0 = time.monotonic()
    assert flag.wait(0.05) is False and not flag and not flag.is_set()
    assert 0.04 < time.monotonic() - t0 < 2
    assert flag.wait(0) is False
    woke: list[float] = []

    def waiter() -> None:
        flag.wait()  # no timeout: until set
        woke.append(time.monotonic())

    threads = [threading.Thread(target=waiter) for _ in range(3)]
    for t in threads:
        t.start()
    time.sleep(0.1)
    set_at = time.monotonic()
    flag.set("SIGTERM")
    flag.set("SIGINT")  # the first reason stays
    for t in threads:
        t.join(5)
    assert len(woke) == 3 and max(woke) - set_at < 1.0
    assert flag.wait(0) and flag.wait(None) and flag and flag.signal == "SIGTERM"


def test_the_supervisor_and_the_services_agree_on_the_dump_signal() -> None:
    assert STACK_DUMP_SIGNAL == SUPERVISOR_DUMP_SIGNAL


def test_a_shutdown_that_hangs_past_the_deadline_prints_its_stack_and_exits_1() -> None:
    proc = spawn(
        "def close_the_camera_forever():\n"
        "    time.sleep(120)\n"
        "stop = install_signal_handlers(deadline_s=1.0)\n"
        "print('ready', flush=True)\n"
        "stop.wait()\n"
        "close_the_camera_forever()\n"
    )
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1
    assert time.monotonic() - t0 < 15
    assert "close_the_camera_forever" in err, err


def test_a_main_thread_stuck_in_native_code_still_stops_within_the_deadline() -> None:
    """A deadlock in C (a second lock of a default pthread mutex, GIL released as in a Zenoh
    or model-runtime call) never returns to Python, so no Python signal handler runs there."""
    proc = spawn(
        "import ctypes\n"
        "libc = ctypes.CDLL(None)\n"
        "mutex = ctypes.create_string_buffer(64)  # zeroed: PTHREAD_MUTEX_INITIALIZER on glibc\n"
        "def stuck_in_native_code():\n"
        "    libc.pthread_mutex_lock(mutex)\n"
        "    libc.pthread_mutex_lock(mutex)\n"
        "stop = install_signal_handlers(deadline_s=1.0)\n"
        "print('ready', flush=True)\n"
        "stuck_in_native_code()\n"
    )
    time.sleep(0.5)  # inside the second lock by now, not between bytecodes
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    try:
        _, err = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 1 and time.monotonic() - t0 < 15
    assert "stuck_in_native_code" in err, err


def test_the_deadline_also_covers_a_hang_in_the_interpreter_exit() -> None:
    proc = spawn(
        "def flush_a_dead_socket():\n"
        "    time.sleep(120)\n"
        "atexit.register(flush_a_dead_socket)\n"
        "stop = install_signal_handlers(deadline_s=1.0)\n"
        "print('ready', flush=True)\n"
        "stop.wait()\n"
    )
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 1 and "flush_a_dead_socket" in err, err


def test_a_prompt_shutdown_exits_0_with_the_watchdog_armed() -> None:
    proc = spawn("stop = install_signal_handlers(deadline_s=5.0)\nprint('ready', flush=True)\n"
                 "stop.wait()\n")  # fmt: skip
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert time.monotonic() - t0 < 4 and "most recent call first" not in err


def test_sigusr1_prints_every_threads_stack_and_the_service_goes_on() -> None:
    proc = spawn(
        "import threading\n"
        "def segment_frames(stop):\n"
        "    while not stop.wait(0.02):\n"
        "        pass\n"
        "stop = install_signal_handlers(deadline_s=None)\n"
        "threading.Thread(target=lambda: time.sleep(120), name='zenoh-rx', daemon=True).start()\n"
        "print('ready', flush=True)\n"
        "segment_frames(stop)\n"
        "print('stopped', flush=True)\n"
    )
    assert proc.stderr is not None
    seen: list[str] = []

    def pump(stream: IO[str]) -> None:  # read in a thread: a readline() here could block
        for line in stream:
            seen.append(line)

    threading.Thread(target=pump, args=(proc.stderr,), daemon=True).start()
    time.sleep(0.3)  # inside segment_frames by now, not still printing 'ready'
    os.kill(proc.pid, STACK_DUMP_SIGNAL)
    deadline = time.monotonic() + 10
    while not any("segment_frames" in line for line in seen) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert proc.poll() is None, "the dump signal must not end the service"
    proc.send_signal(signal.SIGTERM)
    assert proc.stdout is not None
    out = proc.stdout.read()
    proc.wait(30)
    dump = "".join(seen)
    assert "segment_frames" in dump and dump.count("most recent call first") >= 2, dump
    assert proc.returncode == 0 and "stopped" in out


def test_the_supervisor_asks_a_straggler_for_its_stacks_before_killing_it() -> None:
    body = (
        "def undeclare_that_never_returns():\n"
        "    time.sleep(120)\n"
        "stop = install_signal_handlers(deadline_s=None)\n"
        "print('ready', flush=True)\n"
        "stop.wait()\n"
        "undeclare_that_never_returns()\n"
    )
    sink = io.StringIO()
    sup = Supervisor(sink, grace_s=0.5, dump_s=2.0)
    sup.start(ProcessSpec("stuck", [sys.executable, "-u", "-c", PRELUDE + body], stack_dump=True))
    fine = "stop = install_signal_handlers()\nprint('ready', flush=True)\nstop.wait()\n"
    sup.start(ProcessSpec("fine", [sys.executable, "-u", "-c", PRELUDE + fine]))
    deadline = time.monotonic() + 20
    while sink.getvalue().count("ready") < 2 and time.monotonic() < deadline:
        time.sleep(0.05)
    codes = sup.stop()
    text = sink.getvalue()
    assert codes == {"stuck": -signal.SIGKILL, "fine": 0}, text
    assert "[stuck] still running 0.5 s after SIGTERM: its stacks, then SIGKILL" in text
    assert "undeclare_that_never_returns" in text, text
    assert "[fine] exited 0" in text and "s after SIGTERM" in text
