"""What every runtime object shares: closing at exit, shutdown on signals, an in-process router."""

from __future__ import annotations

import atexit
import contextlib
import faulthandler
import logging
import math
import os
import select
import signal
import socket
import threading
import weakref
from collections.abc import Callable, Iterable, Sequence
from types import FrameType
from typing import Any

import zenoh

from services.bus.session import BusSettings, open_session

__all__ = [
    "SHUTDOWN_DEADLINE_S",
    "STACK_DUMP_SIGNAL",
    "ShutdownFlag",
    "install_signal_handlers",
    "open_router",
    "run_router",
]

log = logging.getLogger("promptservo.bus")

STACK_DUMP_SIGNAL = signal.SIGUSR1
"""Sent by the supervisor to a child that ignores SIGTERM: it prints its threads' stacks."""

_OPEN: weakref.WeakSet[Any] = weakref.WeakSet()
"""Subscribers, watchers and responders not closed yet."""


@atexit.register
def _close_open_channels() -> None:
    """Close what the program left open, while the interpreter is still whole.

    With eclipse-zenoh 1.10, a process that exits while a daemon thread is blocked in a Zenoh
    ``recv()`` aborts ("FATAL: exception not rethrown", status 134): the thread wakes during
    interpreter finalisation, cannot retake the GIL, and is unwound through Rust frames.
    Closing first wakes those threads with an ordinary ``ZError`` and they end cleanly.
    """
    for obj in list(_OPEN):
        with contextlib.suppress(Exception):
            obj.close()


def _join(threads: Iterable[threading.Thread], timeout: float = 2.0) -> None:
    me = threading.current_thread()
    for t in threads:
        if t is not me:
            t.join(timeout)


# ------------------------------------------------------------------------------------ shutdown


class ShutdownFlag:
    """Set once on SIGTERM/SIGINT; service loops poll ``is_set()`` or ``wait()`` on it.

    Safe to set from a signal handler: :meth:`set` takes no lock. A ``threading.Event`` would
    not be: its ``set()`` takes the lock its ``wait()`` holds around its checks, and Python
    runs a handler in the main thread between any two bytecodes, so a SIGTERM that lands while
    the main loop is inside ``Event.wait`` deadlocks the process (a sim's stack dump showed it;
    a segmenter that hung in CI most likely did the same). Waiters poll a pipe that
    :meth:`set` writes one byte to and nobody drains.
    """

    def __init__(self) -> None:
        self.signal: str | None = None
        self._set = False
        self._r, self._w = os.pipe()
        os.set_blocking(self._w, False)

    def set(self, reason: str | None = None) -> None:
        if reason and self.signal is None:
            self.signal = reason
        if not self._set:
            self._set = True
            with contextlib.suppress(OSError):  # full or closed: a byte is there already
                os.write(self._w, b"!")

    def is_set(self) -> bool:
        return self._set

    def wait(self, timeout: float | None = None) -> bool:
        """True once set; False when ``timeout`` seconds passed first (None: wait for it)."""
        if self._set:
            return True
        poller = select.poll()  # one per call: a poll object refuses concurrent poll()s
        poller.register(self._r, select.POLLIN)
        poller.poll(None if timeout is None else max(0, math.ceil(timeout * 1000)))
        return self._set

    def __bool__(self) -> bool:
        return self.is_set()

    def __del__(self) -> None:
        for fd in (getattr(self, "_r", None), getattr(self, "_w", None)):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)


SHUTDOWN_DEADLINE_S = 8.0
"""How long a service may take to exit after SIGTERM before it dumps its stacks and exits 1:
under Docker's 10 s stop timeout, so a hung shutdown says where it hung instead of dying
silently by SIGKILL."""


def install_signal_handlers(
    flag: ShutdownFlag | None = None,
    signals: Sequence[signal.Signals] = (signal.SIGTERM, signal.SIGINT),
    *,
    deadline_s: float | None = SHUTDOWN_DEADLINE_S,
) -> ShutdownFlag:
    """Make SIGTERM/SIGINT set ``flag`` (a second one raises ``KeyboardInterrupt`` to force
    exit, for a shutdown that hangs). Call from the main thread, as Python requires.

    The first signal also arms a :mod:`faulthandler` watchdog: a process still alive
    ``deadline_s`` later (None: never) prints every thread's stack to stderr and exits with
    status 1. Python runs signal handlers only in the main thread, between bytecodes, so a main
    thread stuck in native code (a Zenoh call, a model runtime) would never see the signal: a
    watcher thread reads the signal from :func:`signal.set_wakeup_fd` as well, and sets the flag
    and arms the watchdog itself. :data:`STACK_DUMP_SIGNAL` prints the stacks at any time (the
    supervisor sends it to a child that outlives its grace period).
    """
    flag = flag if flag is not None else ShutdownFlag()
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("install_signal_handlers must be called from the main thread")
    with contextlib.suppress(AttributeError, ValueError, OSError):  # no SIGUSR1 / no stderr fd
        faulthandler.register(STACK_DUMP_SIGNAL, all_threads=True, chain=False)
    armed: list[bool] = []

    def begin(signum: int) -> None:
        # called from the signal handler and the signal thread: no locks here (see ShutdownFlag)
        if deadline_s is not None and not armed:
            armed.append(True)  # at worst armed twice, which only restarts the clock
            with contextlib.suppress(ValueError, OSError, RuntimeError):
                faulthandler.dump_traceback_later(deadline_s, exit=True)
        flag.set(signal.Signals(signum).name)

    delivered = [0]

    def handle(signum: int, frame: FrameType | None) -> None:
        delivered[0] += 1
        if delivered[0] > 1:
            raise KeyboardInterrupt
        begin(signum)

    for sig in signals:
        signal.signal(sig, handle)
    _watch_wakeup_fd({int(s) for s in signals}, begin)
    return flag


def _watch_wakeup_fd(signums: set[int], begin: Callable[[int], None]) -> None:
    """Call ``begin(signum)`` from a thread of its own when one of ``signums`` arrives.

    Python's C-level handler writes each signal's number to the wakeup fd at once, whatever the
    main thread is doing. One fd per process: an asyncio loop that sets its own replaces this
    one, and then only the Python handler (which runs once the main thread is free) is left.
    """
    try:
        reader, writer = socket.socketpair()
        writer.setblocking(False)
        signal.set_wakeup_fd(writer.fileno(), warn_on_full_buffer=False)
    except (OSError, ValueError):
        return

    def watch(reader: socket.socket, writer: socket.socket) -> None:
        # ``writer`` is held here: the process writes to its fd for as long as this runs
        while True:
            try:
                data = reader.recv(64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in signums:
                    begin(signum)

    threading.Thread(
        target=watch, args=(reader, writer), name="shutdown-signals", daemon=True
    ).start()


# ------------------------------------------------------------------------------------ router


def open_router(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
) -> zenoh.Session:
    """A Zenoh router inside this process (a Python process can route for the others)."""
    settings = BusSettings(
        mode="router",
        listen=tuple(listen),
        connect=tuple(connect),
        config_file=config_file,
        multicast=multicast,
    )
    return open_session(settings)


def run_router(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
    stop: ShutdownFlag | threading.Event | None = None,
    announce: Callable[[str], object] | None = None,
) -> int:
    """Route until ``stop`` is set (default: until SIGTERM/SIGINT); returns an exit status."""
    if stop is None:
        stop = install_signal_handlers()
    if announce is None:

        def announce(line: str) -> None:
            print(line, flush=True)  # flushed: a supervisor or `docker logs` reads it live

    router = open_router(listen, connect=connect, config_file=config_file, multicast=multicast)
    try:
        where = ", ".join(listen) if listen else "zenoh's default (tcp/[::]:7447)"
        announce(f"promptservo router {router.zid()} listening on {where}")
        if connect:
            announce(f"promptservo router connecting to {', '.join(connect)}")
        while not stop.wait(0.5):
            pass
        announce("promptservo router: shutting down")
    finally:
        router.close()
    return 0
