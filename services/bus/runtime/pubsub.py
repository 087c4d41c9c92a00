"""Publishing with per-topic QoS, and channel subscribers read by the consumer's own thread."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Final, Generic, TypeVar

import zenoh

from services.bus import keys
from services.bus.messages import (
    ContractError,
    Message,
    decode,
    encode,
)
from services.bus.runtime.lifecycle import _OPEN, ShutdownFlag, _join, log

__all__ = [
    "TOPIC_QOS",
    "ChannelSubscriber",
    "FifoSubscriber",
    "LatestSubscriber",
    "MessagePublisher",
    "Qos",
    "declare_publisher",
    "decode_sample",
    "publish",
]

M = TypeVar("M", bound=Message)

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
    producer must not stop a service. ``on_reject(key, exc)``, when set (e.g. by
    ``MessageFailures.watch``), is told of each, to count it in the service's metrics. Whatever
    a sample holds, ``recv`` never raises for it. ``recv`` returns None on timeout and once
    closed.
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
        self.last_error: Exception | None = None
        self.on_reject: Callable[[str, Exception], object] | None = None
        self.on_error: Callable[[str, Exception], object] | None = None
        """Told of each exception a :meth:`run_in_thread` consumer raised (after it is logged)."""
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
        except Exception as exc:  # ContractError; anything else is a bug, but must not kill us
            self.rejected += 1
            self.last_error = exc
            if self.rejected == 1 or self.rejected % 100 == 0:
                log.warning("rejected message %d on %s: %s", self.rejected, sample.key_expr, exc)
            hook = self.on_reject
            if hook is not None:
                try:
                    hook(str(sample.key_expr), exc)
                except Exception:
                    log.exception("on_reject hook of %s failed", self.key)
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
                except Exception as exc:
                    log.exception("consumer of %s failed on %s", self.key, msg.schema)
                    hook = self.on_error
                    if hook is not None:
                        with contextlib.suppress(Exception):
                            hook(self.key, exc)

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
