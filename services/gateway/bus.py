"""What the gateway needs from the bus, as a protocol, with an in-memory implementation.

The app (:func:`services.gateway.app.create_app`) talks only to a :class:`GatewayBus`: it sends
TaskSpecs, reads the robots and services seen, and is handed every TaskStatus; for the dashboard
it watches one robot's camera, mask and constraints (:meth:`GatewayBus.watch`,
:meth:`GatewayBus.live_view`), and it asks a segmenter instance for one-off segmentations
(:meth:`GatewayBus.segment`, failing with a :class:`SegmentError` that says why). The Zenoh
implementation is :class:`services.gateway.zenoh_bus.ZenohGatewayBus`; :class:`InMemoryBus`
stands in for it in unit tests and records what the app sent.

:class:`Outbox` is the delivery rule both share, kept pure so it can be tested on a fake
clock: a TaskSpec published right after a remote subscriber appears can be lost, so each spec
is re-published until the servo's TaskStatus shows it arrived (servos treat a repeated spec
with the same task id as one), or until it has been tried for ``give_up_s``.
"""

from __future__ import annotations

import dataclasses
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

from services.bus.messages import (
    CameraFrame,
    Constraints,
    JointState,
    MaskFrame,
    SegmentReply,
    SegmentRequest,
    TaskSpec,
    TaskStatus,
    decode,
    encode,
)
from services.gateway.settings import DEFAULT_WATCHED_SERVICES

__all__ = [
    "BusHealth",
    "GatewayBus",
    "InMemoryBus",
    "LiveView",
    "Outbox",
    "RobotSighting",
    "SegmentError",
    "SegmentHandler",
    "SegmentRefused",
    "SegmentTimeout",
    "SegmentUnavailable",
    "StatusHandler",
]

StatusHandler = Callable[[TaskStatus], object]


@dataclass(frozen=True)
class RobotSighting:
    """The last joint state a robot published, and when the gateway received it."""

    joints: JointState
    received_ns: int

    @property
    def robot(self) -> str:
        return self.joints.robot


@dataclass(frozen=True)
class BusHealth:
    """Whether the gateway can use the bus, with a line for humans."""

    ok: bool
    detail: str


@dataclass(frozen=True)
class LiveView:
    """The newest camera frame, mask and constraints of one watched robot, each with the
    gateway's receive time (``time.time_ns()``), so a viewer can drop what went stale."""

    camera: CameraFrame | None = None
    camera_ns: int = 0
    mask: MaskFrame | None = None
    mask_ns: int = 0
    constraints: Constraints | None = None
    constraints_ns: int = 0

    @property
    def revision(self) -> tuple[int, int, int]:
        """Changes whenever any of the three is replaced (the receive times only grow)."""
        return (self.camera_ns, self.mask_ns, self.constraints_ns)


class SegmentError(RuntimeError):
    """A one-off segmentation that produced no mask; the subclass says why."""


class SegmentTimeout(SegmentError):
    """The segmenter instance did not answer within the timeout (busy, or gone)."""


class SegmentRefused(SegmentError):
    """The segmenter answered with an error (its message is this exception's)."""


class SegmentUnavailable(SegmentError):
    """Nobody serves the instance's segmentation key (e.g. it runs a build without it)."""


@runtime_checkable
class GatewayBus(Protocol):
    """The gateway's view of the bus. Every method is safe to call from any thread."""

    def start(self, on_status: StatusHandler) -> None:
        """Begin receiving; ``on_status`` is called with every TaskStatus of every robot (from a
        bus thread). Called once, from the app's startup."""
        ...

    def close(self) -> None:
        """Stop receiving and release the bus (idempotent). Called from the app's shutdown."""
        ...

    def send_task(self, spec: TaskSpec) -> None:
        """Deliver ``spec`` to its robot's task key, re-publishing until acknowledged (see
        :class:`Outbox`). Must not block on the network: it runs in a request handler."""
        ...

    def robots(self) -> Mapping[str, RobotSighting]:
        """Every robot whose joint state was received since start, by robot id."""
        ...

    def live_services(self) -> Mapping[str, tuple[str, ...]]:
        """Live instance ids (sorted) by service name, for every watched service."""
        ...

    def health(self) -> BusHealth: ...

    def watch(self, robot: str) -> None:
        """Start receiving ``robot``'s camera frames, masks and constraints (reference-counted:
        each call needs one :meth:`unwatch`). Nothing is received for unwatched robots, so a
        gateway with no dashboard open costs the robots' camera links nothing."""
        ...

    def unwatch(self, robot: str) -> None:
        """Undo one :meth:`watch`; the last one stops receiving and forgets the robot's view."""
        ...

    def live_view(self, robot: str) -> LiveView:
        """The newest of what :meth:`watch` receives for ``robot`` (empty when unwatched)."""
        ...

    def segment(self, request: SegmentRequest, instance: str, timeout_s: float) -> SegmentReply:
        """Ask segmenter ``instance`` for ``request``'s mask and wait for it, at most
        ``timeout_s``. Blocks: call it from a worker thread. Raises a :class:`SegmentError`."""
        ...


SegmentHandler = Callable[[SegmentRequest], SegmentReply]
"""What :class:`InMemoryBus` calls in place of a segmenter instance."""


@dataclass
class _Pending:
    spec: TaskSpec
    added_ns: int
    due_ns: int


class Outbox:
    """TaskSpecs awaiting acknowledgement; thread-safe.

    A start spec is acknowledged by any TaskStatus of its task; a cancel spec only by a terminal
    one. A cancel replaces its task's pending start, so a start re-published after the cancel
    can never restart the task.
    """

    def __init__(
        self,
        *,
        interval_s: float = 0.25,
        give_up_s: float = 10.0,
        clock: Callable[[], int] = time.monotonic_ns,
    ) -> None:
        self.interval_ns = int(interval_s * 1e9)
        self.give_up_ns = int(give_up_s * 1e9)
        self._clock = clock
        self._lock = threading.Lock()
        self._pending: dict[str, _Pending] = {}
        self.abandoned: list[TaskSpec] = []
        """Specs dropped after ``give_up_s`` without acknowledgement (newest last, up to 100)."""

    def add(self, spec: TaskSpec) -> None:
        """Queue ``spec`` to be sent at once and then every ``interval_s``."""
        now = self._clock()
        with self._lock:
            self._pending[spec.task_id] = _Pending(spec, now, now)

    def acknowledge(self, status: TaskStatus) -> bool:
        """Drop the spec ``status`` acknowledges; True if one was dropped."""
        with self._lock:
            entry = self._pending.get(status.task_id)
            if entry is None or entry.spec.robot != status.robot:
                return False
            if entry.spec.action == "cancel" and not status.terminal:
                return False
            del self._pending[status.task_id]
            return True

    def due(self) -> list[TaskSpec]:
        """Specs to publish now, oldest first; each is then due again ``interval_s`` later."""
        now = self._clock()
        out: list[TaskSpec] = []
        with self._lock:
            for task_id, entry in list(self._pending.items()):
                if now - entry.added_ns > self.give_up_ns:
                    del self._pending[task_id]
                    self.abandoned = [*self.abandoned[-99:], entry.spec]
                elif now >= entry.due_ns:
                    out.append(entry.spec)
                    entry.due_ns = now + self.interval_ns
        return out

    def next_due_s(self, default: float = 1.0) -> float:
        """Seconds until the next spec is due (``default`` when none is pending)."""
        now = self._clock()
        with self._lock:
            if not self._pending:
                return default
            return max(0.0, min(e.due_ns for e in self._pending.values()) - now) / 1e9

    def pending(self) -> list[TaskSpec]:
        with self._lock:
            return [e.spec for e in self._pending.values()]

    def __len__(self) -> int:
        with self._lock:
            return len(self._pending)


class InMemoryBus:
    """A :class:`GatewayBus` held in memory: tests drive it and read what the app sent.

    ``see_joints`` plays a robot, ``set_instances`` a service's liveliness, ``emit_status`` a
    servo; ``sent`` lists every TaskSpec the app asked to deliver, in order. ``see_live`` plays
    the camera, segmenter and composer streams (kept whether watched or not; ``watchers``
    counts the app's watches), ``serve_segment`` a segmenter instance's one-off segmentation.
    Segmentation requests and replies go through the wire encoding, as they would on Zenoh.
    """

    def __init__(
        self,
        services: tuple[str, ...] = DEFAULT_WATCHED_SERVICES,
        *,
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self._clock = clock
        self._lock = threading.Lock()
        self._robots: dict[str, RobotSighting] = {}
        self._services: dict[str, tuple[str, ...]] = {name: () for name in services}
        self._on_status: StatusHandler | None = None
        self.sent: list[TaskSpec] = []
        self.started = False
        self.closed = False
        self.healthy = True
        self._live: dict[str, LiveView] = {}
        self.watchers: dict[str, int] = {}
        """Open :meth:`watch` calls by robot (robots with none are absent)."""
        self._segmenters: dict[str, SegmentHandler] = {}
        self.segment_requests: list[tuple[str, SegmentRequest]] = []
        """``(instance, request)`` of every :meth:`segment` call, in order."""

    def start(self, on_status: StatusHandler) -> None:
        if self.started:
            raise RuntimeError("InMemoryBus.start called twice")
        self._on_status = on_status
        self.started = True

    def close(self) -> None:
        self.closed = True

    def send_task(self, spec: TaskSpec) -> None:
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"send_task takes a TaskSpec, got {type(spec).__name__}")
        with self._lock:
            self.sent.append(spec)

    def robots(self) -> Mapping[str, RobotSighting]:
        with self._lock:
            return dict(self._robots)

    def live_services(self) -> Mapping[str, tuple[str, ...]]:
        with self._lock:
            return dict(self._services)

    def health(self) -> BusHealth:
        if self.closed or not self.healthy:
            return BusHealth(False, "in-memory bus is closed" if self.closed else "marked down")
        return BusHealth(True, "in-memory bus")

    def watch(self, robot: str) -> None:
        with self._lock:
            self.watchers[robot] = self.watchers.get(robot, 0) + 1

    def unwatch(self, robot: str) -> None:
        with self._lock:
            left = self.watchers.get(robot, 0) - 1
            if left < 0:
                raise RuntimeError(f"unwatch({robot!r}) without a matching watch")
            if left:
                self.watchers[robot] = left
            else:
                del self.watchers[robot]

    def live_view(self, robot: str) -> LiveView:
        with self._lock:
            return self._live.get(robot, LiveView())

    def segment(self, request: SegmentRequest, instance: str, timeout_s: float) -> SegmentReply:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        wire = decode(encode(request), SegmentRequest)
        with self._lock:
            self.segment_requests.append((instance, wire))
            handler = self._segmenters.get(instance)
        if handler is None:
            raise SegmentTimeout(
                f"segmenter {instance} did not answer within {timeout_s:g} s (in-memory bus: "
                "no handler registered with serve_segment)"
            )
        try:
            reply = handler(wire)
        except SegmentError:
            raise
        except Exception as exc:
            raise SegmentRefused(f"segmenter {instance}: {type(exc).__name__}: {exc}") from None
        return decode(encode(reply), SegmentReply)

    # ---------------------------------------------------------------------------- test side

    def see_live(
        self, msg: CameraFrame | MaskFrame | Constraints, received_ns: int | None = None
    ) -> None:
        """As if ``msg`` had just arrived on its robot's camera, mask or constraints key."""
        at = self._clock() if received_ns is None else received_ns
        slot = {CameraFrame: "camera", MaskFrame: "mask", Constraints: "constraints"}.get(type(msg))
        if slot is None:
            raise TypeError(f"see_live takes a CameraFrame, MaskFrame or Constraints, not {msg!r}")
        with self._lock:
            old = self._live.get(msg.robot, LiveView())
            self._live[msg.robot] = dataclasses.replace(
                old, **{slot: msg, f"{slot}_ns": max(at, getattr(old, f"{slot}_ns") + 1)}
            )

    def serve_segment(self, instance: str, handler: SegmentHandler | None) -> None:
        """Play segmenter ``instance``: ``handler`` answers its requests (raise to refuse;
        None removes it). Also sets the segmenter liveliness to the instances with a handler."""
        with self._lock:
            if handler is None:
                self._segmenters.pop(instance, None)
            else:
                self._segmenters[instance] = handler
            self._services["segmenter"] = tuple(sorted(self._segmenters))

    def see_joints(self, joints: JointState, received_ns: int | None = None) -> None:
        """As if ``joints`` had just arrived (or at ``received_ns``)."""
        at = self._clock() if received_ns is None else received_ns
        with self._lock:
            self._robots[joints.robot] = RobotSighting(joints, at)

    def set_instances(self, service: str, *instances: str) -> None:
        with self._lock:
            self._services[service] = tuple(sorted(instances))

    def emit_status(self, status: TaskStatus) -> None:
        """Hand ``status`` to the app as the Zenoh bus's status thread would."""
        if self._on_status is None:
            raise RuntimeError("the app has not started this bus (use TestClient as a context)")
        self._on_status(status)
