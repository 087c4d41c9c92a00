"""Request and response bodies of the REST API (pydantic), and how records become them.

Validation that needs only the body lives here, so FastAPI answers 422 with the field's
location before a handler runs: an unknown constraint (``loc: ["body", "constraints", i]``,
listing the valid ones), an empty or over-long prompt, a robot id that cannot be a bus key, an
unexpected field. Checks that need the bus (is the robot connected?) are the handler's.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator
from pydantic_core import PydanticCustomError

from services.bus import keys
from services.bus.messages import TaskState
from services.composer.constraints import CONSTRAINTS
from services.gateway.bus import RobotSighting
from services.gateway.registry import TaskEvent, TaskRecord
from services.gateway.settings import (
    DEFAULT_CONSTRAINTS,
    MAX_PROMPT_LENGTH,
    PROMPT_PATTERN,
    prompt_problem,
    strip_prompt,
)

__all__ = [
    "CONSTRAINT_NAMES",
    "ConstraintName",
    "ErrorMessage",
    "Health",
    "JointsView",
    "RobotView",
    "ServicesView",
    "Task",
    "TaskCreate",
    "TaskEventView",
    "TaskSummary",
    "to_datetime",
]

CONSTRAINT_NAMES: tuple[str, ...] = tuple(CONSTRAINTS)
"""The composer's constraints: p2p (point-to-point), p2l (point-to-line), l2l (line-to-line),
par (parallel lines)."""

ConstraintName = Literal[CONSTRAINT_NAMES]  # type: ignore[valid-type]


def to_datetime(ns: int | None) -> datetime | None:
    """``time.time_ns()`` -> an aware UTC datetime (None stays None)."""
    return None if ns is None else datetime.fromtimestamp(ns / 1e9, tz=UTC)


# ------------------------------------------------------------------------------------ requests


def _error(kind: str, message: str) -> PydanticCustomError:
    """A 422 entry with its own ``type`` and ``message`` as is (no "Value error, " prefix; the
    message goes in as context, so braces in user input cannot break the template)."""
    return PydanticCustomError(kind, "{message}", {"message": message})


class TaskCreate(BaseModel):
    """A task: find what ``prompt`` refers to and servo ``robot``'s arm onto it."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={
            "examples": [
                {
                    "robot": "robot-0",
                    "prompt": "grasp the yellow banana",
                    "constraints": ["p2p", "par"],
                    "grasp": True,
                }
            ]
        },
    )

    robot: str | None = Field(
        default=None,
        description="Robot id; may be omitted while exactly one robot is connected.",
        examples=["robot-0"],
    )
    prompt: str = Field(
        description=(
            f"Referring expression of the target, 1-{MAX_PROMPT_LENGTH} characters "
            "(surrounding whitespace is dropped)."
        ),
        json_schema_extra={
            "minLength": 1,
            "maxLength": MAX_PROMPT_LENGTH,
            "pattern": PROMPT_PATTERN,
        },
        examples=["grasp the yellow banana"],
    )
    constraints: list[ConstraintName] = Field(
        default_factory=lambda: list(DEFAULT_CONSTRAINTS),
        min_length=1,
        description=(
            "Geometric constraints to servo on: p2p point-to-point, p2l point-to-line, "
            "l2l line-to-line, par parallel lines."
        ),
    )
    grasp: bool = Field(
        default=True,
        strict=True,  # true or false only: "yes", 1 or "true" are refused, not guessed at
        description="Close the gripper on the target at the end.",
    )

    @field_validator("robot")
    @classmethod
    def _robot_id(cls, value: str | None) -> str | None:
        if value is None:
            return None
        try:
            return keys.validate_id(value, "robot id")
        except ValueError as exc:
            raise _error("robot_id_invalid", str(exc)) from None

    @field_validator("prompt")
    @classmethod
    def _prompt(cls, value: str) -> str:
        problem = prompt_problem(value)
        text = strip_prompt(value)
        if problem is not None:
            kind = (
                "prompt_invalid"
                if "control character" in problem
                else "prompt_empty"
                if not text
                else "prompt_too_long"
            )
            raise _error(kind, problem)
        return text

    @field_validator("constraints")
    @classmethod
    def _no_repeats(cls, value: list[str]) -> list[str]:
        repeated = sorted({c for c in value if value.count(c) > 1})
        if repeated:
            raise _error(
                "constraint_repeated",
                f"constraint(s) {', '.join(repeated)} given more than once; name each once",
            )
        return value


# ------------------------------------------------------------------------------------ responses


class ErrorMessage(BaseModel):
    """FastAPI's error body for 404, 409 and 503."""

    detail: str


class TaskEventView(BaseModel):
    state: TaskState
    reason: str
    at: datetime

    @classmethod
    def from_event(cls, event: TaskEvent) -> TaskEventView:
        at = to_datetime(event.at_ns)
        assert at is not None
        return cls(state=event.state, reason=event.reason, at=at)


class TaskSummary(BaseModel):
    """A task without its history (what ``GET /v1/tasks`` lists)."""

    id: str
    robot: str
    prompt: str
    constraints: list[str]
    grasp: bool
    state: TaskState = Field(
        description="queued, probing, servoing, grasping, succeeded, failed or cancelled"
    )
    reason: str = Field(description="Why the task is in its state (set by the servo or gateway).")
    grasped: str | None = Field(
        default=None, description="The object held when a grasp task ended (the robot's name)."
    )
    referent: str | None = Field(
        default=None,
        description="The object the prompt refers to, when the robot's world can tell (the sim).",
    )
    correct: bool | None = Field(
        default=None,
        description="Whether the grasped object is the referent: true, false, or null (unknown).",
    )
    step: int = Field(description="Servo steps taken so far.")
    error_norm: float | None = Field(description="Latest |e| (None before the first step).")
    cancel_requested: bool
    created: datetime
    started: datetime | None = Field(description="When a servo began working on it.")
    updated: datetime
    finished: datetime | None

    @classmethod
    def fields_of(cls, record: TaskRecord) -> dict[str, Any]:
        return {
            "id": record.id,
            "robot": record.robot,
            "prompt": record.prompt,
            "constraints": list(record.constraints),
            "grasp": record.grasp,
            "state": record.state,
            "reason": record.reason,
            "grasped": record.grasped,
            "referent": record.referent,
            "correct": record.correct,
            "step": record.step,
            "error_norm": record.error_norm,
            "cancel_requested": record.cancel_requested_ns is not None,
            "created": to_datetime(record.created_ns),
            "started": to_datetime(record.started_ns),
            "updated": to_datetime(record.updated_ns),
            "finished": to_datetime(record.finished_ns),
        }

    @classmethod
    def from_record(cls, record: TaskRecord) -> TaskSummary:
        return cls(**cls.fields_of(record))


class Task(TaskSummary):
    """A task with its error history and state changes."""

    error: list[float] | None = Field(description="Latest error vector from the servo.")
    history: list[tuple[int, float]] = Field(description="[[step, |e|], ...], oldest first.")
    events: list[TaskEventView] = Field(description="Each change of state or reason.")

    @classmethod
    def from_record(cls, record: TaskRecord) -> Task:
        return cls(
            **cls.fields_of(record),
            error=list(record.error) if record.error is not None else None,
            history=[(int(s), float(e)) for s, e in record.history],
            events=[TaskEventView.from_event(e) for e in record.events],
        )


class JointsView(BaseModel):
    """A robot's last joint state as it published it."""

    frame_id: int
    stamp: datetime
    q: list[float] = Field(description="Joint angles, rad.")
    dq: list[float] | None = Field(description="Joint rates, rad/s.")
    ee_pose: list[float] | None = Field(description="End-effector pose as the robot reports it.")
    gripper_opening: float | None
    gripper_lowered: bool
    grasped: str | None = Field(description="Id of the object held, if any.")


class RobotView(BaseModel):
    id: str
    connected: bool = Field(description="A joint state arrived within the robot timeout.")
    busy: bool = Field(description="The robot has an active task.")
    active_task: str | None
    active_state: TaskState | None
    last_seen: datetime
    seen_ago_s: float
    joints: JointsView

    @classmethod
    def from_sighting(
        cls,
        sighting: RobotSighting,
        *,
        now_ns: int,
        timeout_s: float,
        active: TaskRecord | None,
    ) -> RobotView:
        j = sighting.joints
        ago = max(0.0, (now_ns - sighting.received_ns) / 1e9)
        last_seen, stamp = to_datetime(sighting.received_ns), to_datetime(j.stamp_ns)
        assert last_seen is not None and stamp is not None

        def listed(a: Any) -> list[float] | None:
            return None if a is None else [float(v) for v in a]

        return cls(
            id=j.robot,
            connected=ago <= timeout_s,
            busy=active is not None,
            active_task=active.id if active else None,
            active_state=active.state if active else None,
            last_seen=last_seen,
            seen_ago_s=round(ago, 3),
            joints=JointsView(
                frame_id=j.frame_id,
                stamp=stamp,
                q=[float(v) for v in j.q],
                dq=listed(j.dq),
                ee_pose=listed(j.ee_pose),
                gripper_opening=j.gripper_opening,
                gripper_lowered=j.gripper_lowered,
                grasped=j.grasped,
            ),
        )


class ServicesView(BaseModel):
    services: dict[str, list[str]] = Field(
        description="Live instance ids by service name (from liveliness tokens)."
    )
    required: list[str] = Field(description="Services a task needs.")
    missing: list[str] = Field(description="Required services with no live instance.")
    ready: bool = Field(description="Every required service has a live instance.")


class Health(BaseModel):
    status: Literal["ok", "unavailable"]
    bus: str
    ready: bool = Field(description="Every required service is live (tasks can be accepted).")
    missing_services: list[str]
    robots_connected: int
    tasks_active: int
    uptime_s: float
