"""The grasp task as a pure state machine: what counts as success, and why a run failed.

Phases, in order; each ends the task with a failure when its check does not hold::

    servo   the controller drives the constraints to zero; converged -> lower,
            target_lost -> target_lost, failed -> controller_failed (out_of_reach when a joint
            is pinned at its limit)
    lower   the open fingers come down beside the target; landing on something -> blocked
    close   the fingers close; nothing between both -> closed_on_nothing
    lift    the gripper rises with what it holds
    carry   the grasp point moves ``carry_distance`` (10 cm); no path -> out_of_reach; the
            object no longer held -> dropped; it shifted in the gripper beyond the slip
            tolerance -> slipped
    succeeded

This judges the grasp as a robot can: whether *an* object was grasped and carried without
slipping. It does not know what the prompt meant; whether the grasped object is the prompt's
referent is the verdict's business (:mod:`services.sim.verdict`), so what is grasped follows
from the model's masks alone. The simulator performs each action and reports the observation
here; this module decides, so the criteria are testable without physics.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from enum import Enum

from services.composer.registry import DEFAULT_CONSTRAINTS, check_constraints
from services.composer.tracking import ROUND_ELONGATION

__all__ = [
    "FAILURES",
    "GraspTask",
    "Outcome",
    "Phase",
    "TaskConfig",
]

#: Every failure code the robot's own grasp judge can end with.
FAILURES: tuple[str, ...] = (
    "target_lost",
    "controller_failed",
    "out_of_reach",
    "blocked",
    "closed_on_nothing",
    "dropped",
    "slipped",
)


class Phase(Enum):
    SERVO = "servo"
    LOWER = "lower"
    CLOSE = "close"
    LIFT = "lift"
    CARRY = "carry"
    SUCCEEDED = "succeeded"
    FAILED = "failed"

    @property
    def terminal(self) -> bool:
        return self in (Phase.SUCCEEDED, Phase.FAILED)


@dataclass(frozen=True)
class TaskConfig:
    """Success criteria. ``carry_distance`` (m) after grasping; the held object may drift at
    most ``slip_tol_m`` / ``slip_tol_rad`` in the gripper frame meanwhile; ``round_elongation``
    is the axis ratio below which a target counts as round (line constraints dropped)."""

    constraints: tuple[str, ...] = DEFAULT_CONSTRAINTS
    carry_distance: float = 0.10
    slip_tol_m: float = 0.005
    slip_tol_rad: float = 0.05
    round_elongation: float = ROUND_ELONGATION

    def __post_init__(self) -> None:
        object.__setattr__(self, "constraints", check_constraints(self.constraints))
        if not self.carry_distance > 0:
            raise ValueError(f"carry_distance must be > 0 m, got {self.carry_distance}")
        if not (self.slip_tol_m > 0 and self.slip_tol_rad > 0):
            raise ValueError("slip tolerances must be > 0")
        if not self.round_elongation >= 1.0:
            raise ValueError(f"round_elongation must be >= 1, got {self.round_elongation}")


@dataclass(frozen=True)
class Outcome:
    success: bool
    failure: str | None
    reason: str


@dataclass
class GraspTask:
    """Feed each phase's observation; read :attr:`phase`, :attr:`held` and, at the end,
    :attr:`outcome`."""

    config: TaskConfig = field(default_factory=TaskConfig)
    labels: dict[str, str] = field(default_factory=dict)
    """Object id -> how to call it in reasons (e.g. "banana-2"); the id itself if absent."""
    phase: Phase = Phase.SERVO
    outcome: Outcome | None = None
    held: str | None = None
    """The object the fingers closed on (its id), once they did."""
    history: list[tuple[str, str]] = field(default_factory=list)
    """(phase, note) for every phase entered, for the timeline."""

    def __post_init__(self) -> None:
        self.history.append((self.phase.value, "servoing toward the masked object"))

    def _name(self, object_id: str) -> str:
        return self.labels.get(object_id, repr(object_id))

    def _to(self, phase: Phase, note: str) -> Phase:
        self.phase = phase
        self.history.append((phase.value, note))
        return phase

    def _fail(self, failure: str, reason: str) -> Phase:
        assert failure in FAILURES
        self.outcome = Outcome(False, failure, reason)
        return self._to(Phase.FAILED, reason)

    def _expect(self, phase: Phase) -> None:
        if self.phase is not phase:
            raise RuntimeError(f"task is in phase {self.phase.value!r}, not {phase.value!r}")

    def servo_ended(self, state: str, reason: str, at_joint_limit: bool = False) -> Phase:
        """The controller reached a terminal ``state`` (a ControllerState value)."""
        self._expect(Phase.SERVO)
        if state == "converged":
            return self._to(Phase.LOWER, f"converged: {reason}")
        if state == "target_lost":
            return self._fail("target_lost", f"target lost: {reason}")
        if at_joint_limit:
            return self._fail("out_of_reach", f"out of reach (a joint at its limit): {reason}")
        return self._fail("controller_failed", f"controller failed: {reason}")

    def lowered(self, blockers: Sequence[str]) -> Phase:
        self._expect(Phase.LOWER)
        if blockers:
            names = "; ".join(self._name(b) for b in blockers)
            return self._fail("blocked", f"the fingers would land on {names}")
        return self._to(Phase.CLOSE, "gripper lowered")

    def closed(self, held: str | None, reason: str) -> Phase:
        self._expect(Phase.CLOSE)
        if held is None:
            return self._fail("closed_on_nothing", f"closed without a grasp: {reason}")
        self.held = held
        return self._to(Phase.LIFT, f"holding {self._name(held)}")

    def lifted(self) -> Phase:
        self._expect(Phase.LIFT)
        return self._to(Phase.CARRY, f"lifted; carrying {self.config.carry_distance:g} m")

    def no_carry_path(self, reason: str) -> Phase:
        self._expect(Phase.CARRY)
        return self._fail("out_of_reach", f"no reachable carry path: {reason}")

    def carried(self, held: str | None, slip_m: float, slip_rad: float) -> Phase:
        """After the carry: what is held, and the largest drift of it in the gripper frame."""
        self._expect(Phase.CARRY)
        cfg = self.config
        assert self.held is not None
        name = self._name(self.held)
        if held != self.held:
            return self._fail("dropped", f"{name} was not held after the carry")
        if slip_m > cfg.slip_tol_m or slip_rad > cfg.slip_tol_rad:
            return self._fail(
                "slipped",
                f"{name} slipped {1000 * slip_m:.1f} mm / {slip_rad:.3f} rad in the gripper "
                f"(tolerance {1000 * cfg.slip_tol_m:g} mm / {cfg.slip_tol_rad:g} rad)",
            )
        self.outcome = Outcome(
            True,
            None,
            f"grasped {name} and carried it {100 * cfg.carry_distance:g} cm without slipping",
        )
        return self._to(Phase.SUCCEEDED, self.outcome.reason)
