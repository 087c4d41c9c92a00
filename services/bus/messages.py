"""The wire contract: the typed messages every service exchanges.

Every message carries a type name and a schema version (class attributes ``TYPE`` and
``VERSION``), the robot it concerns, a ``frame_id`` that is monotonic per producer, and
``stamp_ns`` (``time.time_ns()`` at capture, so latencies can be measured across processes on
one clock domain). The field checks, array specs and the :class:`Message` base live in
:mod:`services.bus.contract`; the binary framing (``encode``, ``decode``, ``peek``, PNG blobs)
in :mod:`services.bus.codec`. Both are re-exported here, so ``services.bus.messages`` stays the
one import a service needs.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import field
from typing import Any, ClassVar, Final

import numpy as np

from services.bus import keys
from services.bus.codec import (
    FRAMING_VERSION,
    MAGIC,
    PNG_COMPRESSION,
    decode,
    decode_png,
    encode,
    encode_png,
    peek,
)
from services.bus.contract import (
    _F8,
    _U1,
    GRIPPER_ACTIONS,
    IMAGE_ENCODINGS,
    MESSAGE_TYPES,
    TASK_ACTIONS,
    TASK_STATES,
    TERMINAL_STATES,
    ArraySpec,
    ContractError,
    FrameCounter,
    GraspVerdict,
    GripperAction,
    ImageEncoding,
    M,
    Message,
    TaskAction,
    TaskState,
    _bool,
    _choice,
    _ident,
    _int,
    _json_mapping,
    _message,
    _named_points,
    _point,
    _real,
    _str,
    _str_tuple,
)

__all__ = [
    "FRAMING_VERSION",
    "GRIPPER_ACTIONS",
    "IMAGE_ENCODINGS",
    "MAGIC",
    "MESSAGE_TYPES",
    "PNG_COMPRESSION",
    "TASK_ACTIONS",
    "TASK_STATES",
    "TERMINAL_STATES",
    "ArraySpec",
    "CameraFrame",
    "Constraints",
    "ContractError",
    "FrameCounter",
    "GraspVerdict",
    "GripperAction",
    "ImageEncoding",
    "JointCommand",
    "JointState",
    "M",
    "MaskFrame",
    "Message",
    "SegmentReply",
    "SegmentRequest",
    "ServiceInfo",
    "TaskAction",
    "TaskSpec",
    "TaskState",
    "TaskStatus",
    "absence_reason",
    "decode",
    "decode_png",
    "encode",
    "encode_png",
    "judged_absent",
    "peek",
]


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
    Version 4 adds ``command_id`` and ``tracks_commands``: the ``frame_id`` of the last
    :class:`JointCommand` the robot applied, so the servo knows which command a measurement
    follows. Send times and state
    stamps cannot tell: a hold the robot applies late is stamped after a newer command was sent.
    """

    TYPE: ClassVar[str] = "joints"
    VERSION: ClassVar[int] = 4
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {
        "q": ArraySpec(_F8, finite=True),
        "dq": ArraySpec(_F8, optional=True, finite=True),
        "ee_pose": ArraySpec(_F8, optional=True, finite=True),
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
    command_id: int | None = None
    """``frame_id`` of the last command applied; None before any (or when not tracked)."""
    tracks_commands: bool = False
    """The robot reports ``command_id``. False (a robot that does not say): the servo orders
    measurements by their stamps alone."""

    def _validate(self) -> None:
        if self.dq is not None and self.dq.shape != self.q.shape:
            raise ContractError(f"JointState.dq has shape {self.dq.shape}, q has {self.q.shape}")
        self._set("gripper_opening", _real(self.gripper_opening, "gripper_opening", optional=True))
        self._set("gripper_lowered", _bool(self.gripper_lowered, "gripper_lowered"))
        self._set("grasped", _str(self.grasped, "grasped", optional=True))
        self._set("referent", _str(self.referent, "JointState.referent", optional=True))
        self._set("task_id", _str(self.task_id, "JointState.task_id", optional=True))
        self._set("command_id", _int(self.command_id, "JointState.command_id", optional=True))
        self._set("tracks_commands", _bool(self.tracks_commands, "JointState.tracks_commands"))
        if self.command_id is not None and not self.tracks_commands:
            raise ContractError("JointState.command_id needs tracks_commands=true")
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
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"q_target": ArraySpec(_F8, finite=True)}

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
    """The segmenter's probability map for one camera frame (probability x 255, uint8 HxW).

    Version 2 adds ``infer_ms`` and ``batch``: the forward pass that made the mask, as the
    segmenter timed it, and how many frames (robots) it segmented at once, so that a
    consumer can tell inference from queueing and the bus in ``latency_ms``. Version 3 adds
    ``presence`` and ``presence_threshold``: the model's judgement that the prompt's referent
    is in view, so that an empty map can say "judged not in view" rather than only "empty".
    """

    TYPE: ClassVar[str] = "mask"
    VERSION: ClassVar[int] = 3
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
    infer_ms: float | None = None
    """The forward pass (model or oracle) that made this mask, in ms; None when not timed."""
    batch: int = 1
    """Frames segmented in that forward pass."""
    presence: float | None = None
    """Probability in [0, 1] that the prompt's referent is in view (the model's presence head);
    None for a model without one, or the oracle."""
    presence_threshold: float | None = None
    """Below this ``presence`` the segmenter empties the map; sent with ``presence``."""

    def _validate(self) -> None:
        self._set("source_frame_id", _int(self.source_frame_id, "MaskFrame.source_frame_id"))
        _presence(self, "MaskFrame")
        self._set("infer_ms", _real(self.infer_ms, "MaskFrame.infer_ms", optional=True))
        if self.infer_ms is not None and self.infer_ms < 0:
            raise ContractError(f"MaskFrame.infer_ms must be >= 0, got {self.infer_ms}")
        self._set("batch", _int(self.batch, "MaskFrame.batch", minimum=1))
        self._set("source_stamp_ns", _int(self.source_stamp_ns, "MaskFrame.source_stamp_ns"))
        self._set("prompt", _str(self.prompt, "MaskFrame.prompt"))
        self._set("segmenter", _ident(self.segmenter, "segmenter instance id"))
        self._set("latency_ms", _real(self.latency_ms, "MaskFrame.latency_ms"))
        self._set("task_id", _ident(self.task_id, "task id", optional=True))
        _image_encoding(self)


def _presence(msg: MaskFrame | SegmentReply, owner: str) -> None:
    """``presence`` and ``presence_threshold``: both None, or both probabilities in [0, 1]."""
    for name in ("presence", "presence_threshold"):
        value = _real(getattr(msg, name), f"{owner}.{name}", optional=True)
        if value is not None and not 0.0 <= value <= 1.0:
            raise ContractError(f"{owner}.{name} must be a probability in [0, 1], got {value}")
        msg._set(name, value)
    if (msg.presence is None) != (msg.presence_threshold is None):
        raise ContractError(
            f"{owner}.presence and {owner}.presence_threshold travel together: send both "
            f"or neither (got {msg.presence} and {msg.presence_threshold})"
        )


def judged_absent(msg: MaskFrame | SegmentReply) -> bool:
    """Whether the model judged the prompt's referent not in view: its presence below the
    threshold, where the segmenter emptied the map (False without a judgement)."""
    p, t = msg.presence, msg.presence_threshold
    return p is not None and t is not None and p < t


def absence_reason(msg: MaskFrame | SegmentReply) -> str | None:
    """Why the map is empty when the model judged the prompt's referent not in view, in words
    a person can act on; None otherwise (:func:`judged_absent`)."""
    if not judged_absent(msg):
        return None
    p, t = msg.presence, msg.presence_threshold
    return f"the segmenter judged {msg.prompt!r} not in view (presence {p:.3f} < {t:.3f})"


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
        "error": ArraySpec(_F8, finite=True),
        "raw": ArraySpec(_F8, optional=True, finite=True),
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
        "history": ArraySpec(_F8, (2,), width=2, finite=True),
        "error": ArraySpec(_F8, optional=True, finite=True),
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


def _joint_limits(value: Any, name: str) -> dict[str, tuple[tuple[float, ...], tuple[float, ...]]]:
    if not isinstance(value, Mapping):
        raise ContractError(f"{name} must map robot ids to [q_min, q_max], got {value!r}"[:300])
    out = {}
    for robot, pair in value.items():
        where = f"{name}[{robot!r}]"
        rid = str(_ident(robot, "robot id"))
        if isinstance(pair, str) or not isinstance(pair, Sequence) or len(pair) != 2:
            raise ContractError(f"{where} must be [q_min, q_max], got {pair!r}"[:300])
        lo, hi = (tuple(float(_real(v, where)) for v in _seq(side, where)) for side in pair)
        if len(lo) != len(hi) or not lo:
            raise ContractError(f"{where}: q_min and q_max need the same, non-zero length")
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise ContractError(f"{where}: every q_min must be below its q_max")
        out[rid] = (lo, hi)
    return out


def _seq(value: Any, where: str) -> Sequence[Any]:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise ContractError(f"{where} must be a list of numbers, got {value!r}"[:300])
    return value


def _active_tasks(value: Any, name: str) -> dict[str, tuple[str, str]]:
    if not isinstance(value, Mapping):
        raise ContractError(f"{name} must map robot ids to [task_id, prompt], got {value!r}"[:300])
    out = {}
    for robot, pair in value.items():
        where = f"{name}[{robot!r}]"
        if isinstance(pair, str) or not isinstance(pair, Sequence) or len(pair) != 2:
            raise ContractError(f"{where} must be [task_id, prompt], got {pair!r}"[:300])
        rid = str(_ident(robot, "robot id"))
        out[rid] = (str(_ident(pair[0], "task id")), str(_str(pair[1], where)))
    return out


@_message
class ServiceInfo(Message):
    """What a running instance says about itself (served next to its liveliness token).

    Version 2 types what travelled untyped in ``details`` before: ``joint_limits`` (robot ->
    ``(q_min, q_max)``, served by a robot's driver so the servo clamps its commands) and
    ``active_tasks`` (robot -> ``(task_id, prompt)``, served by a segmenter so an instance
    started later adopts the running tasks). ``details`` stays for free-form facts.
    """

    TYPE: ClassVar[str] = "service_info"
    VERSION: ClassVar[int] = 2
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
    joint_limits: Mapping[str, tuple[tuple[float, ...], tuple[float, ...]]] = field(
        default_factory=dict
    )
    active_tasks: Mapping[str, tuple[str, str]] = field(default_factory=dict)

    def _validate(self) -> None:
        self._set("joint_limits", _joint_limits(self.joint_limits, "ServiceInfo.joint_limits"))
        self._set("active_tasks", _active_tasks(self.active_tasks, "ServiceInfo.active_tasks"))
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
    """The answer to a :class:`SegmentRequest`: probability x 255 as uint8 HxW.

    Version 2 adds ``presence`` and ``presence_threshold``, as :class:`MaskFrame` v3.
    """

    TYPE: ClassVar[str] = "segment_reply"
    VERSION: ClassVar[int] = 2
    ARRAYS: ClassVar[Mapping[str, ArraySpec]] = {"prob": ArraySpec(_U1, (2,), image=True)}
    ROBOT_REQUIRED: ClassVar[bool] = False

    robot: str = ""
    request_frame_id: int
    prob: np.ndarray
    prompt: str
    segmenter: str
    latency_ms: float
    encoding: ImageEncoding = "png"
    presence: float | None = None
    """As :attr:`MaskFrame.presence`."""
    presence_threshold: float | None = None
    """As :attr:`MaskFrame.presence_threshold`."""

    def _validate(self) -> None:
        self._set("request_frame_id", _int(self.request_frame_id, "request_frame_id"))
        _presence(self, "SegmentReply")
        self._set("prompt", _str(self.prompt, "SegmentReply.prompt"))
        self._set("segmenter", _ident(self.segmenter, "segmenter instance id"))
        self._set("latency_ms", _real(self.latency_ms, "SegmentReply.latency_ms"))
        _image_encoding(self)


_EXPECTED_TYPES: Final = set(keys.TOPICS) | {"service_info", "segment_request", "segment_reply"}
if set(MESSAGE_TYPES) != _EXPECTED_TYPES:  # pragma: no cover - guards edits to this module
    raise RuntimeError(f"message registry {sorted(MESSAGE_TYPES)} != {sorted(_EXPECTED_TYPES)}")
