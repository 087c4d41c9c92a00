"""One robot's task lifecycle around the Broyden controller: what the servo service runs per
robot, as a pure state machine fed with bus messages and the time (no Zenoh, no clocks).

States (the wire's :data:`~services.bus.messages.TASK_STATES`): ``queued`` (accepted, no
measurement yet) -> ``probing`` -> ``servoing`` -> ``grasping`` (when the task asks for a grasp)
-> ``succeeded``; or ``failed`` / ``cancelled``, each with a reason.

Why the gating below: :class:`~services.servo.controller.UIBVSController` is step-based and
assumes every measurement it gets was taken after the arm executed its last command (a probe
measures the motion it commanded). Over a bus, a constraint may come from a frame of a state
older than the last command (still in the pipeline, or re-published while the command was in
flight), so a constraint is only used when its camera frame's ``stamp_ns`` (when the robot
reached the state it shows) is later than the last command, or for the first step, later than
the task's ``created_ns``; and, from a robot that reports ``JointState.command_id``, only when
the robot's last applied command is that command (or a hold keeping its state): a hold applied
late is stamped after a newer command was sent, yet shows the older state. With ``settle``
(robots streaming at their own rate) the arm must also have reached the command or come to
rest (blocked, or clipped at a joint limit), or a settle timeout must have passed. The joint
angles used are the ones measured with that very frame (the sim gives a capture's camera frame
and joint state the same ``frame_id``), so error and angles always belong together.

Watchdog: with no fresh constraints for :meth:`TaskRunner.hold_after_s` (``stale_hold_s``, 0.15 s,
longer only while the pipeline itself runs slower) the arm is told to hold still; after
``stale_fail_s`` the task fails, naming the services that feed it. Sooner than that, a service
the task needs (segmenter, composer) whose last liveliness token vanished ``vanished_fail_s``
ago fails it, with that reason (:meth:`TaskRunner.tick`'s ``missing``). The grasp sequence after
convergence is lower, close, raise (on the planar sim, raising a held object carries it
10 cm across the table: its stand-in for lifting), each confirmed by the robot's
:class:`~services.bus.messages.JointState` (``gripper_lowered``, ``grasped``) or failed on a
timeout.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Protocol

import numpy as np

from services.bus.messages import (
    Constraints,
    JointCommand,
    JointState,
    TaskSpec,
    TaskStatus,
)
from services.servo.controller import Command, ControllerConfig, ControllerState, UIBVSController

__all__ = [
    "RUNNER_OPTIONS",
    "Outputs",
    "RunnerConfig",
    "Stepper",
    "TaskRunner",
    "controller_config_from",
]

NS: Final = 1_000_000_000
ORPHAN_FRAMES: Final = 5
"""Constraint messages of a task this servo never started before it ends that task."""


class Stepper(Protocol):
    """What the runner drives: :class:`UIBVSController`, or a reference controller with the
    same step (the sim's analytic-Jacobian one, for comparisons)."""

    def step(self, error: np.ndarray | None, q: np.ndarray) -> Command: ...


@dataclass(frozen=True)
class RunnerConfig:
    """Timing of the task lifecycle (seconds) and the settle test (radians, rad/s)."""

    stale_hold_s: float = 0.15
    """No fresh constraints for this long while servoing: hold the arm still (the floor of the
    adaptive threshold below). With the watchdog's tick (0.025 s in the servo service) the hold
    goes out within 0.2 s of the last fresh constraints while the loop runs at its usual
    45-70 ms a step (docs/reliability.md); a hold that comes early costs no step."""
    hold_factor: float = 2.5
    """...or, when the loop is slower (a loaded machine), this many times the median interval
    between the task's last constraints, so a slow but live pipeline is not held each step..."""
    stale_hold_max_s: float = 0.5
    """...but never later than this (or than ``stale_hold_s``, if that is longer)."""
    stale_fail_s: float = 15.0
    """No fresh constraints for this long: fail the task (segmenter or composer gone)."""
    vanished_fail_s: float = 1.0
    """A needed service with no live instance for this long fails the running task."""
    settle: bool = False
    """Wait, after each command, for a frame showing the arm settled (for robots that stream
    at their own rate). Off, the first frame captured after the command counts: right for the
    sim, which publishes the frame that shows where each command left the arm."""
    settle_probes: bool = False
    """For a robot streaming at its own rate: the settle test while probing (a probe must
    measure the whole motion it commanded), and while servoing every frame newer than the last
    one used steps the controller, captured after the last command or not (a Broyden step needs
    only a pair of frames, each with its own joint angles): the loop runs at the pipeline's rate,
    not at command, wait, measure."""
    settle_tol: float = 2e-3
    """With ``settle``: a frame counts once every joint is this close to the command..."""
    rest_rate: float = 2e-2
    """...or, ``min_settle_s`` after the command (after the robot applied it, for a robot that
    reports ``command_id``: one that applied it late is not moving yet), once every joint moves
    slower than this."""
    min_settle_s: float = 0.05
    settle_timeout_s: float = 3.0
    """With ``settle``: after this, any newer frame counts (the arm may be blocked)."""
    gripper_timeout_s: float = 5.0
    """Each grasp step (lower, close, raise) must be confirmed within this long."""
    joint_history: int = 512
    """Joint states kept to match constraints to the angles measured with their frame."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name in ("settle", "settle_probes"):
                continue
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"RunnerConfig.{f.name} must be positive and finite, got {v!r}")
        if self.stale_fail_s <= self.stale_hold_s:
            raise ValueError(
                f"stale_fail_s ({self.stale_fail_s}) must exceed stale_hold_s ({self.stale_hold_s})"
            )


_CONTROLLER_NUMBERS: Final = {
    f.name: f
    for f in dataclasses.fields(ControllerConfig)
    if isinstance(f.default, int | float) and not isinstance(f.default, bool)
}
RUNNER_OPTIONS: Final = tuple(sorted(_CONTROLLER_NUMBERS)) + ("probe_angle_deg",)
"""``TaskSpec.options`` keys the servo understands (numeric :class:`ControllerConfig` fields)."""


def controller_config_from(options: Mapping[str, Any], base: ControllerConfig) -> ControllerConfig:
    """``base`` with the numeric fields in ``options`` replaced; ``ValueError`` names a bad key."""
    changes: dict[str, Any] = {}
    for key, value in options.items():
        if key not in RUNNER_OPTIONS:
            raise ValueError(f"unknown task option {key!r}; valid: {', '.join(RUNNER_OPTIONS)}")
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"task option {key!r} must be a number, got {value!r}")
        if key == "probe_angle_deg":
            changes["probe_angle"] = math.radians(float(value))
        elif isinstance(_CONTROLLER_NUMBERS[key].default, int):
            if int(value) != value:
                raise ValueError(f"task option {key!r} must be an integer, got {value!r}")
            changes[key] = int(value)
        else:
            changes[key] = float(value)
    return dataclasses.replace(base, **changes)


@dataclass
class Outputs:
    """What one call wants published: commands to the robot and status updates."""

    commands: list[JointCommand] = field(default_factory=list)
    statuses: list[TaskStatus] = field(default_factory=list)

    def extend(self, other: Outputs) -> None:
        self.commands += other.commands
        self.statuses += other.statuses


@dataclass
class _Task:
    spec: TaskSpec
    state: str = "queued"
    reason: str = "waiting for the robot's joint state and the first constraints"
    step: int = 0
    history: list[tuple[int, float]] = field(default_factory=list)
    error: np.ndarray | None = None
    accepted_ns: int = 0
    started_ns: int | None = None
    finished_ns: int | None = None
    grasped: str | None = None
    """What the robot held when a grasp task ended (its ``JointState.grasped``)."""
    referent: str | None = None
    """The object the prompt refers to, when the robot's world can tell (``JointState``)."""

    @property
    def terminal(self) -> bool:
        return self.state in ("succeeded", "failed", "cancelled")


_GRASP_STEPS: Final = ("lower", "close", "raise")


class TaskRunner:
    """Tasks of one robot, one at a time: feed it messages, publish what it returns."""

    def __init__(
        self,
        robot: str,
        counter: Callable[[], int],
        config: RunnerConfig | None = None,
        controller: ControllerConfig | None = None,
        remember: int = 256,
        controller_factory: Callable[[ControllerConfig], Stepper] | None = None,
    ) -> None:
        self.robot = robot
        self.config = config if config is not None else RunnerConfig()
        self.base_controller = controller if controller is not None else ControllerConfig()
        self._counter = counter
        self._remember = remember
        self._make_controller: Callable[[ControllerConfig], Stepper] = (
            controller_factory if controller_factory is not None else UIBVSController
        )
        self._tasks: dict[str, _Task] = {}
        self._active: _Task | None = None
        self._controller: Stepper | None = None
        self._joints: deque[JointState] = deque(maxlen=self.config.joint_history)
        self._last_cmd_q: np.ndarray | None = None
        self._last_cmd_ns: int | None = None
        self._cmd_ids: set[int] = set()
        """Commands whose reached state a measurement may show: the last move, and the holds
        sent after it that keep its state (checked against ``JointState.command_id``)."""
        self._applied_ns: int | None = None
        """First stamp at which the robot reported the last command applied: the settle test's
        clock starts there (a command applied late must not look settled at once)."""
        self._used_stamp_ns: int | None = None
        """Stamp of the frame the last controller step used (streaming: only newer ones)."""
        self._last_fresh_ns: int = 0
        self._fresh: deque[int] = deque(maxlen=21)
        self._holding = False
        self._grasp_step: int | None = None
        self._grasp_sent_ns = 0
        self._held: str | None = None
        self._orphans: dict[str, int] = {}

    # ------------------------------------------------------------------ queries

    @property
    def active(self) -> TaskSpec | None:
        return None if self._active is None else self._active.spec

    def status(self, task_id: str) -> TaskStatus | None:
        task = self._tasks.get(task_id)
        return None if task is None else self._status(task)

    @property
    def latest_joints(self) -> JointState | None:
        return self._joints[-1] if self._joints else None

    # ------------------------------------------------------------------ inputs

    def on_task(self, spec: TaskSpec, now_ns: int) -> Outputs:
        """A TaskSpec (start or cancel). Duplicates (the gateway re-sends until it sees a status)
        only re-publish the task's current status."""
        out = Outputs()
        known = self._tasks.get(spec.task_id)
        if spec.action == "cancel":
            if known is None:
                task = self._remember_task(_Task(spec, accepted_ns=now_ns))
                self._end(task, "cancelled", "cancelled before the servo started it", now_ns)
            elif not known.terminal:
                self._end(known, "cancelled", "cancelled by request; the arm holds still", now_ns)
                out.commands.append(self._hold_command(known))
                task = known
            else:
                task = known
            out.statuses.append(self._status(task))
            return out
        if known is not None:
            out.statuses.append(self._status(known))
            return out
        task = self._remember_task(_Task(spec, accepted_ns=now_ns))
        if self._active is not None:
            self._end(
                task,
                "failed",
                f"robot {self.robot} is busy with task {self._active.spec.task_id}",
                now_ns,
            )
            out.statuses.append(self._status(task))
            return out
        try:
            cfg = controller_config_from(spec.options, self.base_controller)
        except ValueError as exc:
            self._end(task, "failed", f"invalid task options: {exc}", now_ns)
            out.statuses.append(self._status(task))
            return out
        self._active = task
        self._controller = self._make_controller(cfg)
        self._last_cmd_q = None
        self._last_cmd_ns = None
        self._used_stamp_ns = None
        self._cmd_ids.clear()
        self._applied_ns = None
        self._last_fresh_ns = now_ns
        self._fresh.clear()
        self._holding = False
        self._grasp_step = None
        out.statuses.append(self._status(task))
        return out

    def on_joints(self, js: JointState, now_ns: int) -> Outputs:
        """A joint state: kept for matching, and it drives the grasp sequence."""
        self._joints.append(js)
        if (
            js.tracks_commands
            and self._follows_last_command(js, js.stamp_ns)
            and (self._applied_ns is None or js.stamp_ns < self._applied_ns)
        ):
            self._applied_ns = js.stamp_ns  # the robot applied the last command by then
        task = self._active
        if task is not None and js.task_id == task.spec.task_id and js.referent is not None:
            task.referent = js.referent
        if task is None or task.state != "grasping" or self._grasp_step is None:
            return Outputs()
        return self._advance_grasp(task, js, now_ns)

    def on_constraints(self, c: Constraints, now_ns: int) -> Outputs:
        """Constraints of a frame: one controller step when they belong to the last command."""
        task = self._active
        if task is None and c.task_id is not None and c.task_id not in self._tasks:
            return self._orphan(c, now_ns)
        if task is None or task.state not in ("queued", "probing", "servoing"):
            return Outputs()
        if c.task_id is not None and c.task_id != task.spec.task_id:
            return Outputs()  # a mask of an earlier task still in flight
        self._last_fresh_ns = now_ns
        self._fresh.append(now_ns)
        js = self._joints_for(c)
        if js is None or not self._counts(c, js):
            return Outputs()
        self._used_stamp_ns = c.source_stamp_ns if c.source_stamp_ns is not None else js.stamp_ns
        out = Outputs()
        if self._holding:
            self._holding = False
        assert self._controller is not None
        error = c.error if c.found and c.error.size else None
        try:
            cmd = self._controller.step(error, js.q)
        except ValueError as exc:
            self._end(task, "failed", f"controller refused the measurement: {exc}", now_ns)
            out.commands.append(self._hold_command(task))
            out.statuses.append(self._status(task))
            return out
        if task.started_ns is None:
            task.started_ns = now_ns
        task.step = cmd.diagnostics.step
        if cmd.diagnostics.error_norm is not None:
            task.history.append((task.step, cmd.diagnostics.error_norm))
        task.error = None if error is None else np.asarray(error, float)
        out.extend(self._apply(task, cmd, js, now_ns, c))
        return out

    def recent_statuses(self, now_ns: int, within_s: float = 600.0) -> list[TaskStatus]:
        """The status of the active task and of every task that ended within ``within_s``:
        what a gateway that (re)appears needs to learn the true outcome of each."""
        horizon = now_ns - int(within_s * NS)
        return [
            self._status(t)
            for t in self._tasks.values()
            if not t.terminal or (t.finished_ns is not None and t.finished_ns >= horizon)
        ]

    def tick(self, now_ns: int, missing: Mapping[str, int] | None = None) -> Outputs:
        """The watchdog: call a few times a second. ``missing``: each needed service with no
        live instance, and since when (ns)."""
        task = self._active
        out = Outputs()
        if task is None:
            return out
        if missing and task.state in ("queued", "probing", "servoing"):
            gone = {
                name: (now_ns - since) / NS
                for name, since in missing.items()
                if now_ns - since >= self.config.vanished_fail_s * NS
            }
            if gone:
                what = ", ".join(f"{n} (for {s:.1f} s)" for n, s in sorted(gone.items()))
                return self._fail_holding(
                    task,
                    f"no live {what}: its liveliness token vanished, so it stopped or lost the "
                    "bus; the arm holds still",
                    now_ns,
                )
        if task.state == "grasping":
            if now_ns - self._grasp_sent_ns > self.config.gripper_timeout_s * NS:
                out.extend(self._grasp_timeout(task, now_ns))
            return out
        stale = (now_ns - self._last_fresh_ns) / NS
        if stale > self.config.stale_fail_s:
            return self._fail_holding(
                task,
                f"no constraints for robot {self.robot} for {stale:.1f} s: is a segmenter "
                "(with this robot's camera) and a composer running?",
                now_ns,
            )
        if (
            stale > self.hold_after_s()
            and not self._holding
            and self.latest_joints
            and self._last_cmd_ns is not None  # before the task's first command: nothing moves
        ):
            self._holding = True
            task.reason = f"constraints stale for {stale:.1f} s; holding the arm still"
            hold = self._hold_command(task)
            js = self.latest_joints
            after_last = js is not None and self._follows_last_command(js, js.stamp_ns)
            if after_last:
                self._cmd_ids.add(hold.frame_id)
            else:
                # the hold may move the arm away from where the last command left it (the
                # joints it holds were measured before): the next step needs a frame taken
                # after the hold. Otherwise it holds the state the last command reached, and a
                # frame of that state still in the pipeline is as good as a later one, so a
                # hold that comes early (a slow segmenter) costs no step.
                self._last_cmd_q = hold.q_target.copy() if hold.q_target.size else None
                self._last_cmd_ns = now_ns if hold.q_target.size else None
                self._cmd_ids = {hold.frame_id}
                self._applied_ns = None
            out.commands.append(hold)
            out.statuses.append(self._status(task))
        return out

    def _fail_holding(self, task: _Task, reason: str, now_ns: int) -> Outputs:
        """End ``task`` as failed and hold the arm where it is."""
        self._end(task, "failed", reason, now_ns)
        return Outputs(commands=[self._hold_command(task)], statuses=[self._status(task)])

    def hold_after_s(self) -> float:
        """The watchdog's hold threshold now: ``stale_hold_s``, or ``hold_factor`` times the
        median interval of the task's recent constraints when that is longer, at most
        ``stale_hold_max_s``."""
        cfg = self.config
        if len(self._fresh) < 5:
            return cfg.stale_hold_s
        t = np.asarray(self._fresh, dtype=np.int64)
        median = float(np.median(np.diff(t))) / NS
        return max(cfg.stale_hold_s, min(cfg.stale_hold_max_s, cfg.hold_factor * median))

    # ------------------------------------------------------------------ internals

    def _orphan(self, c: Constraints, now_ns: int) -> Outputs:
        """Constraints keep coming for a task this servo never started: it was started by a
        servo that died (this one, restarted, has lost its state). After
        ``ORPHAN_FRAMES`` of them the task is ended as failed, so the gateway and the sim learn
        of its end instead of waiting on it."""
        assert c.task_id is not None
        seen = self._orphans.get(c.task_id, 0) + 1
        self._orphans[c.task_id] = seen
        while len(self._orphans) > 64:
            self._orphans.pop(next(iter(self._orphans)))
        if seen < ORPHAN_FRAMES:
            return Outputs()
        spec = TaskSpec(robot=self.robot, frame_id=self._counter(), task_id=c.task_id,
                        prompt="(started before this servo)", created_ns=now_ns)  # fmt: skip
        task = self._remember_task(_Task(spec, accepted_ns=now_ns))
        self._end(task, "failed", "the servo restarted while this task ran and lost its "
                  "state (controller, Jacobian); start the task again", now_ns)  # fmt: skip
        return Outputs(statuses=[self._status(task)])

    def _remember_task(self, task: _Task) -> _Task:
        self._tasks[task.spec.task_id] = task
        while len(self._tasks) > self._remember:
            oldest = next(iter(self._tasks))
            if self._active is not None and oldest == self._active.spec.task_id:
                self._tasks[oldest] = self._tasks.pop(oldest)  # keep the active one
                continue
            del self._tasks[oldest]
        return task

    def _joints_for(self, c: Constraints) -> JointState | None:
        """The joint state captured with the constraint's camera frame (same frame id), else the
        newest one captured no later than it."""
        best: JointState | None = None
        for js in reversed(self._joints):
            if js.frame_id == c.source_frame_id and (
                c.source_stamp_ns is None or abs(js.stamp_ns - c.source_stamp_ns) < NS
            ):
                return js
            if best is None and (c.source_stamp_ns is None or js.stamp_ns <= c.source_stamp_ns):
                best = js
        return best

    def _counts(self, c: Constraints, js: JointState) -> bool:
        """Whether this frame measures the state the last command (or the task start) left."""
        stamp = c.source_stamp_ns if c.source_stamp_ns is not None else js.stamp_ns
        if self._last_cmd_ns is None or self._last_cmd_q is None:
            assert self._active is not None
            # only a state the robot reached after the task was created: the sim resets its
            # episode for the task, and a frame of the world before that is not this task's
            return stamp > self._active.spec.created_ns
        probing = self._active is not None and self._active.state == "probing"
        if self.config.settle_probes and not probing:
            # streaming, servoing: the newest frame steps, whatever command it follows; its
            # constraints and angles belong together, which is all a Broyden step needs
            return self._used_stamp_ns is None or stamp > self._used_stamp_ns
        if not self._follows_last_command(js, stamp):
            return False
        # the settle clock starts when the robot applied the command (on_joints saw it), else
        # when it was sent
        since = stamp - (self._applied_ns if self._applied_ns is not None else self._last_cmd_ns)
        if not (self.config.settle or (self.config.settle_probes and probing)):
            return True
        if (
            self._last_cmd_q.size
            and js.q.shape == self._last_cmd_q.shape
            and float(np.max(np.abs(js.q - self._last_cmd_q))) <= self.config.settle_tol
        ):
            return True
        at_rest = js.dq is None or float(np.max(np.abs(js.dq))) <= self.config.rest_rate
        if since >= self.config.min_settle_s * NS and at_rest:
            return True
        return since >= self.config.settle_timeout_s * NS

    def _follows_last_command(self, js: JointState, stamp_ns: int) -> bool:
        """Whether ``js`` (stamped ``stamp_ns``) measures a state after the last command: by the
        command the robot says it applied last when it tracks them, and always by the stamp."""
        if self._last_cmd_ns is None or stamp_ns <= self._last_cmd_ns:
            return False
        return not js.tracks_commands or js.command_id in self._cmd_ids

    def _apply(
        self, task: _Task, cmd: Command, js: JointState, now_ns: int, c: Constraints
    ) -> Outputs:
        out = Outputs()
        state = cmd.state
        if state in (ControllerState.PROBING, ControllerState.SERVOING):
            task.state = state.value
            why = cmd.reason if c.found or not c.reason else f"{cmd.reason} ({c.reason})"
            task.reason = why
            out.commands.append(self._command(task, cmd.q_cmd, now_ns))
        elif state is ControllerState.CONVERGED:
            if task.spec.grasp:
                task.state = "grasping"
                task.reason = f"converged ({cmd.reason}); lowering the gripper"
                self._grasp_step = 0
                out.commands.append(self._gripper(task, "lower", now_ns))
            else:
                self._end(task, "succeeded", f"converged: {cmd.reason}", now_ns)
                out.commands.append(self._hold_command(task))
        elif state is ControllerState.TARGET_LOST:
            detail = f" (last: {c.reason})" if c.reason else ""
            self._end(task, "failed", f"target lost: {cmd.reason}{detail}", now_ns)
            out.commands.append(self._hold_command(task))
        else:
            self._end(task, "failed", cmd.reason, now_ns)
            out.commands.append(self._hold_command(task))
        out.statuses.append(self._status(task))
        return out

    def _advance_grasp(self, task: _Task, js: JointState, now_ns: int) -> Outputs:
        out = Outputs()
        if js.stamp_ns <= self._grasp_sent_ns:
            return out  # measured before the robot got the gripper command
        step = _GRASP_STEPS[self._grasp_step or 0]
        judged = js.verdict is not None and js.task_id == task.spec.task_id
        if judged and js.verdict == "failed":
            # The robot knows the target (e.g. the fingers closed on the wrong object).
            self._end(task, "failed", f"the robot judged the grasp: {js.verdict_reason}", now_ns)
            out.commands.append(self._hold_command(task))
        elif step == "lower" and js.gripper_lowered:
            self._grasp_step = 1
            task.reason = "gripper lowered; closing"
            out.commands.append(self._gripper(task, "close", now_ns))
        elif step == "close" and js.grasped is not None:
            self._grasp_step = 2
            self._held = js.grasped
            task.reason = f"holding {js.grasped}; lifting it"
            out.commands.append(self._gripper(task, "raise", now_ns))
        elif step == "raise" and not js.gripper_lowered:
            if judged:  # a robot that judges grasps: its verdict (success) is the outcome
                held = js.grasped or self._held
                why = f"grasped {held} and lifted it; the robot judged: {js.verdict_reason}"
                self._end(task, "succeeded", why, now_ns)
            elif js.grasped is not None and js.grasped == self._held:
                self._end(task, "succeeded", f"grasped {js.grasped} and lifted it", now_ns)
            else:
                self._end(task, "failed", f"dropped {self._held} while lifting it", now_ns)
        else:
            return out
        out.statuses.append(self._status(task))
        return out

    def _grasp_timeout(self, task: _Task, now_ns: int) -> Outputs:
        step = _GRASP_STEPS[self._grasp_step or 0]
        js = self.latest_joints
        t = self.config.gripper_timeout_s
        if step == "lower":
            why = f"the gripper did not lower within {t:g} s (an object under the fingers?)"
        elif step == "close":
            opening = None if js is None else js.gripper_opening
            gap = "" if opening is None else f" (fingers closed to {opening * 1000:.1f} mm)"
            why = f"closing the gripper grasped nothing within {t:g} s{gap}"
        else:
            why = f"the gripper did not raise within {t:g} s"
        self._end(task, "failed", why, now_ns)
        out = Outputs(commands=[self._hold_command(task)])
        out.statuses.append(self._status(task))
        return out

    def _end(self, task: _Task, state: str, reason: str, now_ns: int) -> None:
        if task.spec.grasp and self.latest_joints is not None and task is self._active:
            task.grasped = self.latest_joints.grasped
        task.state = state
        task.reason = reason
        task.finished_ns = now_ns
        if self._active is task:
            self._active = None
            self._controller = None
            self._grasp_step = None

    def _command(self, task: _Task, q: np.ndarray, now_ns: int) -> JointCommand:
        self._last_cmd_q = np.asarray(q, float).copy()
        self._last_cmd_ns = now_ns
        cmd = JointCommand(
            robot=self.robot,
            frame_id=self._counter(),
            stamp_ns=now_ns,
            q_target=self._last_cmd_q,
            task_id=task.spec.task_id,
        )
        self._cmd_ids = {cmd.frame_id}
        self._applied_ns = None
        return cmd

    def _hold_command(self, task: _Task) -> JointCommand:
        js = self.latest_joints
        q = np.zeros(0) if js is None else js.q
        return JointCommand(
            robot=self.robot,
            frame_id=self._counter(),
            q_target=q,
            task_id=task.spec.task_id,
            hold=True,
        )

    def _gripper(self, task: _Task, action: str, now_ns: int) -> JointCommand:
        self._grasp_sent_ns = now_ns
        return JointCommand(
            robot=self.robot,
            frame_id=self._counter(),
            stamp_ns=now_ns,
            q_target=np.zeros(0),
            gripper=action,  # type: ignore[arg-type]
            task_id=task.spec.task_id,
            hold=True,
        )

    def _status(self, task: _Task) -> TaskStatus:
        hist = np.asarray(task.history, float).reshape(-1, 2)
        return TaskStatus(
            robot=self.robot,
            frame_id=self._counter(),
            task_id=task.spec.task_id,
            state=task.state,  # type: ignore[arg-type]
            reason=task.reason,
            step=task.step,
            history=hist,
            error=task.error,
            created_ns=task.spec.created_ns,
            started_ns=task.started_ns,
            finished_ns=task.finished_ns,
            grasped=task.grasped,
            referent=task.referent,
            correct=self._correct(task),
        )

    @staticmethod
    def _correct(task: _Task) -> bool | None:
        """Whether a finished grasp task holds the prompt's referent; None while running, for a
        task without grasp, or when the robot cannot tell the referent."""
        if not (task.terminal and task.spec.grasp and task.referent is not None):
            return None
        return task.state == "succeeded" and task.grasped == task.referent
