"""The thin shell every service shares: publishing, channel subscribers, liveliness, work
sharing by rendezvous hashing, request/reply, clean shutdown, and an in-process router.

Zenoh runs subscriber callbacks on its own receive threads, so nothing here does real work in
a callback: subscribers read from a channel (``RingChannel(1)``: newest frame wins, for camera
streams; ``FifoChannel(n)``: every message in order, for tasks and commands) and the heavy
consumer reads it in its own thread (:meth:`ChannelSubscriber.run_in_thread`).
"""

from __future__ import annotations

import atexit
import contextlib
import hashlib
import logging
import os
import signal
import socket
import threading
import time
import weakref
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from types import FrameType
from typing import Any, Final, Generic, TypeVar

import zenoh

from services import __version__
from services.bus import keys
from services.bus.messages import (
    ContractError,
    Message,
    ServiceInfo,
    decode,
    encode,
)
from services.bus.session import BusSettings, open_session

__all__ = [
    "TOPIC_QOS",
    "BusRequestError",
    "ChannelSubscriber",
    "FifoSubscriber",
    "LatestSubscriber",
    "LivelinessWatcher",
    "MessagePublisher",
    "Qos",
    "Responder",
    "ShutdownFlag",
    "declare_liveliness",
    "declare_publisher",
    "decode_sample",
    "default_instance_id",
    "install_signal_handlers",
    "live_instances",
    "open_router",
    "publish",
    "query_info",
    "rendezvous_assign",
    "rendezvous_owner",
    "rendezvous_score",
    "request",
    "run_router",
    "serve_info",
]

log = logging.getLogger("promptservo.bus")

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

_OPEN: weakref.WeakSet[Any] = weakref.WeakSet()
"""Subscribers, watchers and responders not closed yet."""


@atexit.register
def _close_open_channels() -> None:
    """Close what the program left open, while the interpreter is still whole.

    With eclipse-zenoh 1.10, a process that exits while a daemon thread is blocked in a Zenoh
    ``recv()`` aborts ("FATAL: exception not rethrown", status 134): the thread wakes during
    interpreter finalisation, cannot retake the GIL, and is unwound through Rust frames.
    Closing first wakes those threads with an ordinary ``ZError`` and they end cleanly.
    """
    for obj in list(_OPEN):
        with contextlib.suppress(Exception):
            obj.close()


def _join(threads: Iterable[threading.Thread], timeout: float = 2.0) -> None:
    me = threading.current_thread()
    for t in threads:
        if t is not me:
            t.join(timeout)


# ------------------------------------------------------------------------------------ publish


@dataclass(frozen=True)
class Qos:
    """Delivery policy of one topic."""

    block: bool
    """Block the producer when the link is congested (never lose it) instead of dropping."""
    priority: zenoh.Priority
    express: bool
    """Send at once instead of batching: small, latency-critical messages."""


TOPIC_QOS: Final[dict[str, Qos]] = {
    # A stale frame is worth nothing: drop under congestion rather than stall the camera loop.
    "camera": Qos(False, zenoh.Priority.DATA, False),
    "mask": Qos(False, zenoh.Priority.DATA, False),
    "constraints": Qos(False, zenoh.Priority.DATA_HIGH, True),
    "joints": Qos(False, zenoh.Priority.DATA_HIGH, True),
    # Commands and task control must arrive; they are tiny, so blocking costs nothing.
    "command": Qos(True, zenoh.Priority.INTERACTIVE_HIGH, True),
    "task": Qos(True, zenoh.Priority.INTERACTIVE_LOW, True),
    "status": Qos(True, zenoh.Priority.DATA_HIGH, True),
}


def _check_key_fits(key: str, msg: Message) -> None:
    """A message on a robot key must be of that key's topic and robot."""
    if not key.startswith(keys.ROBOTS + "/"):
        return
    try:
        robot, topic = keys.parse_robot_key(key)
    except ValueError as exc:
        raise ContractError(str(exc)) from None
    if topic != msg.TYPE or robot != msg.robot:
        raise ContractError(
            f"{msg.schema} for robot {msg.robot!r} does not belong on {key!r} "
            f"(that key carries {topic} of robot {robot!r})"
        )


class MessagePublisher:
    """A declared Zenoh publisher that encodes messages and checks they fit its key."""

    def __init__(self, session: zenoh.Session, key: str, qos: Qos | None = None) -> None:
        qos = qos or Qos(False, zenoh.Priority.DATA, False)
        self.key = key
        self._pub = session.declare_publisher(
            key,
            congestion_control=(
                zenoh.CongestionControl.BLOCK if qos.block else zenoh.CongestionControl.DROP
            ),
            priority=qos.priority,
            express=qos.express,
        )

    def put(self, msg: Message) -> int:
        """Encode and publish; returns the payload size in bytes."""
        _check_key_fits(self.key, msg)
        payload = encode(msg)
        self._pub.put(payload)
        return len(payload)

    def close(self) -> None:
        self._pub.undeclare()

    def __enter__(self) -> MessagePublisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def declare_publisher(session: zenoh.Session, robot: str, topic: str) -> MessagePublisher:
    """Publisher for ``promptservo/robots/<robot>/<topic>`` with that topic's :data:`TOPIC_QOS`."""
    return MessagePublisher(session, keys.robot_key(robot, topic), TOPIC_QOS[topic])


def publish(session: zenoh.Session, msg: Message, key: str | None = None) -> int:
    """One-off publish (declare a :class:`MessagePublisher` for streams); returns bytes sent."""
    key = key if key is not None else msg.key
    _check_key_fits(key, msg)
    qos = TOPIC_QOS.get(msg.TYPE, Qos(True, zenoh.Priority.DATA, False))
    payload = encode(msg)
    session.put(
        key,
        payload,
        congestion_control=(
            zenoh.CongestionControl.BLOCK if qos.block else zenoh.CongestionControl.DROP
        ),
        priority=qos.priority,
        express=qos.express,
    )
    return len(payload)


# ------------------------------------------------------------------------------------ subscribe


def decode_sample(sample: zenoh.Sample, expected_type: type[M] | None = None) -> M:
    """Decode a received sample and check that it fits the key it arrived on."""
    msg = decode(sample.payload, expected_type)
    _check_key_fits(str(sample.key_expr), msg)
    return msg


class ChannelSubscriber(Generic[M]):
    """A subscriber over a Zenoh channel, read (and decoded) by the consumer's own thread.

    Messages that break the contract are counted in ``rejected``, logged, and skipped: one bad
    producer must not stop a service. ``recv`` returns None on timeout and once closed.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        message_type: type[M] | None,
        handler: Any,
    ) -> None:
        self.key = key
        self.message_type = message_type
        self.rejected = 0
        self.last_error: ContractError | None = None
        self._closed = threading.Event()
        self._sub = session.declare_subscriber(key, handler)
        # Read from the handler, not the subscriber: a thread blocked in recv() holds a borrow
        # of the object it called, and undeclaring that same object would fail.
        self._channel = self._sub.handler
        self._threads: list[threading.Thread] = []
        _OPEN.add(self)

    @property
    def closed(self) -> bool:
        return self._closed.is_set()

    def _accept(self, sample: zenoh.Sample | None) -> M | None:
        if sample is None or sample.kind != zenoh.SampleKind.PUT:
            return None
        try:
            return decode_sample(sample, self.message_type)
        except ContractError as exc:
            self.rejected += 1
            self.last_error = exc
            if self.rejected == 1 or self.rejected % 100 == 0:
                log.warning("rejected message %d on %s: %s", self.rejected, sample.key_expr, exc)
            return None

    def try_recv(self) -> M | None:
        """The next message if one is waiting, else None (never blocks)."""
        while not self.closed:
            try:
                sample = self._channel.try_recv()
            except zenoh.ZError:
                self._closed.set()
                return None
            if sample is None:
                return None
            msg = self._accept(sample)
            if msg is not None:
                return msg
        return None

    def recv(self, timeout: float | None = None) -> M | None:
        """Wait for the next message, at most ``timeout`` seconds (None: until one or closed)."""
        if timeout is None:
            while not self.closed:
                try:
                    sample = self._channel.recv()  # releases the GIL; raises once closed
                except zenoh.ZError:
                    self._closed.set()
                    return None
                msg = self._accept(sample)
                if msg is not None:
                    return msg
            return None
        deadline = time.monotonic() + timeout
        pause = 0.0002
        while True:
            msg = self.try_recv()
            if msg is not None or self.closed:
                return msg
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            # Zenoh channels have no timed recv: poll, backing off to 2 ms (adds at most that
            # much latency; loops that can block should iterate or use run_in_thread instead).
            time.sleep(min(pause, left))
            pause = min(pause * 2, 0.002)

    def __iter__(self) -> Iterator[M]:
        while True:
            msg = self.recv()
            if msg is None:
                return
            yield msg

    def run_in_thread(
        self,
        fn: Callable[[M], object],
        *,
        stop: threading.Event | ShutdownFlag | None = None,
        name: str | None = None,
    ) -> threading.Thread:
        """Call ``fn(msg)`` for each message in a daemon thread until closed or ``stop`` is set.

        The loop blocks in ``recv()`` (no polling, so no added latency); setting ``stop`` closes
        this subscriber, which wakes it. An exception in ``fn`` is logged and the loop goes on.
        """

        def loop() -> None:
            for msg in self:
                try:
                    fn(msg)
                except Exception:
                    log.exception("consumer of %s failed on %s", self.key, msg.schema)

        thread = threading.Thread(target=loop, name=name or f"consume:{self.key}", daemon=True)
        self._threads.append(thread)
        thread.start()
        if stop is not None:

            def close_on_stop() -> None:
                while not stop.wait(0.5):
                    if not thread.is_alive():
                        return
                self.close()

            threading.Thread(target=close_on_stop, name=f"stop:{self.key}", daemon=True).start()
        return thread

    def close(self) -> None:
        """Undeclare; a blocked ``recv`` returns None and consumer threads end (joined)."""
        if not self._closed.is_set():
            self._closed.set()
            with contextlib.suppress(zenoh.ZError):  # the session was closed first
                self._sub.undeclare()
            _OPEN.discard(self)
        _join(self._threads)

    def __enter__(self) -> ChannelSubscriber[M]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class LatestSubscriber(ChannelSubscriber[M]):
    """Newest-frame-wins: a ``RingChannel(capacity)`` keeps only the latest ``capacity`` samples.

    For camera, mask and constraint streams: a consumer slower than the stream always works on
    the freshest frame and Zenoh's threads never wait for it.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        message_type: type[M] | None = None,
        *,
        capacity: int = 1,
    ) -> None:
        super().__init__(session, key, message_type, zenoh.handlers.RingChannel(capacity))


class FifoSubscriber(ChannelSubscriber[M]):
    """Every message, in order: a ``FifoChannel(capacity)``, for tasks, commands and status.

    When the channel is full Zenoh's receive thread waits for the consumer, so keep up (or use
    :class:`LatestSubscriber` for streams where only the newest matters).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        message_type: type[M] | None = None,
        *,
        capacity: int = 256,
    ) -> None:
        super().__init__(session, key, message_type, zenoh.handlers.FifoChannel(capacity))


# ------------------------------------------------------------------------------------ liveliness


def default_instance_id(prefix: str | None = None) -> str:
    """A unique, key-safe instance id: ``[prefix-]<host>-<pid>``."""
    host = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())
    host = host.strip("-._")[:40] or "host"
    parts = [prefix, host, str(os.getpid())] if prefix else [host, str(os.getpid())]
    return keys.validate_id("-".join(parts)[: keys.MAX_ID_LENGTH], "instance id")


def declare_liveliness(
    session: zenoh.Session, service: str, instance: str
) -> zenoh.LivelinessToken:
    """Announce ``instance`` of ``service`` as alive until the token is undeclared or the session
    ends (a crashed process disappears too, once its link drops).

    Keep the returned token referenced for as long as the service runs: Zenoh undeclares a
    token when it is garbage-collected, and the instance would silently vanish.
    """
    return session.liveliness().declare_token(keys.alive_key(service, instance))


def live_instances(session: zenoh.Session, service: str, timeout: float = 1.0) -> list[str]:
    """Instance ids of ``service`` alive now, sorted (a liveliness query).

    In a session that also holds a liveliness subscriber (e.g. a :class:`LivelinessWatcher`),
    eclipse-zenoh 1.10 sometimes finalises such a query at once with no replies (measured here:
    about 1 in 10; on a loaded machine "at once" can take well over 10 ms). An empty answer is
    therefore asked again, up to four more times, 20 ms apart: a service that truly has no
    instances costs about 100 ms more to report.
    A watcher is the better tool where the set is needed continuously.
    """
    found: set[str] = set()
    attempts = 5
    for attempt in range(attempts):
        for reply in session.liveliness().get(keys.alive_pattern(service), timeout=timeout):
            if reply.ok is not None:
                try:
                    found.add(keys.parse_alive_key(reply.ok.key_expr)[1])
                except ValueError:
                    log.warning("ignoring malformed liveliness key %s", reply.ok.key_expr)
        if found or attempt == attempts - 1:
            break
        time.sleep(0.02)
    return sorted(found)


class LivelinessWatcher:
    """The live instances of one service, kept current by a liveliness subscriber.

    ``history=True`` reports the instances already alive at declaration. Events are read in the
    watcher's own thread, which calls ``on_change(instances)`` after every change; that callback
    may use Zenoh freely.
    """

    def __init__(
        self,
        session: zenoh.Session,
        service: str,
        on_change: Callable[[frozenset[str]], object] | None = None,
    ) -> None:
        self.service = keys.validate_id(service, "service name")
        self._on_change = on_change
        self._instances: frozenset[str] = frozenset()
        self._cond = threading.Condition()
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_pattern(service), zenoh.handlers.FifoChannel(1024), history=True
        )
        self._channel = self._sub.handler
        self._thread = threading.Thread(
            target=self._loop, name=f"liveliness:{service}", daemon=True
        )
        self._thread.start()
        _OPEN.add(self)

    @property
    def instances(self) -> frozenset[str]:
        with self._cond:
            return self._instances

    def _loop(self) -> None:
        while True:
            try:
                sample = self._channel.recv()
            except zenoh.ZError:  # undeclared or session closed
                return
            try:
                instance = keys.parse_alive_key(sample.key_expr)[1]
            except ValueError:
                log.warning("ignoring malformed liveliness key %s", sample.key_expr)
                continue
            with self._cond:
                before = self._instances
                if sample.kind == zenoh.SampleKind.PUT:
                    self._instances = before | {instance}
                else:
                    self._instances = before - {instance}
                now = self._instances
                self._cond.notify_all()
            if now != before and self._on_change is not None:
                try:
                    self._on_change(now)
                except Exception:
                    log.exception("liveliness on_change for %s failed", self.service)

    def wait_for(
        self, predicate: Callable[[frozenset[str]], bool], timeout: float | None = None
    ) -> bool:
        """Block until ``predicate(instances)`` holds (True) or ``timeout`` passes (False)."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self._instances), timeout)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._sub.undeclare()
        _OPEN.discard(self)
        _join([self._thread])

    def __enter__(self) -> LivelinessWatcher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------------------------ sharing


def rendezvous_score(robot: str, instance: str) -> int:
    """Highest-random-weight score of ``instance`` for ``robot``: stable across processes and
    Python versions (blake2b, not ``hash()``, which is salted per process)."""
    digest = hashlib.blake2b(
        f"{instance}\x00{robot}".encode(), digest_size=8, person=b"promptservo"
    ).digest()
    return int.from_bytes(digest, "big")


def rendezvous_owner(robot: str, instances: Iterable[str]) -> str | None:
    """The instance that owns ``robot``: the one with the highest score; None when none live.

    Every instance computes the same answer from the same live set, with no coordination, and
    when an instance leaves only the robots it owned move (each to its runner-up).
    """
    best: tuple[int, str] | None = None
    for inst in instances:
        cand = (rendezvous_score(robot, inst), inst)
        if best is None or cand > best:
            best = cand
    return None if best is None else best[1]


def rendezvous_assign(robots: Iterable[str], instances: Iterable[str]) -> dict[str, str | None]:
    """``robot -> owning instance`` for many robots at once."""
    live = list(instances)
    return {robot: rendezvous_owner(robot, live) for robot in robots}


# ------------------------------------------------------------------------------------ request


class BusRequestError(RuntimeError):
    """A request got no usable reply: nobody answered in time, or the responder refused."""


class Responder:
    """A queryable answered in its own thread: ``handler(request) -> reply message``.

    Queries wait in a ``FifoChannel`` while the handler works (e.g. a model forward pass). A
    handler exception becomes an error reply carrying its message, so the caller learns why.
    ``request_type`` None accepts queries without payload (``handler`` then gets None).
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        request_type: type[M] | None,
        handler: Callable[[M | None], Message],
        *,
        capacity: int = 16,
    ) -> None:
        self.key = key
        self._request_type = request_type
        self._handler = handler
        self._queryable = session.declare_queryable(key, zenoh.handlers.FifoChannel(capacity))
        self._channel = self._queryable.handler
        self._thread = threading.Thread(target=self._loop, name=f"respond:{key}", daemon=True)
        self._thread.start()
        _OPEN.add(self)

    def _loop(self) -> None:
        while True:
            try:
                query = self._channel.recv()
            except zenoh.ZError:
                return
            with query:
                try:
                    self._answer(query)
                except zenoh.ZError as exc:  # the querier went away; nothing to tell it
                    log.warning("could not reply on %s: %s", self.key, exc)

    def _answer(self, query: zenoh.Query) -> None:
        try:
            req: M | None = None
            if self._request_type is not None:
                if query.payload is None:
                    raise ContractError(f"{self.key} needs a {self._request_type.TYPE} payload")
                req = decode(query.payload, self._request_type)
            reply = self._handler(req)
            payload = encode(reply)
        except Exception as exc:
            if not isinstance(exc, ContractError):
                log.exception("handler of %s failed", self.key)
            query.reply_err(f"{type(exc).__name__}: {exc}")
            return
        query.reply(self.key, payload)

    def close(self) -> None:
        with contextlib.suppress(zenoh.ZError):
            self._queryable.undeclare()
        _OPEN.discard(self)
        _join([self._thread])

    def __enter__(self) -> Responder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def request(
    session: zenoh.Session,
    key: str,
    msg: Message | None,
    reply_type: type[R],
    timeout: float = 5.0,
) -> R:
    """Send ``msg`` to the queryable on ``key`` and return its decoded reply."""
    replies = session.get(
        key,
        payload=encode(msg) if msg is not None else None,
        target=zenoh.QueryTarget.BEST_MATCHING,
        timeout=timeout,
    )
    for reply in replies:
        if reply.ok is not None:
            return decode(reply.ok.payload, reply_type)
        if reply.err is not None:
            text = reply.err.payload.to_string()
            if text == "Timeout":  # Zenoh's own error reply when the query times out
                break
            raise BusRequestError(f"{key} refused the request: {text}")
    raise BusRequestError(
        f"no reply from {key} within {timeout:g} s: is the service behind it alive? "
        "(check its liveliness under promptservo/alive/)"
    )


def local_service_info(service: str, instance: str, **fields: Any) -> ServiceInfo:
    """This process's :class:`ServiceInfo` (version, pid, host filled in) plus ``fields``."""
    return ServiceInfo(
        service=service,
        instance=instance,
        version=__version__,
        pid=os.getpid(),
        host=socket.gethostname(),
        **fields,
    )


def serve_info(session: zenoh.Session, info: ServiceInfo) -> Responder:
    """Answer ``promptservo/info/<service>/<instance>`` with ``info`` (see :func:`query_info`)."""
    return Responder(session, keys.info_key(info.service, info.instance), None, lambda _: info)


def query_info(
    session: zenoh.Session, service: str | None = None, timeout: float = 1.0
) -> list[ServiceInfo]:
    """ServiceInfo of every instance (of ``service``) that serves it, sorted by instance."""
    out: list[ServiceInfo] = []
    replies = session.get(
        keys.info_pattern(service),
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
    )
    for reply in replies:
        if reply.ok is None:
            continue
        try:
            out.append(decode(reply.ok.payload, ServiceInfo))
        except ContractError as exc:
            log.warning("ignoring info from %s: %s", reply.ok.key_expr, exc)
    return sorted(out, key=lambda i: (i.service, i.instance))


# ------------------------------------------------------------------------------------ shutdown


class ShutdownFlag:
    """Set once on SIGTERM/SIGINT; service loops poll ``is_set()`` or ``wait()`` on it."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self.signal: str | None = None

    def set(self, reason: str | None = None) -> None:
        if reason and self.signal is None:
            self.signal = reason
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)

    def __bool__(self) -> bool:
        return self.is_set()


def install_signal_handlers(
    flag: ShutdownFlag | None = None,
    signals: Sequence[signal.Signals] = (signal.SIGTERM, signal.SIGINT),
) -> ShutdownFlag:
    """Make SIGTERM/SIGINT set ``flag`` (a second one raises ``KeyboardInterrupt`` to force
    exit, for a shutdown that hangs). Call from the main thread, as Python requires."""
    flag = flag if flag is not None else ShutdownFlag()
    if threading.current_thread() is not threading.main_thread():
        raise RuntimeError("install_signal_handlers must be called from the main thread")

    def handle(signum: int, frame: FrameType | None) -> None:
        if flag.is_set():
            raise KeyboardInterrupt
        flag.set(signal.Signals(signum).name)

    for sig in signals:
        signal.signal(sig, handle)
    return flag


# ------------------------------------------------------------------------------------ router


def open_router(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
) -> zenoh.Session:
    """A Zenoh router inside this process (a Python process can route for the others)."""
    settings = BusSettings(
        mode="router",
        listen=tuple(listen),
        connect=tuple(connect),
        config_file=config_file,
        multicast=multicast,
    )
    return open_session(settings)


def run_router(
    listen: Sequence[str],
    *,
    connect: Sequence[str] = (),
    config_file: str | None = None,
    multicast: bool = False,
    stop: ShutdownFlag | threading.Event | None = None,
    announce: Callable[[str], object] | None = None,
) -> int:
    """Route until ``stop`` is set (default: until SIGTERM/SIGINT); returns an exit status."""
    if stop is None:
        stop = install_signal_handlers()
    if announce is None:

        def announce(line: str) -> None:
            print(line, flush=True)  # flushed: a supervisor or `docker logs` reads it live

    router = open_router(listen, connect=connect, config_file=config_file, multicast=multicast)
    try:
        where = ", ".join(listen) if listen else "zenoh's default (tcp/[::]:7447)"
        announce(f"promptservo router {router.zid()} listening on {where}")
        if connect:
            announce(f"promptservo router connecting to {', '.join(connect)}")
        while not stop.wait(0.5):
            pass
        announce("promptservo router: shutting down")
    finally:
        router.close()
    return 0
