"""Liveliness: announcing an instance, listing and watching the live instances of a service."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Callable

import zenoh

from services.bus import keys
from services.bus.runtime.lifecycle import _OPEN, _join, log

__all__ = ["LivelinessWatcher", "declare_liveliness", "default_instance_id", "live_instances"]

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
