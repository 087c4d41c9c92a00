"""The gateway's bus over Zenoh: what :class:`~services.gateway.bus.GatewayBus` promises.

On :meth:`ZenohGatewayBus.start` it declares, on one session:

* the liveliness token ``promptservo/alive/gateway/<instance>`` (kept referenced: a token that
  is garbage-collected is undeclared, and the gateway would vanish from the launcher's view);
* a FIFO subscriber on ``promptservo/robots/*/status`` (every TaskStatus, in order, handed to
  the app and used to acknowledge pending specs);
* a ring subscriber on ``promptservo/robots/*/joints`` (newest states win; only the latest per
  robot is kept, so a fast robot cannot stall Zenoh's threads);
* a :class:`~services.bus.runtime.LivelinessWatcher` per watched service;
* a delivery thread that publishes pending TaskSpecs on ``promptservo/robots/<robot>/task``
  until acknowledged (:class:`~services.gateway.bus.Outbox`).

While a robot is watched (the dashboard's stream), ring subscribers of one on its ``camera``,
``mask`` and ``constraints`` keys; they are read, and their messages decoded, only when a
viewer asks for the :meth:`~ZenohGatewayBus.live_view`, so decoding runs at the viewer's rate
and not the camera's. One-off segmentation is a query on ``promptservo/segment/<instance>``.

No work happens in Zenoh callbacks: each subscriber is read by its own thread. Those threads
(status, joints, delivery) are supervised: a loop that survives any exception from decoding or
handling a message (logged, counted), and a watchdog thread that restarts one that died anyway
within ``_WATCHDOG_S``. :meth:`ZenohGatewayBus.health` (``/healthz``) reports every thread that
is not running, and how often each was restarted (D8).
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh

from services.bus import keys
from services.bus.messages import (
    CameraFrame,
    Constraints,
    ContractError,
    FrameCounter,
    JointState,
    MaskFrame,
    SegmentReply,
    SegmentRequest,
    TaskSpec,
    TaskStatus,
    decode,
    encode,
)
from services.bus.runtime import (
    FifoSubscriber,
    LatestSubscriber,
    LivelinessWatcher,
    declare_liveliness,
    default_instance_id,
    publish,
)
from services.bus.session import BusSettings, open_session
from services.gateway.bus import (
    BusHealth,
    LiveView,
    Outbox,
    RobotSighting,
    SegmentRefused,
    SegmentTimeout,
    SegmentUnavailable,
    StatusHandler,
)
from services.gateway.settings import DEFAULT_WATCHED_SERVICES

__all__ = ["SERVICE_NAME", "ZenohGatewayBus"]

log = logging.getLogger("promptservo.gateway")

SERVICE_NAME = "gateway"

_ZENOH_TIMEOUT = "Timeout"
"""The error reply Zenoh itself sends when a query times out (a Responder's errors always read
``<ExceptionType>: <message>``)."""
_WATCHDOG_S = 0.25
"""How often the watchdog checks the gateway's threads."""
_EARLY_END = 0.5
"""A segmentation query that ends with no reply before this fraction of its timeout found no
queryable at all (Zenoh finalises such a query at once), rather than a slow one."""


class _Watched:
    """One watched robot: its three ring subscribers, the views read so far, and how many
    watchers hold it."""

    def __init__(self, session: zenoh.Session, robot: str) -> None:
        self.count = 0
        self.lock = threading.Lock()
        self.view = LiveView()
        self.camera = LatestSubscriber(session, keys.camera_key(robot), CameraFrame)
        self.mask = LatestSubscriber(session, keys.mask_key(robot), MaskFrame)
        self.constraints = LatestSubscriber(session, keys.constraints_key(robot), Constraints)

    def read(self, now_ns: int) -> LiveView:
        with self.lock:
            view = self.view
            for name in ("camera", "mask", "constraints"):
                sub: LatestSubscriber[Any] = getattr(self, name)
                newest = None
                while (msg := sub.try_recv()) is not None:
                    newest = msg
                if newest is not None:
                    at = max(now_ns, getattr(view, f"{name}_ns") + 1)
                    view = dataclasses.replace(view, **{name: newest, f"{name}_ns": at})
            self.view = view
            return view

    def close(self) -> None:
        for sub in (self.camera, self.mask, self.constraints):
            with contextlib.suppress(Exception):
                sub.close()


class _Supervised:
    """A named daemon thread running ``target`` that :meth:`check` starts again if it died
    while the bus is open."""

    def __init__(self, name: str, target: Callable[[], None]) -> None:
        self.name = name
        self._target = target
        self.restarts = 0
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._target, name=self.name, daemon=True)
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def check(self) -> bool:
        """Restart the thread if it is dead; True when it had to."""
        if self.alive:
            return False
        self.restarts += 1
        log.error("gateway thread %s is not running: restarting it (restart %d)",
                  self.name, self.restarts)  # fmt: skip
        self.start()
        return True

    def join(self, timeout: float) -> None:
        if self._thread is not None:
            self._thread.join(timeout)


class ZenohGatewayBus:
    """A :class:`~services.gateway.bus.GatewayBus` on a Zenoh session.

    Build it on an open session (``owns_session=True`` closes the session with the bus) or with
    :meth:`open` from :class:`~services.bus.session.BusSettings`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        instance: str | None = None,
        services: Sequence[str] = DEFAULT_WATCHED_SERVICES,
        republish_interval_s: float = 0.25,
        give_up_s: float = 10.0,
        owns_session: bool = False,
        describe: str = "",
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.session = session
        self.instance = keys.validate_id(instance or default_instance_id("gw"), "instance id")
        self.services = tuple(dict.fromkeys(keys.validate_id(s, "service name") for s in services))
        self.outbox = Outbox(interval_s=republish_interval_s, give_up_s=give_up_s)
        self._owns_session = owns_session
        self._describe = describe or f"zenoh session {session.zid()}"
        self._clock = clock
        self._lock = threading.Lock()
        self._robots: dict[str, RobotSighting] = {}
        self._on_status: StatusHandler | None = None
        self._token: zenoh.LivelinessToken | None = None
        self._watchers: dict[str, LivelinessWatcher] = {}
        self._status_sub: FifoSubscriber[TaskStatus] | None = None
        self._joints_sub: LatestSubscriber[JointState] | None = None
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._threads: dict[str, _Supervised] = {}
        self._watchdog: threading.Thread | None = None
        self.consumer_errors = 0
        """Exceptions raised while receiving or handling a message (each logged)."""
        self._closed = False
        self._frames = FrameCounter()
        self._watched: dict[str, _Watched] = {}
        self._watch_lock = threading.Lock()
        self.published = 0
        """TaskSpec puts so far (re-publications included)."""

    @classmethod
    def open(cls, settings: BusSettings, **kwargs: Any) -> ZenohGatewayBus:
        """Open a session from ``settings`` (``BusConfigError`` if it cannot) and own it; the
        keyword arguments are the constructor's."""
        session = open_session(settings)
        try:
            return cls(session, owns_session=True, describe=settings.describe(), **kwargs)
        except BaseException:
            session.close()
            raise

    # ---------------------------------------------------------------------------- protocol

    def start(self, on_status: StatusHandler) -> None:
        if self._on_status is not None or self._closed:
            raise RuntimeError("ZenohGatewayBus.start may be called once, before close")
        self._on_status = on_status
        status_sub = self._status_sub = FifoSubscriber(
            self.session, keys.all_robots_key("status"), TaskStatus, capacity=1024
        )
        joints_sub = self._joints_sub = LatestSubscriber(
            self.session, keys.all_robots_key("joints"), JointState, capacity=256
        )
        self._watchers = {s: LivelinessWatcher(self.session, s) for s in self.services}
        self._threads = {
            t.name: t
            for t in (
                _Supervised(
                    "gateway:status", lambda: self._consume(status_sub, self._handle_status)
                ),
                _Supervised(
                    "gateway:joints", lambda: self._consume(joints_sub, self._handle_joints)
                ),
                _Supervised("gateway:delivery", self._deliver_loop),
            )
        }
        for t in self._threads.values():
            t.start()
        self._watchdog = threading.Thread(
            target=self._watch_threads, name="gateway:watchdog", daemon=True
        )
        self._watchdog.start()
        # Announced last, once the bus side is ready; uvicorn opens the HTTP socket right after
        # startup, so an HTTP client should still poll /healthz rather than trust the token.
        self._token = declare_liveliness(self.session, SERVICE_NAME, self.instance)
        log.info("gateway %s on the bus (%s)", self.instance, self._describe)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        self._wake.set()
        if self._watchdog is not None:
            self._watchdog.join(2.0)
        delivery = self._threads.get("gateway:delivery")
        if delivery is not None:
            delivery.join(2.0)
        if self._token is not None:
            with contextlib.suppress(zenoh.ZError):
                self._token.undeclare()
            self._token = None
        with self._watch_lock:
            watched, self._watched = list(self._watched.values()), {}
        for closable in (self._status_sub, self._joints_sub, *self._watchers.values(), *watched):
            if closable is not None:
                with contextlib.suppress(Exception):
                    closable.close()
        if self._owns_session and not self.session.is_closed():
            self.session.close()

    def send_task(self, spec: TaskSpec) -> None:
        if not isinstance(spec, TaskSpec):
            raise TypeError(f"send_task takes a TaskSpec, got {type(spec).__name__}")
        if self._closed:
            raise RuntimeError("the gateway bus is closed")
        self.outbox.add(spec)
        self._wake.set()

    def robots(self) -> Mapping[str, RobotSighting]:
        with self._lock:
            return dict(self._robots)

    def live_services(self) -> Mapping[str, tuple[str, ...]]:
        return {name: tuple(sorted(w.instances)) for name, w in self._watchers.items()}

    def health(self) -> BusHealth:
        if self._closed or self.session.is_closed():
            return BusHealth(False, "the Zenoh session is closed")
        if self._on_status is None:
            return BusHealth(False, "the gateway bus has not started")
        dead = [name for name, t in self._threads.items() if not t.alive]
        restarted = {name: t.restarts for name, t in self._threads.items() if t.restarts}
        note = (
            "; restarted threads: " + ", ".join(f"{n} x{c}" for n, c in restarted.items())
            if restarted
            else ""
        )
        if self._watchdog is not None and not self._watchdog.is_alive():
            dead.append("gateway:watchdog")
        if dead:
            return BusHealth(
                False, f"gateway thread(s) not running: {', '.join(dead)}{note}; see the log"
            )
        return BusHealth(True, f"{self._describe}, instance {self.instance}{note}")

    def thread_states(self) -> dict[str, dict[str, object]]:
        """Each supervised thread: whether it runs, and how often it was restarted."""
        return {n: {"alive": t.alive, "restarts": t.restarts} for n, t in self._threads.items()}

    def watch(self, robot: str) -> None:
        keys.validate_id(robot)
        with self._watch_lock:
            if self._closed:
                raise RuntimeError("the gateway bus is closed")
            entry = self._watched.get(robot)
            if entry is None:
                entry = self._watched[robot] = _Watched(self.session, robot)
                log.info("watching %s's camera, mask and constraints", robot)
            entry.count += 1

    def unwatch(self, robot: str) -> None:
        with self._watch_lock:
            entry = self._watched.get(robot)
            if entry is None:
                return  # closed meanwhile, or never watched
            entry.count -= 1
            if entry.count > 0:
                return
            del self._watched[robot]
        entry.close()
        log.info("stopped watching %s", robot)

    def live_view(self, robot: str) -> LiveView:
        with self._watch_lock:
            entry = self._watched.get(robot)
        return entry.read(self._clock()) if entry is not None else LiveView()

    def segment(self, request: SegmentRequest, instance: str, timeout_s: float) -> SegmentReply:
        if timeout_s <= 0:
            raise ValueError(f"timeout_s must be > 0, got {timeout_s}")
        key = keys.segment_key(instance)
        payload = encode(request.replace(frame_id=self._frames()))
        t0 = time.monotonic()
        try:
            replies = self.session.get(
                key, payload=payload, target=zenoh.QueryTarget.BEST_MATCHING, timeout=timeout_s
            )
            for reply in replies:
                if reply.ok is not None:
                    try:
                        return decode(reply.ok.payload, SegmentReply)
                    except ContractError as exc:
                        why = f"segmenter {instance} sent a reply this gateway cannot read: {exc}"
                        raise SegmentRefused(why) from None
                if reply.err is not None:
                    why = reply.err.payload.to_string()
                    if why == _ZENOH_TIMEOUT:
                        break
                    raise SegmentRefused(f"segmenter {instance} refused: {why}")
        except zenoh.ZError as exc:
            raise SegmentUnavailable(f"could not query {key}: {exc}") from None
        waited = time.monotonic() - t0
        if waited < _EARLY_END * timeout_s:
            raise SegmentUnavailable(
                f"nothing answers on {key}, though segmenter {instance} is alive: it may run a "
                "build without one-off segmentation; update it"
            )
        raise SegmentTimeout(
            f"segmenter {instance} did not answer within {timeout_s:g} s (busy or gone?)"
        )

    # ---------------------------------------------------------------------------- threads

    def _consume(
        self, sub: FifoSubscriber[Any] | LatestSubscriber[Any], fn: Callable[[Any], object]
    ) -> None:
        """Hand every message of ``sub`` to ``fn`` until the bus closes; an exception from
        receiving or from ``fn`` is logged and counted, and the loop goes on."""
        while not self._stop.is_set() and not sub.closed:
            try:
                msg = sub.recv()  # blocks (no polling); None once the subscriber is closed
                if msg is not None:
                    fn(msg)
            except Exception:
                self.consumer_errors += 1
                log.exception("gateway consumer of %s failed (error %d); going on", sub.key,
                              self.consumer_errors)  # fmt: skip

    def _watch_threads(self) -> None:
        while not self._stop.wait(_WATCHDOG_S):
            for t in self._threads.values():
                if self._stop.is_set():
                    return
                t.check()

    def _handle_status(self, status: TaskStatus) -> None:
        self.outbox.acknowledge(status)
        if self._on_status is not None:
            self._on_status(status)

    def _handle_joints(self, joints: JointState) -> None:
        sighting = RobotSighting(joints, self._clock())
        with self._lock:
            self._robots[joints.robot] = sighting

    def _deliver_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()  # before reading the outbox: a spec added from now on wakes us
            for spec in self.outbox.due():
                try:
                    publish(self.session, spec.replace(frame_id=self._frames()))
                    self.published += 1
                except (zenoh.ZError, ContractError) as exc:
                    if self._stop.is_set():
                        return
                    log.warning("could not publish task %s %s: %s", spec.action, spec.task_id, exc)
            self._wake.wait(self.outbox.next_due_s(default=1.0))
