"""The wire contract: typed messages and their compact binary framing.

Every message carries a type name and a schema version (class attributes ``TYPE`` and
``VERSION``), the robot it concerns, a ``frame_id`` that is monotonic per producer, and
``stamp_ns`` (``time.time_ns()`` at capture, so latencies can be measured across processes on
one clock domain). Payloads never use pickle: a consumer must be able to refuse what it does not
understand, and nothing received from the network may execute code.

Framing (all integers big-endian)::

    offset 0   3 bytes  magic b"PSB"
    offset 3   1 byte   framing version (1)
    offset 4   4 bytes  header length H
    offset 8   4 bytes  CRC-32 of everything after offset 12
    offset 12  H bytes  UTF-8 JSON header {"type", "version", "fields", "arrays"}
    then       blobs    one per entry of header["arrays"], in that order

Scalar fields travel in the JSON header; every ndarray field is a blob declared with its dtype,
shape and codec: ``raw`` (C-order bytes, little-endian) or ``png`` (lossless, via
``cv2.imencode``; uint8 images only, RGB order on the wire as in memory). :func:`decode` refuses a
payload whose framing, checksum, type or version is not the one expected, with a
:class:`ContractError` that says what was received, what was expected, and what to do.

Pure: numpy and the standard library; OpenCV is imported only when a PNG is encoded or decoded.
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import struct
import time
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Final, Literal, TypeVar

import numpy as np

from services.bus import keys

__all__ = [
    "FRAMING_VERSION",
    "GRIPPER_ACTIONS",
    "MAGIC",
    "MESSAGE_TYPES",
    "TASK_ACTIONS",
    "TASK_STATES",
    "TERMINAL_STATES",
    "CameraFrame",
    "Constraints",
    "ContractError",
    "FrameCounter",
    "JointCommand",
    "JointState",
    "MaskFrame",
    "Message",
    "SegmentReply",
    "SegmentRequest",
    "ServiceInfo",
    "TaskSpec",
    "TaskStatus",
    "decode",
    "decode_png",
    "encode",
    "encode_png",
    "peek",
]

MAGIC: Final = b"PSB"
FRAMING_VERSION: Final = 1
_PREFIX: Final = struct.Struct(">3sBII")
PNG_COMPRESSION: Final = 1
"""zlib level for PNG blobs, with the RLE strategy: measured on 224x224 images, that is faster
than OpenCV's default (level 1, default strategy) and 20 % smaller on rendered scenes, and as
small on probability maps; higher levels cost several times more for a few percent."""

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
    if spec.image:
        if arr.size == 0:
            raise ContractError(f"{label} is an empty image {arr.shape}: send at least 1x1 pixel")
        if arr.ndim == 3 and arr.shape[2] != 3:
            raise ContractError(f"{label} must be HxW or HxWx3 (RGB), got shape {arr.shape}")
    return np.ascontiguousarray(arr, dtype=spec.dtype)


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "PNG blobs need OpenCV: pip install opencv-python-headless (or send raw encoding)"
        ) from exc
    return cv2


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG of a uint8 HxW or HxWx3 (RGB) image; what the gateway can serve as is."""
    img = _check_array("encode_png", "image", ArraySpec(_U1, (2, 3), image=True), image)
    assert img is not None
    cv2 = _cv2()
    bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [
        cv2.IMWRITE_PNG_COMPRESSION,
        PNG_COMPRESSION,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]
    ok, buf = cv2.imencode(".png", bgr, params)
    if not ok:  # pragma: no cover - OpenCV does not fail on valid uint8 images
        raise ContractError(f"OpenCV could not PNG-encode an image of shape {img.shape}")
    return buf.tobytes()


def decode_png(data: bytes | bytearray | memoryview) -> np.ndarray:
    """PNG bytes -> uint8 HxW (gray) or HxWx3 (RGB); ``ContractError`` if they are not a PNG."""
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ContractError(f"{len(data)} bytes are not a decodable PNG image")
    if img.dtype != np.uint8:
        raise ContractError(f"PNG holds {img.dtype} pixels; only 8-bit images are accepted")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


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


def _image_encoding(msg: Message, name: str = "encoding") -> None:
    msg._set(name, _choice(getattr(msg, name), f"{type(msg).__name__}.{name}", IMAGE_ENCODINGS))


@_message
class CameraFrame(Message):
    """One camera image of a robot's scene.

    ``image`` is uint8 HxWx3 (RGB) or HxW; ``encoding`` picks the wire codec (``raw`` is
    fastest on one host; ``png`` is lossless and several times smaller for rendered scenes).
    ``camera`` is free JSON metadata: intrinsics (``fx``, ``fy``, ``cx``, ``cy``), pose, name.
    The servo is uncalibrated and never needs it; it is there for logs and tools.
    """

    TYPE: ClassVar[str] = "camera"
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"image": ArraySpec(_U1, (2, 3), image=True)}

    image: np.ndarray
    encoding: ImageEncoding = "raw"
    camera: Mapping[str, Any] = field(default_factory=dict)

    def _validate(self) -> None:
        _image_encoding(self)
        self._set("camera", _json_mapping(self.camera, "CameraFrame.camera"))

    @property
    def shape(self) -> tuple[int, int]:
        """``(height, width)``."""
        return int(self.image.shape[0]), int(self.image.shape[1])


@_message
class JointState(Message):
    """Measured arm state: joint angles (rad), rates, end-effector pose, gripper.

    Version 2 adds the robot's grasp verdict: a robot that can judge its grasp, carry and slip
    (the simulator) says so here, and the servo ends the task with that verdict instead of
    assuming success. Robots that cannot judge leave ``verdict`` as None. Version 3 adds
    ``referent``: the object the task's prompt refers to, for a robot whose world can tell (the
    simulator's description grammar); None elsewhere. It is only reported, never servoed on.
    """

    TYPE: ClassVar[str] = "joints"
    VERSION: ClassVar[int] = 3
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {
        "q": ArraySpec(_F8),
        "dq": ArraySpec(_F8, optional=True),
        "ee_pose": ArraySpec(_F8, optional=True),
    }

    q: np.ndarray
    dq: np.ndarray | None = None
    ee_pose: np.ndarray | None = None
    """End-effector pose as the robot reports it (the planar sim: x, y in metres, heading)."""
    gripper_opening: float | None = None
    """Finger opening in metres, None when the robot has no gripper sensor."""
    gripper_lowered: bool = False
    grasped: str | None = None
    """Id of the object held, None when nothing is held."""
    task_id: str | None = None
    """The task the robot is carrying out (the one ``verdict`` is about)."""
    verdict: GraspVerdict | None = None
    """The robot's judgement of that task's grasp once it has one, else None."""
    verdict_reason: str = ""
    referent: str | None = None
    """Id of the object the task's prompt refers to, when the robot's world can tell."""

    def _validate(self) -> None:
        if self.dq is not None and self.dq.shape != self.q.shape:
            raise ContractError(f"JointState.dq has shape {self.dq.shape}, q has {self.q.shape}")
        self._set("gripper_opening", _real(self.gripper_opening, "gripper_opening", optional=True))
        self._set("gripper_lowered", _bool(self.gripper_lowered, "gripper_lowered"))
        self._set("grasped", _str(self.grasped, "grasped", optional=True))
        self._set("referent", _str(self.referent, "JointState.referent", optional=True))
        self._set("task_id", _str(self.task_id, "JointState.task_id", optional=True))
        self._set("verdict_reason", _str(self.verdict_reason, "JointState.verdict_reason"))
        if self.verdict not in (None, "succeeded", "failed"):
            raise ContractError(
                f"JointState.verdict must be 'succeeded', 'failed' or null, got {self.verdict!r}"
            )
        if self.verdict is not None and self.task_id is None:
            raise ContractError("JointState.verdict needs the task_id it judges")


@_message
class JointCommand(Message):
    """A joint-space target for a robot, with an optional gripper action.

    ``q_target`` may be empty for a gripper-only command; ``hold`` asks the robot to stop and
    keep its current position (``q_target`` is then ignored).
    """

    TYPE: ClassVar[str] = "command"
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"q_target": ArraySpec(_F8)}

    q_target: np.ndarray
    gripper: GripperAction = "none"
    task_id: str | None = None
    hold: bool = False

    def _validate(self) -> None:
        self._set("gripper", _choice(self.gripper, "JointCommand.gripper", GRIPPER_ACTIONS))
        self._set("task_id", _ident(self.task_id, "task id", optional=True))
        self._set("hold", _bool(self.hold, "JointCommand.hold"))


@_message
class MaskFrame(Message):
    """The segmenter's probability map for one camera frame (probability x 255, uint8 HxW)."""

    TYPE: ClassVar[str] = "mask"
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"prob": ArraySpec(_U1, (2,), image=True)}

    source_frame_id: int
    source_stamp_ns: int
    prob: np.ndarray
    prompt: str
    segmenter: str
    """Instance id of the segmenter that produced it."""
    latency_ms: float
    """Camera capture to mask ready, as the segmenter measured it."""
    task_id: str | None = None
    encoding: ImageEncoding = "png"

    def _validate(self) -> None:
        self._set("source_frame_id", _int(self.source_frame_id, "MaskFrame.source_frame_id"))
        self._set("source_stamp_ns", _int(self.source_stamp_ns, "MaskFrame.source_stamp_ns"))
        self._set("prompt", _str(self.prompt, "MaskFrame.prompt"))
        self._set("segmenter", _ident(self.segmenter, "segmenter instance id"))
        self._set("latency_ms", _real(self.latency_ms, "MaskFrame.latency_ms"))
        self._set("task_id", _ident(self.task_id, "task id", optional=True))
        _image_encoding(self)


Segment = tuple[str, tuple[float, ...], tuple[float, ...]]


@_message
class Constraints(Message):
    """Stacked constraint errors for one frame, what the servo consumes.

    ``error`` is the weighted error vector (empty when ``found`` is False; ``reason`` says why),
    ``raw`` the unweighted one (pixels for p2p/p2l/l2l, a sine for par), ``labels`` names its
    components. ``points`` (pixel ``[x, y]``), ``lines`` (``[a, b, c]``) and ``segments``
    (``[label, [x, y], [x, y]]``) are the named geometry for overlays.
    """

    TYPE: ClassVar[str] = "constraints"
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {
        "error": ArraySpec(_F8),
        "raw": ArraySpec(_F8, optional=True),
    }

    source_frame_id: int
    found: bool
    error: np.ndarray
    task_id: str | None = None
    source_stamp_ns: int | None = None
    reason: str = ""
    constraints: tuple[str, ...] = ()
    labels: tuple[str, ...] = ()
    raw: np.ndarray | None = None
    points: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    lines: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    segments: tuple[Segment, ...] = ()
    error_px: float | None = None
    """Norm of the pixel components of ``raw``; None when there are none or nothing was found."""
    image_shape: tuple[int, int] | None = None

    def _validate(self) -> None:
        c = "Constraints"
        self._set("source_frame_id", _int(self.source_frame_id, f"{c}.source_frame_id"))
        self._set(
            "source_stamp_ns", _int(self.source_stamp_ns, f"{c}.source_stamp_ns", optional=True)
        )
        self._set("found", _bool(self.found, f"{c}.found"))
        self._set("task_id", _ident(self.task_id, "task id", optional=True))
        self._set("reason", _str(self.reason, f"{c}.reason"))
        self._set("constraints", _str_tuple(self.constraints, f"{c}.constraints"))
        self._set("labels", _str_tuple(self.labels, f"{c}.labels"))
        if self.labels and self.error.size and len(self.labels) != self.error.size:
            raise ContractError(
                f"{c} has {len(self.labels)} labels for {self.error.size} error components"
            )
        if self.raw is not None and self.error.size and self.raw.shape != self.error.shape:
            raise ContractError(f"{c}.raw has shape {self.raw.shape}, error {self.error.shape}")
        self._set("points", _named_points(self.points, f"{c}.points"))
        self._set("lines", _named_points(self.lines, f"{c}.lines"))
        segs = []
        for i, s in enumerate(self.segments):
            if isinstance(s, str) or not isinstance(s, Sequence) or len(s) != 3:
                raise ContractError(f"{c}.segments[{i}] must be [label, [x, y], [x, y]], got {s!r}")
            where = f"{c}.segments[{i}]"
            segs.append((str(_str(s[0], where)), _point(s[1], where), _point(s[2], where)))
        self._set("segments", tuple(segs))
        self._set("error_px", _real(self.error_px, f"{c}.error_px", optional=True))
        if self.image_shape is not None:
            shape = tuple(_int(v, f"{c}.image_shape", minimum=1) for v in self.image_shape)
            if len(shape) != 2:
                raise ContractError(f"{c}.image_shape must be [height, width], got {shape}")
            self._set("image_shape", shape)


@_message
class TaskSpec(Message):
    """Start or cancel a task on a robot: what to look for, which constraints to servo on.

    ``constraints`` names the composer's constraints (empty: the composer's default);
    ``options`` is free JSON tuning read by the servo (e.g. ``max_steps``, ``gain``).
    """

    TYPE: ClassVar[str] = "task"
    VERSION: ClassVar[int] = 1

    task_id: str
    prompt: str = ""
    constraints: tuple[str, ...] = ()
    grasp: bool = False
    action: TaskAction = "start"
    created_ns: int = field(default_factory=time.time_ns)
    options: Mapping[str, Any] = field(default_factory=dict)

    def _validate(self) -> None:
        self._set("task_id", _ident(self.task_id, "task id"))
        self._set("action", _choice(self.action, "TaskSpec.action", TASK_ACTIONS))
        self._set("prompt", _str(self.prompt, "TaskSpec.prompt"))
        if self.action == "start" and not self.prompt.strip():
            raise ContractError("TaskSpec.prompt is empty: a task needs a referring expression")
        self._set("constraints", _str_tuple(self.constraints, "TaskSpec.constraints"))
        self._set("grasp", _bool(self.grasp, "TaskSpec.grasp"))
        self._set("created_ns", _int(self.created_ns, "TaskSpec.created_ns"))
        self._set("options", _json_mapping(self.options, "TaskSpec.options"))


@_message
class TaskStatus(Message):
    """Progress of a task. ``history`` is ``[[step, |e|], ...]``; ``error`` the latest vector.

    Version 2 adds the honest verdict of a grasp: ``grasped`` (the object held at the end, as
    the robot names it), ``referent`` (the object the prompt refers to, when the robot's world
    can tell) and ``correct`` (whether they are the same; None when the referent is unknown).
    """

    TYPE: ClassVar[str] = "status"
    VERSION: ClassVar[int] = 2
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {
        "history": ArraySpec(_F8, (2,), width=2),
        "error": ArraySpec(_F8, optional=True),
    }

    task_id: str
    state: TaskState
    reason: str = ""
    step: int = 0
    history: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    error: np.ndarray | None = None
    created_ns: int | None = None
    started_ns: int | None = None
    finished_ns: int | None = None
    grasped: str | None = None
    referent: str | None = None
    correct: bool | None = None

    def _validate(self) -> None:
        self._set("task_id", _ident(self.task_id, "task id"))
        self._set("grasped", _str(self.grasped, "TaskStatus.grasped", optional=True))
        self._set("referent", _str(self.referent, "TaskStatus.referent", optional=True))
        if self.correct is not None:
            self._set("correct", _bool(self.correct, "TaskStatus.correct"))
        self._set("state", _choice(self.state, "TaskStatus.state", TASK_STATES))
        self._set("reason", _str(self.reason, "TaskStatus.reason"))
        self._set("step", _int(self.step, "TaskStatus.step"))
        for name in ("created_ns", "started_ns", "finished_ns"):
            self._set(name, _int(getattr(self, name), f"TaskStatus.{name}", optional=True))

    @property
    def terminal(self) -> bool:
        """True once the task succeeded, failed or was cancelled."""
        return self.state in TERMINAL_STATES


@_message
class ServiceInfo(Message):
    """What a running instance says about itself (served next to its liveliness token)."""

    TYPE: ClassVar[str] = "service_info"
    VERSION: ClassVar[int] = 1
    ROBOT_REQUIRED: ClassVar[bool] = False

    robot: str = ""
    frame_id: int = 0
    service: str
    instance: str
    version: str = ""
    pid: int = 0
    host: str = ""
    started_ns: int = field(default_factory=time.time_ns)
    robots: tuple[str, ...] = ()
    """Robots the instance currently serves (e.g. those it owns by rendezvous hashing)."""
    details: Mapping[str, Any] = field(default_factory=dict)

    def _validate(self) -> None:
        self._set("service", _ident(self.service, "service name"))
        self._set("instance", _ident(self.instance, "instance id"))
        self._set("version", _str(self.version, "ServiceInfo.version"))
        self._set("pid", _int(self.pid, "ServiceInfo.pid"))
        self._set("host", _str(self.host, "ServiceInfo.host"))
        self._set("started_ns", _int(self.started_ns, "ServiceInfo.started_ns"))
        self._set("robots", tuple(_ident(r, "robot id") for r in self.robots))
        self._set("details", _json_mapping(self.details, "ServiceInfo.details"))


@_message
class SegmentRequest(Message):
    """One-off segmentation (the gateway's POST /v1/segment): image + prompt."""

    TYPE: ClassVar[str] = "segment_request"
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"image": ArraySpec(_U1, (2, 3), image=True)}
    ROBOT_REQUIRED: ClassVar[bool] = False

    robot: str = ""
    image: np.ndarray
    prompt: str
    encoding: ImageEncoding = "png"

    def _validate(self) -> None:
        self._set("prompt", _str(self.prompt, "SegmentRequest.prompt"))
        if not self.prompt.strip():
            raise ContractError("SegmentRequest.prompt is empty: say what to segment")
        _image_encoding(self)


@_message
class SegmentReply(Message):
    """The answer to a :class:`SegmentRequest`: probability x 255 as uint8 HxW."""

    TYPE: ClassVar[str] = "segment_reply"
    VERSION: ClassVar[int] = 1
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"prob": ArraySpec(_U1, (2,), image=True)}
    ROBOT_REQUIRED: ClassVar[bool] = False

    robot: str = ""
    request_frame_id: int
    prob: np.ndarray
    prompt: str
    segmenter: str
    latency_ms: float
    encoding: ImageEncoding = "png"

    def _validate(self) -> None:
        self._set("request_frame_id", _int(self.request_frame_id, "request_frame_id"))
        self._set("prompt", _str(self.prompt, "SegmentReply.prompt"))
        self._set("segmenter", _ident(self.segmenter, "segmenter instance id"))
        self._set("latency_ms", _real(self.latency_ms, "SegmentReply.latency_ms"))
        _image_encoding(self)


# ------------------------------------------------------------------------------------ framing


class FrameCounter:
    """Monotonic frame ids for one producer; thread-safe (``itertools.count`` under the GIL)."""

    def __init__(self, start: int = 0) -> None:
        self._count = itertools.count(_int(start, "FrameCounter start"))

    def __call__(self) -> int:
        return next(self._count)


def encode(msg: Message) -> bytes:
    """Serialise a message to its framed bytes."""
    cls = type(msg)
    if not isinstance(msg, Message) or MESSAGE_TYPES.get(cls.TYPE) is not cls:
        raise ContractError(f"cannot encode {type(msg).__name__}: not a registered bus message")
    codec = getattr(msg, "encoding", "raw")
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(msg):
        if f.name not in cls.ARRAYS:
            fields[f.name] = getattr(msg, f.name)
    arrays: list[dict[str, Any]] = []
    blobs: list[bytes | memoryview] = []
    for name, spec in cls.ARRAYS.items():
        arr = getattr(msg, name)
        if arr is None:
            continue
        use_png = spec.image and codec == "png"
        blob = encode_png(arr) if use_png else memoryview(arr.reshape(-1).view(np.uint8))
        arrays.append(
            {
                "name": name,
                "codec": "png" if use_png else "raw",
                "dtype": arr.dtype.str,
                "shape": list(arr.shape),
                "nbytes": len(blob),
            }
        )
        blobs.append(blob)
    try:
        header = json.dumps(
            {"type": cls.TYPE, "version": cls.VERSION, "fields": fields, "arrays": arrays},
            separators=(",", ":"),
            allow_nan=False,
            default=_json_default,
        ).encode()
    except (TypeError, ValueError) as exc:
        raise ContractError(f"cannot encode {msg.schema}: a field is not JSON: {exc}") from None
    crc = zlib.crc32(header)
    for blob in blobs:
        crc = zlib.crc32(blob, crc)
    return b"".join([_PREFIX.pack(MAGIC, FRAMING_VERSION, len(header), crc), header, *blobs])


def _as_buffer(payload: Any) -> bytes | bytearray | memoryview:
    if isinstance(payload, bytes | bytearray | memoryview):
        return payload
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes, without importing zenoh
    if callable(to_bytes):
        return to_bytes()
    raise ContractError(f"cannot decode a {type(payload).__name__}; pass bytes or zenoh.ZBytes")


def _read_header(buf: bytes | bytearray | memoryview) -> tuple[dict[str, Any], int]:
    n = len(buf)
    if n < _PREFIX.size:
        raise ContractError(
            f"payload is {n} bytes, shorter than the {_PREFIX.size}-byte frame prefix: truncated, "
            "or not a promptservo bus message"
        )
    magic, framing, hlen, crc = _PREFIX.unpack_from(buf)
    if magic != MAGIC:
        raise ContractError(
            f"payload starts with {bytes(buf[:4])!r}, not the promptservo magic {MAGIC!r}: "
            "something that does not speak the promptservo bus contract publishes on this key"
        )
    if framing != FRAMING_VERSION:
        raise ContractError(
            f"payload uses framing v{framing}, this build reads framing v{FRAMING_VERSION}: "
            "upgrade the producer or the consumer so both use the same promptservo version"
        )
    if _PREFIX.size + hlen > n:
        raise ContractError(
            f"payload is truncated: header claims {hlen} bytes but only {n - _PREFIX.size} follow"
        )
    if zlib.crc32(memoryview(buf)[_PREFIX.size :]) != crc:
        raise ContractError(f"payload is corrupted: CRC-32 mismatch over its {n} bytes")
    try:
        header = json.loads(bytes(buf[_PREFIX.size : _PREFIX.size + hlen]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ContractError(f"payload header is not valid JSON: {exc}") from None
    if not isinstance(header, dict) or not {"type", "version", "fields", "arrays"} <= set(header):
        raise ContractError("payload header lacks type/version/fields/arrays")
    return header, _PREFIX.size + hlen


def peek(payload: Any) -> tuple[str, int]:
    """``(type, version)`` of a framed payload, without decoding its fields."""
    header, _ = _read_header(_as_buffer(payload))
    return str(header["type"]), int(header["version"])


def _speaks(cls: type[Message]) -> str:
    return f"{cls.TYPE} v{cls.VERSION} ({cls.__name__})"


def decode(payload: Any, expected_type: type[M] | None = None) -> M:
    """Parse framed bytes (or a ``zenoh.ZBytes``) into a message; refuse anything off-contract.

    With ``expected_type``, a message of another type is refused too: a consumer subscribed to
    camera keys must not act on a mask that was published there by mistake.
    """
    buf = _as_buffer(payload)
    header, offset = _read_header(buf)
    kind, version = header["type"], header["version"]
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if expected_type is not None and cls is not expected_type:
        raise ContractError(
            f"expected {_speaks(expected_type)} but received {kind} v{version}: check that the "
            f"producer publishes {expected_type.__name__} on this key (and nothing else does)"
        )
    if cls is None:
        raise ContractError(
            f"received unknown message type {kind!r} v{version}; this build speaks "
            f"{', '.join(sorted(MESSAGE_TYPES))}: upgrade the consumer, or fix the producer"
        )
    if version != cls.VERSION:
        newer = "producer" if isinstance(version, int) and version > cls.VERSION else "consumer"
        raise ContractError(
            f"received {kind} v{version} but this consumer speaks {kind} v{cls.VERSION}; the "
            f"{newer} is newer: upgrade the producer or consumer so both speak the same {kind} "
            "version"
        )
    values: dict[str, Any] = dict(header["fields"]) if isinstance(header["fields"], dict) else {}
    arrays = header["arrays"] if isinstance(header["arrays"], list) else []
    for entry in arrays:
        name, arr, offset = _read_array(cls, entry, buf, offset)
        values[name] = arr
    if offset != len(buf):
        raise ContractError(f"payload has {len(buf) - offset} unexpected bytes after its arrays")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ContractError(
            f"{kind} v{version} payload has fields {unknown} that {_speaks(cls)} does not define: "
            "producer and consumer disagree on the schema without a version bump"
        )
    missing = [
        f.name
        for f in dataclasses.fields(cls)
        if f.name not in values
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ContractError(f"{kind} v{version} payload lacks required fields {missing}")
    try:
        return cls(**values)  # type: ignore[return-value]
    except ContractError as exc:
        raise ContractError(f"received {kind} v{version} with invalid content: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ContractError(f"received {kind} v{version} that does not fit: {exc}") from None


def _read_array(
    cls: type[Message], entry: Any, buf: bytes | bytearray | memoryview, offset: int
) -> tuple[str, np.ndarray, int]:
    try:
        name, codec, dtype = str(entry["name"]), str(entry["codec"]), np.dtype(entry["dtype"])
        shape = tuple(int(s) for s in entry["shape"])
        nbytes = int(entry["nbytes"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ContractError(f"malformed array entry {entry!r} in {cls.TYPE}: {exc}") from None
    spec = cls.ARRAYS.get(name)
    if spec is None:
        raise ContractError(f"{cls.TYPE} v{cls.VERSION} has no array field {name!r}")
    if dtype != spec.dtype:
        raise ContractError(f"{cls.TYPE}.{name} arrived as {dtype.str}, expected {spec.dtype.str}")
    if nbytes < 0 or offset + nbytes > len(buf) or any(s < 0 for s in shape):
        raise ContractError(f"{cls.TYPE}.{name} declares {nbytes} bytes beyond the payload end")
    blob = memoryview(buf)[offset : offset + nbytes]
    if codec == "raw":
        if math.prod(shape) * dtype.itemsize != nbytes:
            raise ContractError(
                f"{cls.TYPE}.{name}: shape {list(shape)} of {dtype.str} needs "
                f"{math.prod(shape) * dtype.itemsize} bytes, the blob has {nbytes}"
            )
        arr = np.frombuffer(blob, dtype=dtype).reshape(shape).copy()
    elif codec == "png" and spec.image:
        arr = decode_png(blob)
        if arr.shape != shape:
            raise ContractError(
                f"{cls.TYPE}.{name}: PNG decodes to {arr.shape}, header declares {shape}"
            )
    else:
        raise ContractError(f"{cls.TYPE}.{name} uses codec {codec!r}; expected raw or png")
    return name, arr, offset + nbytes


_EXPECTED_TYPES: Final = set(keys.TOPICS) | {"service_info", "segment_request", "segment_reply"}
if set(MESSAGE_TYPES) != _EXPECTED_TYPES:  # pragma: no cover - guards edits to this module
    raise RuntimeError(f"message registry {sorted(MESSAGE_TYPES)} != {sorted(_EXPECTED_TYPES)}")
