"""Request/reply over Zenoh queryables: responders, requests, and the per-instance info service."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
from collections.abc import Callable
from typing import Any, TypeVar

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
from services.bus.runtime.lifecycle import _OPEN, _join, log

__all__ = [
    "BusRequestError",
    "Responder",
    "local_service_info",
    "query_info",
    "request",
    "serve_info",
]

M = TypeVar("M", bound=Message)
R = TypeVar("R", bound=Message)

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
