"""Process supervision for ``promptservo up``: start services as separate OS processes, stream
their logs with a ``[name]`` prefix, wait until each is ready, restart the ones that die, and
stop them all cleanly.

Each child gets its own process group (``start_new_session``), so a Ctrl-C in the terminal
reaches only the supervisor, which then stops the children in reverse start order: SIGTERM to
each group, a grace period, SIGKILL for stragglers. On Linux each child is also started through
:mod:`services.launcher.deathsig`, so the kernel kills it when the supervisor dies, even by
SIGKILL: no orphans. Readiness is a probe per process (a callable: a TCP port that accepts, a
liveliness token on the bus) checked until a deadline; a process that dies or does not become
ready at start-up is reported by name with its last log lines.

Once everything is up, :meth:`Supervisor.supervise` restarts a child that exits, after a
backoff that doubles with each quick death (:class:`RestartPolicy`), and reports every exit,
restart and recovery in the log and to a callback (``up`` writes them to a status file that the
gateway serves in ``GET /v1/services``). The stack never stops because one child died.

Only the standard library; the bus-specific probes are passed in by the caller.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import IO, TextIO

__all__ = [
    "ChildStatus",
    "ProcessSpec",
    "RestartPolicy",
    "StartupError",
    "Supervisor",
    "port_open",
]

_DEATHSIG = str(Path(__file__).with_name("deathsig.py"))

STACK_DUMP_SIGNAL = signal.SIGUSR1
"""What a straggler gets before SIGKILL; the services print their threads' stacks on it
(``services.bus.runtime.lifecycle`` registers it; this module keeps to the standard library)."""

Probe = Callable[[], bool]


class StartupError(RuntimeError):
    """A child did not come up; the message names it and quotes its last log lines."""


def port_open(host: str, port: int, timeout: float = 0.2) -> bool:
    """Whether something accepts TCP connections on ``host:port``."""
    try:
        with socket.create_connection((host, port), timeout=timeout):
            return True
    except OSError:
        return False


@dataclass(frozen=True)
class ProcessSpec:
    """One child: its name (the log prefix), command line, extra environment, readiness."""

    name: str
    argv: Sequence[str]
    env: Mapping[str, str] = field(default_factory=dict)
    ready: Probe | None = None
    """True once the child serves; None: ready as soon as it runs."""
    cwd: str | None = None
    stack_dump: bool = False
    """The child prints its threads' stacks on :data:`STACK_DUMP_SIGNAL` (every promptservo
    service does); the supervisor then asks a straggler for them before killing it."""


@dataclass(frozen=True)
class RestartPolicy:
    """How soon a dead child is started again: ``initial_s``, times ``factor`` for each death
    in a row that came within ``stable_s`` of its start, at most ``max_s``."""

    initial_s: float = 0.5
    factor: float = 2.0
    max_s: float = 10.0
    stable_s: float = 30.0
    """A child that ran at least this long starts again after ``initial_s``."""

    def __post_init__(self) -> None:
        if not (0 < self.initial_s <= self.max_s) or self.factor < 1 or self.stable_s <= 0:
            raise ValueError(f"bad restart policy {self}")

    def delay(self, quick_deaths: int) -> float:
        """Seconds to wait before the next start after ``quick_deaths`` (>= 1) deaths in a row."""
        return min(self.max_s, self.initial_s * self.factor ** max(0, quick_deaths - 1))


@dataclass(frozen=True)
class ChildStatus:
    """What the supervisor knows of one child, for logs and ``GET /v1/services``."""

    name: str
    pid: int
    state: str
    """``running`` (started, not yet ready), ``live`` (ready), ``restarting`` (dead, waiting
    for its backoff), ``stopped``."""
    restarts: int
    started_ns: int
    last_exit_code: int | None
    last_exit_ns: int | None
    next_start_in_s: float | None

    def to_json(self) -> dict[str, object]:
        return asdict(self)


@dataclass
class _Child:
    spec: ProcessSpec
    proc: subprocess.Popen[bytes]
    tail: deque[str]
    pump: threading.Thread
    ready: bool = False
    started_mono: float = field(default_factory=time.monotonic)
    started_ns: int = field(default_factory=time.time_ns)
    restarts: int = 0
    quick_deaths: int = 0
    last_exit_code: int | None = None
    last_exit_ns: int | None = None
    restart_at: float | None = None
    """Monotonic time of the pending restart (None: running, or not to be restarted)."""
    stopped: bool = False


class Supervisor:
    """Starts, watches and stops a set of child processes."""

    def __init__(
        self,
        sink: TextIO | None = None,
        *,
        tail_lines: int = 30,
        grace_s: float = 5.0,
        dump_s: float = 1.0,
        deathsig: bool | None = None,
    ) -> None:
        self._sink = sink if sink is not None else sys.stdout
        self._tail_lines = tail_lines
        self.grace_s = grace_s
        self.dump_s = dump_s
        """How long a straggler gets to print its stacks before SIGKILL."""
        self.deathsig = sys.platform.startswith("linux") if deathsig is None else deathsig
        """Start children through :mod:`services.launcher.deathsig` (Linux)."""
        self._children: list[_Child] = []
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ logs

    def emit(self, name: str, line: str) -> None:
        """Write one prefixed line to the sink (thread-safe)."""
        with self._lock:
            self._sink.write(f"[{name}] {line}\n")
            self._sink.flush()

    def _pump(self, name: str, stream: IO[bytes], tail: deque[str]) -> None:
        for raw in iter(stream.readline, b""):
            line = raw.decode("utf-8", "replace").rstrip("\r\n")
            tail.append(line)
            self.emit(name, line)
        stream.close()

    # ------------------------------------------------------------------ lifecycle

    @property
    def names(self) -> list[str]:
        return [c.spec.name for c in self._children]

    def pid(self, name: str) -> int:
        return self._child(name).proc.pid

    def tail(self, name: str) -> list[str]:
        """The last log lines of a child (up to ``tail_lines``)."""
        return list(self._child(name).tail)

    def _child(self, name: str) -> _Child:
        for c in self._children:
            if c.spec.name == name:
                return c
        raise KeyError(f"no child named {name!r}; children: {self.names}")

    def start(self, spec: ProcessSpec) -> None:
        """Start one child in its own process group, its output pumped to the sink."""
        if spec.name in self.names:
            raise ValueError(f"a child named {spec.name!r} is already started")
        tail: deque[str] = deque(maxlen=self._tail_lines)
        proc, pump = self._spawn(spec, tail)
        self._children.append(_Child(spec, proc, tail, pump))

    def _spawn(
        self, spec: ProcessSpec, tail: deque[str]
    ) -> tuple[subprocess.Popen[bytes], threading.Thread]:
        env = dict(os.environ)
        env.update(spec.env)
        env.setdefault("PYTHONUNBUFFERED", "1")
        argv = list(spec.argv)
        if self.deathsig:
            # the wrapper's exec would fail only inside the child: check the program here
            if not argv or shutil.which(argv[0], path=env.get("PATH")) is None:
                raise StartupError(
                    f"cannot start {spec.name} ({' '.join(argv)}): no such program {argv[:1]}"
                )
            argv = [sys.executable, _DEATHSIG, str(os.getpid()), *argv]
        try:
            proc = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                env=env,
                cwd=spec.cwd,
                start_new_session=True,
            )
        except OSError as exc:
            raise StartupError(f"cannot start {spec.name} ({' '.join(spec.argv)}): {exc}") from None
        assert proc.stdout is not None
        pump = threading.Thread(
            target=self._pump, args=(spec.name, proc.stdout, tail), name=f"log:{spec.name}"
        )
        pump.daemon = True
        pump.start()
        return proc, pump

    def _failure(self, child: _Child, what: str) -> StartupError:
        time.sleep(0.1)  # let the pump catch the last lines
        lines = "\n".join(f"    {line}" for line in child.tail) or "    (no output)"
        return StartupError(f"{child.spec.name} {what}; its last log lines:\n{lines}")

    def wait_ready(
        self,
        timeout: float,
        names: Sequence[str] | None = None,
        *,
        stop: threading.Event | None = None,
        poll_s: float = 0.1,
    ) -> None:
        """Block until every (named) child is ready; ``StartupError`` naming the first that
        exits or is still not ready at the deadline."""
        wanted = [self._child(n) for n in names] if names is not None else list(self._children)
        deadline = time.monotonic() + timeout
        while True:
            pending = []
            for c in wanted:
                code = c.proc.poll()
                if code is not None:
                    raise self._failure(c, f"exited with status {code} before it was ready")
                if not c.ready:
                    c.ready = c.spec.ready is None or bool(c.spec.ready())
                if not c.ready:
                    pending.append(c)
            if not pending:
                return
            if stop is not None and stop.is_set():
                raise StartupError("interrupted while waiting for the services to come up")
            if time.monotonic() >= deadline:
                names_left = ", ".join(c.spec.name for c in pending)
                raise self._failure(
                    pending[0], f"did not come up within {timeout:g} s (not ready: {names_left})"
                )
            time.sleep(poll_s)

    def exited(self) -> list[tuple[str, int]]:
        """Children that have exited, with their status."""
        return [(c.spec.name, code) for c in self._children if (code := c.proc.poll()) is not None]

    def watch(self, stop: threading.Event, poll_s: float = 0.2) -> tuple[str, int] | None:
        """Block until ``stop`` is set (None) or a child exits (its name and status)."""
        while not stop.wait(poll_s):
            gone = self.exited()
            if gone:
                return gone[0]
        return None

    def statuses(self) -> list[ChildStatus]:
        """Every child's state, restarts and last exit, in start order."""
        now = time.monotonic()
        out = []
        for c in self._children:
            code = c.proc.poll()
            if c.stopped:
                state = "stopped"
            elif code is not None or c.restart_at is not None:
                state = "restarting"
            else:
                state = "live" if c.ready else "running"
            wait = None if c.restart_at is None else round(max(0.0, c.restart_at - now), 3)
            out.append(
                ChildStatus(
                    name=c.spec.name,
                    pid=c.proc.pid,
                    state=state,
                    restarts=c.restarts,
                    started_ns=c.started_ns,
                    last_exit_code=c.last_exit_code,
                    last_exit_ns=c.last_exit_ns,
                    next_start_in_s=wait,
                )
            )
        return out

    def supervise(
        self,
        stop: threading.Event,
        policy: RestartPolicy | None = None,
        *,
        on_change: Callable[[list[ChildStatus]], object] | None = None,
        poll_s: float = 0.05,
    ) -> None:
        """Until ``stop`` is set: restart each child that exits (after the policy's backoff),
        log its exit, restart and recovery, and call ``on_change`` with :meth:`statuses` after
        each. Call it from the thread that started the children (see :mod:`.deathsig`)."""
        policy = policy if policy is not None else RestartPolicy()
        if on_change is not None:
            on_change(self.statuses())
        while not stop.wait(poll_s):
            changed = False
            now = time.monotonic()
            for c in self._children:
                if c.stopped:
                    continue
                code = c.proc.poll()
                if code is not None and c.restart_at is None:
                    ran = now - c.started_mono
                    c.quick_deaths = c.quick_deaths + 1 if ran < policy.stable_s else 1
                    c.last_exit_code, c.last_exit_ns = int(code), time.time_ns()
                    wait = policy.delay(c.quick_deaths)
                    c.restart_at = now + wait
                    c.ready = False
                    self.emit(
                        "up",
                        f"{c.spec.name} (pid {c.proc.pid}) exited with status {code} after "
                        f"{ran:.1f} s; restart #{c.restarts + 1} in {wait:g} s",
                    )
                    changed = True
                elif c.restart_at is not None and now >= c.restart_at:
                    c.pump.join(1.0)
                    try:
                        c.proc, c.pump = self._spawn(c.spec, c.tail)
                    except StartupError as exc:
                        c.quick_deaths += 1
                        c.restart_at = now + policy.delay(c.quick_deaths)
                        self.emit("up", f"{exc}; trying again")
                        continue
                    c.restart_at = None
                    c.restarts += 1
                    c.started_mono, c.started_ns = time.monotonic(), time.time_ns()
                    self.emit(
                        "up", f"restarted {c.spec.name} (restart #{c.restarts}, pid {c.proc.pid})"
                    )
                    changed = True
                elif code is None and not c.ready:
                    c.ready = c.spec.ready is None or bool(c.spec.ready())
                    if c.ready:
                        took = time.monotonic() - c.started_mono
                        self.emit("up", f"{c.spec.name} is live again ({took:.1f} s after start)")
                        changed = True
            if changed and on_change is not None:
                try:
                    on_change(self.statuses())
                except Exception as exc:  # a status sink must not stop the supervision
                    self.emit("up", f"could not report the process states: {exc}")

    def stop(self, grace_s: float | None = None) -> dict[str, int]:
        """SIGTERM every child's group (last started first), wait up to ``grace_s``, SIGKILL
        the stragglers; returns each child's exit status (negative: killed by that signal).

        Each exit is logged with how long it took. A straggler whose spec has ``stack_dump``
        is first sent :data:`STACK_DUMP_SIGNAL` and given ``dump_s`` to print its stacks, so
        the log says where its shutdown hung.
        """
        grace = self.grace_s if grace_s is None else grace_s
        for c in self._children:
            c.stopped = True
            c.restart_at = None
        signalled: dict[str, float] = {}
        for c in reversed(self._children):
            if c.proc.poll() is None:
                _signal_group(c.proc, signal.SIGTERM)
                signalled[c.spec.name] = time.monotonic()
        deadline = time.monotonic() + grace
        for c in reversed(self._children):
            left = max(0.0, deadline - time.monotonic())
            try:
                c.proc.wait(left)
            except subprocess.TimeoutExpired:
                if c.spec.stack_dump:
                    self.emit(
                        c.spec.name,
                        f"still running {grace:g} s after SIGTERM: its stacks, then SIGKILL",
                    )
                    _signal_group(c.proc, STACK_DUMP_SIGNAL)
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        c.proc.wait(self.dump_s)
                else:
                    self.emit(c.spec.name, f"still running {grace:g} s after SIGTERM: killing it")
                _signal_group(c.proc, signal.SIGKILL)
                c.proc.wait()
            else:
                if c.spec.name in signalled:
                    took = time.monotonic() - signalled[c.spec.name]
                    self.emit(c.spec.name, f"exited {c.proc.returncode} {took:.1f} s after SIGTERM")
        for c in self._children:
            # the child is gone; stragglers in its group (its own children) go too
            _signal_group(c.proc, signal.SIGKILL)
            c.pump.join(2.0)
        return {c.spec.name: int(c.proc.returncode) for c in self._children}

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _signal_group(proc: subprocess.Popen[bytes], sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, sig)
