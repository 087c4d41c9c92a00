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

No work happens in Zenoh callbacks: each subscriber is read by its own thread.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import zenoh

from services.bus import keys
from services.bus.messages import ContractError, FrameCounter, JointState, TaskSpec, TaskStatus
from services.bus.runtime import (
    FifoSubscriber,
    LatestSubscriber,
    LivelinessWatcher,
    declare_liveliness,
    default_instance_id,
    publish,
)
from services.bus.session import BusSettings, open_session
from services.gateway.bus import BusHealth, Outbox, RobotSighting, StatusHandler
from services.gateway.settings import DEFAULT_WATCHED_SERVICES

__all__ = ["SERVICE_NAME", "ZenohGatewayBus"]

log = logging.getLogger("promptservo.gateway")

SERVICE_NAME = "gateway"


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
        self._delivery: threading.Thread | None = None
        self._closed = False
        self._frames = FrameCounter()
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
        self._status_sub = FifoSubscriber(
            self.session, keys.all_robots_key("status"), TaskStatus, capacity=1024
        )
        self._status_sub.run_in_thread(self._handle_status, name="gateway:status")
        self._joints_sub = LatestSubscriber(
            self.session, keys.all_robots_key("joints"), JointState, capacity=256
        )
        self._joints_sub.run_in_thread(self._handle_joints, name="gateway:joints")
        self._watchers = {s: LivelinessWatcher(self.session, s) for s in self.services}
        self._delivery = threading.Thread(
            target=self._deliver_loop, name="gateway:delivery", daemon=True
        )
        self._delivery.start()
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
        if self._delivery is not None:
            self._delivery.join(2.0)
        if self._token is not None:
            with contextlib.suppress(zenoh.ZError):
                self._token.undeclare()
            self._token = None
        for closable in (self._status_sub, self._joints_sub, *self._watchers.values()):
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
        if self._delivery is not None and not self._delivery.is_alive():
            return BusHealth(False, "the task delivery thread stopped; see the gateway log")
        return BusHealth(True, f"{self._describe}, instance {self.instance}")

    # ---------------------------------------------------------------------------- threads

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
