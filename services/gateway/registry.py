"""The gateway's record of tasks: what was asked, and what the servo has reported since.

Pure and thread-safe: no I/O, no Zenoh, one lock. The HTTP handlers create and cancel tasks,
the bus thread applies :class:`~services.bus.messages.TaskStatus` messages, and a sweep
applies the timeouts; each change replaces the task's immutable :class:`TaskRecord` with a new
one whose ``revision`` is one higher, so readers never see a half-applied update.

Rules (the servo is the authority on a task's progress; the gateway only fills silences):

* a task starts ``queued``; any TaskStatus for it counts as the servo's acknowledgement;
* a non-terminal state may follow any other (a servo may go back from ``servoing`` to
  ``probing`` when it loses the target); ``succeeded``, ``failed`` and ``cancelled`` are final,
  and statuses that arrive later are ignored, with one exception: an end the *gateway* recorded
  (a timeout, a vanished servo) is provisional, and the servo's own terminal status for a task
  it ran replaces it (the servo knows how the task really ended: D7, a task that finished while
  the gateway was down);
* a status for an unknown task, or for the right task on the wrong robot, is ignored (counted);
* history merges by step: rows of the new status replace stored rows from its first step on,
  so a servo may send its whole history each time or only the newest rows;
* timeouts (:meth:`TaskRegistry.expire`): no acknowledgement within ``ack_timeout_s`` fails the
  task, silence from the servo for ``status_timeout_s`` fails an active task, and a cancel the
  servo does not confirm within ``ack_timeout_s`` is recorded as cancelled; with
  ``servo_live=False`` for ``vanished_fail_s`` (no servo liveliness token), every acknowledged
  active task fails, naming the vanished servo.

Listeners (:meth:`TaskRegistry.add_listener`) see every new revision, for a persistent store
or a live view.

After a gateway restart, :meth:`TaskRegistry.restore` reloads the stored tasks and reconciles
the ones that were active when the gateway stopped (the servo keeps running a task on its own;
only the gateway's view of it was interrupted):

* a task no servo had acknowledged yet fails at once ("the gateway restarted before a servo
  acknowledged the task"), and a cancel is sent for it, in case a servo got it late; it is not
  sent again, since its client may long have given up on it (submit it again);
* an acknowledged task stays active and holds its robot: if its servo still reports on it, the
  gateway simply keeps following it; if no TaskStatus arrives within ``ack_timeout_s`` of the
  restart, it fails ("the gateway restarted while the task was servoing, and no servo has
  reported on it since") and a cancel is sent;
* a task whose cancel was still unconfirmed gets its cancel sent again, with a fresh
  ``ack_timeout_s`` to confirm.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
import uuid
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from services.bus.messages import TERMINAL_STATES, TaskSpec, TaskState, TaskStatus

__all__ = [
    "CancelOutcome",
    "RobotBusyError",
    "TaskEvent",
    "TaskRecord",
    "TaskRegistry",
    "UnknownTaskError",
    "new_task_id",
]

log = logging.getLogger("promptservo.gateway")

MAX_EVENTS = 200
"""State/reason changes kept per task (the first and the newest)."""

_EMPTY_HISTORY = np.zeros((0, 2))
_EMPTY_HISTORY.setflags(write=False)


def new_task_id() -> str:
    """A fresh task id: 32 hex digits, a valid key chunk, unguessable enough to be a handle."""
    return uuid.uuid4().hex


class UnknownTaskError(LookupError):
    """No task with that id (never created, or forgotten to stay under ``max_tasks``)."""

    def __init__(self, task_id: str) -> None:
        super().__init__(f"no task with id {task_id!r}; list tasks with GET /v1/tasks")
        self.task_id = task_id


class RobotBusyError(RuntimeError):
    """The robot already has an active task; one task per robot at a time."""

    def __init__(self, robot: str, active: TaskRecord) -> None:
        super().__init__(
            f"robot {robot!r} is busy with task {active.id} ({active.state}); wait for it to "
            f"finish or cancel it with DELETE /v1/tasks/{active.id}"
        )
        self.robot = robot
        self.active = active


@dataclass(frozen=True)
class TaskEvent:
    """One change of a task's state or reason."""

    state: TaskState
    reason: str
    at_ns: int


@dataclass(frozen=True, eq=False)
class TaskRecord:
    """One task as the gateway knows it (immutable; a change makes a new revision)."""

    id: str
    robot: str
    prompt: str
    constraints: tuple[str, ...]
    grasp: bool
    created_ns: int
    updated_ns: int
    state: TaskState = "queued"
    reason: str = ""
    step: int = 0
    history: np.ndarray = field(default_factory=lambda: _EMPTY_HISTORY, repr=False)
    """``[[step, |e|], ...]``, float64, read-only."""
    error: tuple[float, ...] | None = None
    """The latest error vector the servo reported."""
    started_ns: int | None = None
    finished_ns: int | None = None
    acknowledged_ns: int | None = None
    """When the first TaskStatus arrived (None: no servo has picked the task up yet)."""
    last_status_ns: int | None = None
    """When this gateway last heard from the servo (None again after a restart, until it
    reports)."""
    cancel_requested_ns: int | None = None
    restored_ns: int | None = None
    """When a gateway restart reloaded this task while it was active (None: never)."""
    events: tuple[TaskEvent, ...] = ()
    revision: int = 0
    grasped: str | None = None
    """The object the robot held when the grasp ended (its name for it)."""
    referent: str | None = None
    """The object the prompt refers to, when the robot's world can tell (a simulator)."""
    correct: bool | None = None
    """Whether ``grasped`` is the ``referent``; None while unknown."""

    @property
    def terminal(self) -> bool:
        return self.state in TERMINAL_STATES

    @property
    def active(self) -> bool:
        """Holds its robot: not finished yet."""
        return not self.terminal

    @property
    def error_norm(self) -> float | None:
        """``|e|`` of the latest history row, else of ``error``; None before any."""
        if len(self.history):
            return float(self.history[-1, 1])
        if self.error is not None:
            return float(np.linalg.norm(self.error))
        return None

    def to_spec(self, action: Literal["start", "cancel"] = "start", frame_id: int = 0) -> TaskSpec:
        """The TaskSpec that starts (or cancels) this task on its robot (the bus that sends it
        numbers its frames)."""
        return TaskSpec(
            robot=self.robot,
            frame_id=frame_id,
            task_id=self.id,
            prompt=self.prompt,
            constraints=self.constraints,
            grasp=self.grasp,
            action=action,
            created_ns=self.created_ns,
        )


CancelKind = Literal["finished", "local", "requested"]


@dataclass(frozen=True)
class CancelOutcome:
    """What :meth:`TaskRegistry.request_cancel` did.

    ``finished``: the task had already ended, nothing changed. ``local``: no servo had picked it
    up, so it is cancelled now. ``requested``: a servo runs it; the cancel must reach it and the
    task stays active until the servo confirms.
    """

    record: TaskRecord
    kind: CancelKind


Listener = Callable[[TaskRecord], object]


def _merge_history(old: np.ndarray, new: np.ndarray, limit: int) -> np.ndarray:
    if new.size == 0:
        return old
    keep = old[old[:, 0] < new[0, 0]] if old.size else old
    out = np.concatenate([keep, new]) if keep.size else np.array(new, dtype=np.float64)
    if len(out) > limit:
        out = out[-limit:]
    out = np.ascontiguousarray(out, dtype=np.float64)
    out.setflags(write=False)
    return out


class TaskRegistry:
    """Every task the gateway created, newest last; thread-safe."""

    def __init__(
        self,
        *,
        ack_timeout_s: float = 10.0,
        status_timeout_s: float = 30.0,
        max_tasks: int = 10_000,
        max_history: int = 5_000,
        clock: Callable[[], int] = time.time_ns,
        id_factory: Callable[[], str] = new_task_id,
        vanished_fail_s: float = 1.0,
    ) -> None:
        self.ack_timeout_ns = int(ack_timeout_s * 1e9)
        self.status_timeout_ns = int(status_timeout_s * 1e9)
        self.max_tasks = max_tasks
        self.max_history = max_history
        self._clock = clock
        self._new_id = id_factory
        self._lock = threading.Lock()
        self._tasks: dict[str, TaskRecord] = {}  # insertion order = creation order
        self._active: dict[str, str] = {}  # robot -> id of its active task
        self._listeners: list[Listener] = []
        self._provisional: dict[str, None] = {}
        """Tasks the gateway ended itself (bounded, oldest first): a servo may correct them."""
        self._servo_gone_ns: int | None = None
        self.vanished_fail_ns = int(vanished_fail_s * 1e9)
        self.ignored_statuses = 0
        """TaskStatus messages that matched no known active task (see the module rules)."""

    # ---------------------------------------------------------------------------- reading

    def get(self, task_id: str) -> TaskRecord:
        with self._lock:
            record = self._tasks.get(task_id)
        if record is None:
            raise UnknownTaskError(task_id)
        return record

    def tasks(
        self,
        *,
        robot: str | None = None,
        state: TaskState | None = None,
        limit: int | None = None,
    ) -> list[TaskRecord]:
        """Tasks newest first, optionally only one robot's and/or in one state."""
        with self._lock:
            records = list(self._tasks.values())
        out = []
        for record in reversed(records):
            if (robot is None or record.robot == robot) and (
                state is None or record.state == state
            ):
                out.append(record)
                if limit is not None and len(out) >= limit:
                    break
        return out

    def active_task(self, robot: str) -> TaskRecord | None:
        with self._lock:
            task_id = self._active.get(robot)
            return self._tasks[task_id] if task_id is not None else None

    def active_tasks(self) -> dict[str, TaskRecord]:
        """``robot -> its active task``."""
        with self._lock:
            return {robot: self._tasks[tid] for robot, tid in self._active.items()}

    def __len__(self) -> int:
        with self._lock:
            return len(self._tasks)

    def add_listener(self, listener: Listener) -> None:
        """Call ``listener(record)`` with every new revision (after the lock is released, in the
        thread that made the change; keep it quick). Order per task follows ``revision``."""
        with self._lock:
            self._listeners.append(listener)

    # ---------------------------------------------------------------------------- changes

    def create(
        self, *, robot: str, prompt: str, constraints: Iterable[str], grasp: bool
    ) -> TaskRecord:
        """A new queued task on ``robot``; ``RobotBusyError`` if the robot has an active one.

        The check and the insert are one step under the lock, so two concurrent requests for
        one robot cannot both win.
        """
        now = self._clock()
        with self._lock:
            busy = self._active.get(robot)
            if busy is not None:
                raise RobotBusyError(robot, self._tasks[busy])
            task_id = self._new_id()
            if task_id in self._tasks:
                raise RuntimeError(f"task id factory returned {task_id!r} twice")
            record = TaskRecord(
                id=task_id,
                robot=robot,
                prompt=prompt,
                constraints=tuple(constraints),
                grasp=grasp,
                created_ns=now,
                updated_ns=now,
                events=(TaskEvent("queued", "", now),),
            )
            self._tasks[task_id] = record
            self._active[robot] = task_id
            self._evict()
            listeners = list(self._listeners)
        self._notify(listeners, [record])
        return record

    def apply_status(self, status: TaskStatus) -> TaskRecord | None:
        """Fold a servo's TaskStatus into its task; the new record, or None if ignored."""
        now = self._clock()
        with self._lock:
            record = self._tasks.get(status.task_id)
            corrected = self._correct(record, status, now)
            if corrected is not None:
                listeners = list(self._listeners)
        if corrected is not None:
            self._notify(listeners, [corrected])
            return corrected
        with self._lock:
            record = self._tasks.get(status.task_id)
            if record is None or record.robot != status.robot or record.terminal:
                self.ignored_statuses += 1
                why = (
                    "unknown task"
                    if record is None
                    else f"task belongs to robot {record.robot!r}"
                    if record.robot != status.robot
                    else f"task already {record.state}"
                )
                log.debug("ignoring %s for %s: %s", status.state, status.task_id, why)
                return None
            changes: dict[str, object] = {
                "state": status.state,
                "reason": status.reason,
                "step": status.step,
                "history": _merge_history(record.history, status.history, self.max_history),
                "last_status_ns": now,
            }
            if status.error is not None:
                changes["error"] = tuple(float(v) for v in status.error)
            for name in ("grasped", "referent", "correct"):
                if getattr(status, name) is not None:
                    changes[name] = getattr(status, name)
            if record.acknowledged_ns is None:
                changes["acknowledged_ns"] = now
            if record.started_ns is None and (status.state != "queued" or status.started_ns):
                changes["started_ns"] = status.started_ns or now
            if status.state in TERMINAL_STATES:
                changes["finished_ns"] = status.finished_ns or now
            new = self._replace(record, now, **changes)
            listeners = list(self._listeners)
        self._notify(listeners, [new])
        return new

    def _correct(
        self, record: TaskRecord | None, status: TaskStatus, now: int
    ) -> TaskRecord | None:
        """The servo's terminal status replacing an end the gateway recorded itself, when the
        servo really ran the task (caller holds the lock); None when it does not apply."""
        if (
            record is None
            or record.robot != status.robot
            or not record.terminal
            or not status.terminal
            or record.id not in self._provisional
            or (status.started_ns is None and status.state != "succeeded")
        ):
            return None
        del self._provisional[record.id]
        log.info("task %s: the servo reports %s, replacing the gateway's %s", record.id,
                 status.state, record.state)  # fmt: skip
        return self._replace(
            record,
            now,
            state=status.state,
            reason=f"{status.reason} (reported by the servo; the gateway had recorded: "
            f"{record.reason})",
            step=status.step,
            history=_merge_history(record.history, status.history, self.max_history),
            last_status_ns=now,
            finished_ns=status.finished_ns or record.finished_ns or now,
            started_ns=record.started_ns or status.started_ns,
        )

    def _mark_provisional(self, task_id: str) -> None:
        self._provisional[task_id] = None
        while len(self._provisional) > self.max_tasks:
            self._provisional.pop(next(iter(self._provisional)))

    def request_cancel(self, task_id: str) -> CancelOutcome:
        """Ask for a task to stop (see :class:`CancelOutcome`); ``UnknownTaskError`` if none."""
        now = self._clock()
        with self._lock:
            record = self._tasks.get(task_id)
            if record is None:
                raise UnknownTaskError(task_id)
            if record.terminal:
                return CancelOutcome(record, "finished")
            if record.acknowledged_ns is None:
                new = self._replace(
                    record,
                    now,
                    state="cancelled",
                    reason="cancelled before a servo picked the task up",
                    cancel_requested_ns=now,
                    finished_ns=now,
                )
                kind: CancelKind = "local"
            elif record.cancel_requested_ns is None:
                new = self._replace(record, now, cancel_requested_ns=now)
                kind = "requested"
            else:
                return CancelOutcome(record, "requested")
            listeners = list(self._listeners)
        self._notify(listeners, [new])
        return CancelOutcome(new, kind)

    def restore(self, records: Iterable[TaskRecord]) -> list[TaskRecord]:
        """Load stored ``records`` (oldest first) into this empty registry after a restart and
        reconcile the active ones (module docstring). Returns the tasks whose servo must be
        told to cancel them (the failed ones and those with a cancel still pending).

        Listeners see the records this changed (not the ones loaded as they were).
        """
        now = self._clock()
        changed: list[TaskRecord] = []
        to_cancel: list[TaskRecord] = []
        with self._lock:
            if self._tasks:
                raise RuntimeError("TaskRegistry.restore needs an empty registry")
            for record in records:
                self._tasks.pop(record.id, None)
                self._tasks[record.id] = record
            for record in list(self._tasks.values()):
                if record.terminal:
                    continue
                older = self._active.get(record.robot)
                if older is not None:  # two active tasks on one robot: only the newest can run
                    failed = self._replace(
                        self._tasks[older],
                        now,
                        state="failed",
                        reason=(
                            f"the gateway restarted and found a newer active task {record.id} "
                            "on the same robot"
                        ),
                        finished_ns=now,
                    )
                    changed.append(failed)
                    to_cancel.append(failed)
                    self._mark_provisional(failed.id)
                self._active[record.robot] = record.id
                new = self._reconcile(record, now)
                changed.append(new)
                if new.terminal:
                    self._mark_provisional(new.id)
                if new.terminal or new.cancel_requested_ns is not None:
                    to_cancel.append(new)
            self._evict()
            listeners = list(self._listeners)
        self._notify(listeners, changed)
        return to_cancel

    def _reconcile(self, record: TaskRecord, now: int) -> TaskRecord:
        """A task that was active when the gateway stopped (caller holds the lock)."""
        if record.acknowledged_ns is None and record.cancel_requested_ns is None:
            return self._replace(
                record,
                now,
                state="failed",
                reason=(
                    "the gateway restarted before a servo acknowledged the task; it was not "
                    "sent again (submit it again)"
                ),
                finished_ns=now,
                restored_ns=now,
            )
        note = "the gateway restarted; waiting for the servo to report on the task again"
        if record.cancel_requested_ns is not None:
            note = "the gateway restarted; the cancel was sent again"
        return self._replace(record, now, reason=note, restored_ns=now, last_status_ns=None)

    def expire(self, servo_live: bool | None = None) -> list[TaskRecord]:
        """Apply the timeouts (module docstring); the tasks this ended, for the caller to tell
        the servo (a servo that got the task late must not run it). ``servo_live``: whether
        any servo liveliness token is seen now (None: not known, no liveliness rule)."""
        now = self._clock()
        ended: list[TaskRecord] = []
        with self._lock:
            if servo_live is False:
                self._servo_gone_ns = self._servo_gone_ns or now
            elif servo_live:
                self._servo_gone_ns = None
            gone = self._servo_gone_ns
            for task_id in list(self._active.values()):
                record = self._tasks[task_id]
                reason = self._timeout_reason(record, now)
                if (
                    reason is None
                    and gone is not None
                    and now - gone >= self.vanished_fail_ns
                    and record.acknowledged_ns is not None
                ):
                    reason = (
                        f"no live servo for {(now - gone) / 1e9:.1f} s: its liveliness token "
                        f"vanished while the task was {record.state} (the servo stopped or lost "
                        "the bus)"
                    )
                if reason is None:
                    continue
                state: TaskState = "cancelled" if record.cancel_requested_ns else "failed"
                self._mark_provisional(record.id)
                ended.append(
                    self._replace(record, now, state=state, reason=reason, finished_ns=now)
                )
            listeners = list(self._listeners)
        self._notify(listeners, ended)
        return ended

    # ---------------------------------------------------------------------------- internals

    def _timeout_reason(self, record: TaskRecord, now: int) -> str | None:
        ack_s = self.ack_timeout_ns / 1e9
        if record.cancel_requested_ns is not None:
            asked = max(record.cancel_requested_ns, record.restored_ns or 0)
            if now - asked > self.ack_timeout_ns:
                return (
                    f"the servo did not confirm the cancel within {ack_s:g} s; recorded as "
                    "cancelled by the gateway"
                )
            return None
        if record.acknowledged_ns is None:
            if now - record.created_ns > self.ack_timeout_ns:
                return (
                    f"no servo acknowledged the task within {ack_s:g} s: is a servo for robot "
                    f"{record.robot!r} running? (GET /v1/services lists the live ones)"
                )
            return None
        if record.restored_ns is not None and record.last_status_ns is None:
            if now - record.restored_ns > self.ack_timeout_ns:
                return (
                    f"the gateway restarted while the task was {record.state}, and no servo has "
                    f"reported on it in the {ack_s:g} s since: the servo may have stopped or "
                    "finished it meanwhile"
                )
            return None
        last = record.last_status_ns or record.acknowledged_ns
        if self.status_timeout_ns > 0 and now - last > self.status_timeout_ns:
            return (
                f"no status from the servo for {self.status_timeout_ns / 1e9:g} s while "
                f"{record.state}: the servo may have stopped"
            )
        return None

    def _replace(self, record: TaskRecord, now: int, **changes: object) -> TaskRecord:
        """Store a new revision (caller holds the lock); keeps ``_active`` and events in step."""
        new = dataclasses.replace(record, revision=record.revision + 1, updated_ns=now, **changes)
        if (new.state, new.reason) != (record.state, record.reason):
            events = (*record.events, TaskEvent(new.state, new.reason, now))
            if len(events) > MAX_EVENTS:
                events = (events[0], *events[-(MAX_EVENTS - 1) :])
            new = dataclasses.replace(new, events=events)
        self._tasks[new.id] = new
        if new.terminal and self._active.get(new.robot) == new.id:
            del self._active[new.robot]
        return new

    def _evict(self) -> None:
        excess = len(self._tasks) - self.max_tasks
        if excess <= 0:
            return
        for task_id in [tid for tid, r in self._tasks.items() if r.terminal][:excess]:
            del self._tasks[task_id]

    def _notify(self, listeners: list[Listener], records: list[TaskRecord]) -> None:
        for record in records:
            for listener in listeners:
                try:
                    listener(record)
                except Exception:
                    log.exception("task listener failed on %s rev %d", record.id, record.revision)
