"""The wire contract's building blocks: the error, the field checks, array specs, the message base.

Every message carries a type name and a schema version (class attributes ``TYPE`` and
``VERSION``), the robot it concerns, a ``frame_id`` that is monotonic per producer, and
``stamp_ns`` (``time.time_ns()`` at capture, so latencies can be measured across processes on
one clock domain). The concrete messages live in :mod:`services.bus.messages`, their framing in
:mod:`services.bus.codec`; this module is what both stand on.

Pure: numpy and the standard library.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, Literal, TypeVar

import numpy as np

from services.bus import keys

__all__ = [
    "GRIPPER_ACTIONS",
    "IMAGE_ENCODINGS",
    "MESSAGE_TYPES",
    "TASK_ACTIONS",
    "TASK_STATES",
    "TERMINAL_STATES",
    "ArraySpec",
    "ContractError",
    "FrameCounter",
    "GraspVerdict",
    "GripperAction",
    "ImageEncoding",
    "Message",
    "TaskAction",
    "TaskState",
]


ImageEncoding = Literal["raw", "png"]
IMAGE_ENCODINGS: Final = ("raw", "png")
GripperAction = Literal["none", "open", "close", "lower", "raise"]

GraspVerdict = Literal["succeeded", "failed"]
"""A robot's own judgement of a grasp (only a robot that knows the target can give one)."""
GRIPPER_ACTIONS: Final = ("none", "open", "close", "lower", "raise")
TaskAction = Literal["start", "cancel"]
TASK_ACTIONS: Final = ("start", "cancel")
TaskState = Literal["queued", "probing", "servoing", "grasping", "succeeded", "failed", "cancelled"]
TASK_STATES: Final = (
    "queued",
    "probing",
    "servoing",
    "grasping",
    "succeeded",
    "failed",
    "cancelled",
)
TERMINAL_STATES: Final = frozenset({"succeeded", "failed", "cancelled"})


class ContractError(ValueError):
    """A message that breaks the wire contract: built wrong, or received in a form we refuse."""


# ------------------------------------------------------------------------------------ checks


def _int(value: Any, name: str, *, minimum: int | None = 0, optional: bool = False) -> int | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ContractError(f"{name} must be an integer, got {type(value).__name__} {value!r}")
    out = int(value)
    if minimum is not None and out < minimum:
        raise ContractError(f"{name} must be >= {minimum}, got {out}")
    return out


def _real(value: Any, name: str, *, optional: bool = False) -> float | None:
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ContractError(f"{name} must be a number, got {type(value).__name__} {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ContractError(f"{name} must be finite, got {out} (send None for 'unknown')")
    return out


def _str(value: Any, name: str, *, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    if not isinstance(value, str):
        raise ContractError(f"{name} must be a string, got {type(value).__name__} {value!r}")
    return value


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool | np.bool_):
        raise ContractError(f"{name} must be true or false, got {type(value).__name__} {value!r}")
    return bool(value)


def _choice(value: Any, name: str, choices: Sequence[str]) -> str:
    if value not in choices:
        raise ContractError(f"{name} must be one of {', '.join(choices)}; got {value!r}")
    return str(value)


def _ident(value: Any, what: str, *, optional: bool = False) -> str | None:
    if value is None and optional:
        return None
    try:
        return keys.validate_id(value, what)
    except ValueError as exc:
        raise ContractError(str(exc)) from None


def _str_tuple(value: Any, name: str) -> tuple[str, ...]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ContractError(f"{name} must be a list of strings, got {value!r}")
    return tuple(str(_str(v, f"{name}[{i}]")) for i, v in enumerate(value))


def _point(value: Any, name: str) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=np.float64) if _is_numeric(value) else None
    if arr is None or arr.ndim != 1 or not np.isfinite(arr).all():
        raise ContractError(f"{name} must be a finite 1-D list of numbers, got {value!r}")
    return tuple(float(v) for v in arr)


def _is_numeric(value: Any) -> bool:
    try:
        return np.asarray(value).dtype.kind in "biuf"
    except (TypeError, ValueError):
        return False


def _named_points(value: Any, name: str) -> dict[str, tuple[float, ...]]:
    if not isinstance(value, Mapping):
        raise ContractError(f"{name} must map names to coordinates, got {value!r}")
    return {str(_str(k, f"{name} key")): _point(v, f"{name}[{k!r}]") for k, v in value.items()}


def _json_mapping(value: Any, name: str) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        raise ContractError(f"{name} must be a mapping of JSON values, got {value!r}")
    try:
        # Through JSON once, so the sender holds exactly what the receiver will decode.
        return json.loads(json.dumps(dict(value), default=_json_default, allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise ContractError(f"{name} must contain only JSON values: {exc}") from None


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic):
        return obj.tolist()
    if isinstance(obj, tuple | set | frozenset):
        return list(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serializable")


# ------------------------------------------------------------------------------------ arrays


@dataclass(frozen=True)
class ArraySpec:
    """How one ndarray field travels: its dtype, allowed ranks, and whether it is an image."""

    dtype: np.dtype
    ndims: tuple[int, ...] = (1,)
    optional: bool = False
    image: bool = False
    """A uint8 image (HxW, or HxWx3 when 3 is in ndims): non-empty, PNG allowed."""
    width: int | None = None
    """Required size of the last axis (e.g. 2 for [step, |e|] rows)."""
    finite: bool = False
    """Every value must be finite: NaN or infinity here would be acted on (a joint target, a
    servo error), so it is refused at construction and on decode."""


_F8: Final = np.dtype("<f8")
_U1: Final = np.dtype("|u1")


def _check_array(cls_name: str, name: str, spec: ArraySpec, value: Any) -> np.ndarray | None:
    label = f"{cls_name}.{name}"
    if value is None:
        if spec.optional:
            return None
        raise ContractError(f"{label} is required (an array), got None")
    if spec.dtype == _U1:
        arr = np.asarray(value)
        if arr.dtype != np.uint8:
            raise ContractError(
                f"{label} must be uint8 (0..255), got {arr.dtype}: convert explicitly, e.g. "
                "(img * 255).round().astype(np.uint8) for a [0, 1] float map"
            )
    else:
        if not _is_numeric(value):
            raise ContractError(f"{label} must be numeric, got {value!r}")
        arr = np.asarray(value, dtype=spec.dtype)
        if spec.width is not None and arr.size == 0:
            arr = arr.reshape(0, spec.width)
    if arr.ndim not in spec.ndims:
        want = " or ".join(f"{n}-D" for n in spec.ndims)
        raise ContractError(f"{label} must be {want}, got shape {arr.shape}")
    if spec.width is not None and arr.shape[-1] != spec.width:
        raise ContractError(f"{label} rows must have {spec.width} values, got shape {arr.shape}")
    if spec.finite and arr.size and not np.isfinite(arr).all():
        bad = int(np.count_nonzero(~np.isfinite(arr)))
        raise ContractError(f"{label} must be finite, got {bad} NaN or infinite value(s)")
    if spec.image:
        if arr.size == 0:
            raise ContractError(f"{label} is an empty image {arr.shape}: send at least 1x1 pixel")
        if arr.ndim == 3 and arr.shape[2] != 3:
            raise ContractError(f"{label} must be HxW or HxWx3 (RGB), got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=spec.dtype)


# ------------------------------------------------------------------------------------ messages

MESSAGE_TYPES: dict[str, type[Message]] = {}
"""``TYPE`` -> message class, for every message this build speaks."""

M = TypeVar("M", bound="Message")

_message = dataclass(frozen=True, kw_only=True, eq=False, repr=False)
"""Messages are immutable, compare arrays by value (``__eq__`` below) and print arrays short."""


@_message
class Message:
    """Fields every message carries. Subclasses declare ``TYPE``, ``VERSION`` and ``ARRAYS``."""

    TYPE: ClassVar[str] = ""
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {}
    ROBOT_REQUIRED: ClassVar[bool] = True

    robot: str
    """The robot this message concerns (a valid key id; ``""`` only where ``ROBOT_REQUIRED``
    is False)."""
    frame_id: int
    """Monotonic per producer (see :class:`FrameCounter`); restarts at the producer's start."""
    stamp_ns: int = field(default_factory=time.time_ns)
    """``time.time_ns()`` when the content was captured (not when it was sent)."""

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if cls.TYPE:
            if cls.TYPE in MESSAGE_TYPES:
                raise TypeError(f"message type {cls.TYPE!r} is defined twice")
            MESSAGE_TYPES[cls.TYPE] = cls

    def __post_init__(self) -> None:
        name = type(self).__name__
        if self.ROBOT_REQUIRED or self.robot != "":
            self._set("robot", _ident(self.robot, f"{name}.robot id"))
        self._set("frame_id", _int(self.frame_id, f"{name}.frame_id"))
        self._set("stamp_ns", _int(self.stamp_ns, f"{name}.stamp_ns"))
        for key, spec in self.ARRAYS.items():
            self._set(key, _check_array(name, key, spec, getattr(self, key)))
        self._validate()

    def _validate(self) -> None:
        """Per-type checks and normalisation (lists -> tuples, numbers -> floats)."""

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)

    @property
    def schema(self) -> str:
        """``"<type> v<version>"``, as error messages spell it."""
        return f"{self.TYPE} v{self.VERSION}"

    @property
    def key(self) -> str:
        """The robot key this message belongs on (robot-scoped types only)."""
        if self.TYPE not in keys.TOPICS:
            raise ContractError(
                f"{type(self).__name__} has no per-robot key; send it on an explicit key"
            )
        return keys.robot_key(self.robot, self.TYPE)

    def replace(self: M, **changes: Any) -> M:
        """A copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(other, f.name)
            if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
                if not (
                    isinstance(a, np.ndarray)
                    and isinstance(b, np.ndarray)
                    and a.dtype == b.dtype
                    and np.array_equal(a, b, equal_nan=a.dtype.kind == "f")
                ):
                    return False
            elif a != b:
                return False
        return True

    __hash__ = None  # type: ignore[assignment]

    def __repr__(self) -> str:
        parts = []
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray) and v.size > 8:
                parts.append(f"{f.name}=<{v.dtype} {'x'.join(map(str, v.shape))}>")
            else:
                parts.append(f"{f.name}={v!r}")
        return f"{type(self).__name__}({', '.join(parts)})"


class FrameCounter:
    """Monotonic frame ids for one producer; thread-safe (``itertools.count`` under the GIL)."""

    def __init__(self, start: int = 0) -> None:
        self._count = itertools.count(_int(start, "FrameCounter start"))

    def __call__(self) -> int:
        return next(self._count)
