"""Who may use the gateway's API, and how much: API keys, body size, rate limits, CORS.

:class:`SecuritySettings` is plain data, validated once, so a gateway that would be open by
accident refuses to start instead: API keys come from a file (``--api-keys-file`` /
``PROMPTSERVO_API_KEYS_FILE``, one key a line, ``#`` comments) and/or ``PROMPTSERVO_API_KEYS``
(comma-separated); with none, only an explicit ``--no-auth`` / ``PROMPTSERVO_AUTH=off`` lets it
run (for local use).

:class:`SecurityMiddleware` is a plain ASGI middleware (no response buffering, so Server-Sent
Events stream through it):

* every path under ``/v1/`` needs ``Authorization: Bearer <key>``; a GET (or HEAD) may pass
  ``?token=<key>`` instead, because a browser's ``EventSource`` cannot set headers. The token is
  removed from the query string before the app (and uvicorn's access log, which reads the same
  scope) sees it. ``/``, ``/healthz``, ``/metrics``, ``/docs``, ``/openapi.json`` and
  ``/static/...`` stay open;
* keys are compared as SHA-256 digests with :func:`hmac.compare_digest`, against every key (no
  early exit), so the time taken says nothing about a key; logs and metrics name a key only by
  its fingerprint (the first 12 hex digits of its digest), never by the key;
* per key (per client address when auth is off), a token bucket limits ``/v1/`` requests
  (429 with ``Retry-After``); requests without a valid key are limited too, per client address,
  so guessing keys costs the same rate as using one;
* a body larger than ``max_body_bytes`` is refused with 413, by its ``Content-Length`` before
  the app reads anything, or while a chunked body arrives.

Errors are JSON in FastAPI's shape, ``{"detail": "..."}``, saying what to fix. CORS is off unless
origins are listed (the app adds Starlette's ``CORSMiddleware`` outside this one, so preflight
requests, which carry no key, are answered before authentication).
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import math
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Iterable, Mapping, MutableMapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal
from urllib.parse import parse_qsl, urlencode

__all__ = [
    "DEFAULT_MAX_BODY_BYTES",
    "DEFAULT_RATE_LIMIT",
    "ENV_API_KEYS",
    "ENV_API_KEYS_FILE",
    "ENV_AUTH",
    "MIN_KEY_LENGTH",
    "RateLimit",
    "RedactTokenFilter",
    "Rejection",
    "SecurityConfigError",
    "SecurityMiddleware",
    "SecuritySettings",
    "TokenBuckets",
    "fingerprint",
    "is_protected",
    "load_key_file",
    "new_api_key",
    "parse_rate_limit",
    "redact_token",
]

log = logging.getLogger("promptservo.gateway")

ENV_API_KEYS: Final = "PROMPTSERVO_API_KEYS"
ENV_API_KEYS_FILE: Final = "PROMPTSERVO_API_KEYS_FILE"
ENV_AUTH: Final = "PROMPTSERVO_AUTH"
DEFAULT_MAX_BODY_BYTES: Final = 8 * 1024 * 1024
"""8 MiB: an uploaded camera image for ``POST /v1/segment`` fits with room to spare."""
DEFAULT_RATE_LIMIT: Final = "20/s"
"""Per key: well above a dashboard's and a polling client's needs, far below a flood."""
MIN_KEY_LENGTH: Final = 16
"""Shorter keys are refused: a key is a password that a script can guess at 20 tries/s."""
PROTECTED_PREFIX: Final = "/v1/"
MAX_BUCKETS: Final = 10_000
"""Rate-limit buckets kept (least recently used dropped): bounds memory when auth is off and
buckets are per client address."""

_MAKE_KEY_HINT = "make one with `python -c 'import secrets; print(secrets.token_urlsafe(32))'`"
_KEY_CHARS = re.compile(r"^[\x21-\x7e]+$")

Rejection = Literal["auth_missing", "auth_invalid", "rate_limited", "body_too_large"]
"""What :class:`SecurityMiddleware` refused, as passed to its ``on_reject`` callback."""


class SecurityConfigError(ValueError):
    """A security setting that cannot work (no keys, a bad key file, a bad rate limit)."""


# ------------------------------------------------------------------------------------ keys


def new_api_key() -> str:
    """A fresh random key (43 URL-safe characters, 256 bits), safe in a header and a query."""
    import secrets

    return secrets.token_urlsafe(32)


def _digest(key: str) -> bytes:
    return hashlib.sha256(key.encode("utf-8")).digest()


def fingerprint(key: str) -> str:
    """What logs and metrics may say about a key: 12 hex digits of its SHA-256."""
    return _digest(key).hex()[:12]


def _check_key(key: str, where: str) -> str:
    if not _KEY_CHARS.match(key):
        raise SecurityConfigError(
            f"API key {where} contains spaces or characters outside printable ASCII; use "
            f"letters, digits and punctuation only ({_MAKE_KEY_HINT})"
        )
    if len(key) < MIN_KEY_LENGTH:
        raise SecurityConfigError(
            f"API key {where} has {len(key)} characters; use at least {MIN_KEY_LENGTH} "
            f"({_MAKE_KEY_HINT})"
        )
    return key


def load_key_file(path: str | Path) -> list[str]:
    """The keys in ``path``: one a line; blank lines and lines starting with ``#`` skipped."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SecurityConfigError(
            f"API keys file {p} does not exist (from --api-keys-file or {ENV_API_KEYS_FILE}); "
            f"write one key a line into it ({_MAKE_KEY_HINT})"
        ) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise SecurityConfigError(f"cannot read API keys file {p}: {exc}") from None
    keys = []
    for n, line in enumerate(text.splitlines(), 1):
        key = line.strip()
        if key and not key.startswith("#"):
            keys.append(_check_key(key, f"on line {n} of {p}"))
    if not keys:
        raise SecurityConfigError(
            f"API keys file {p} holds no keys (only blank or # lines); add one key a line "
            f"({_MAKE_KEY_HINT})"
        )
    return keys


# ------------------------------------------------------------------------------------ limits


@dataclass(frozen=True)
class RateLimit:
    """A token bucket: ``rate`` requests a second on average, bursts of up to ``burst``."""

    rate: float
    burst: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate) and self.rate > 0):
            raise SecurityConfigError(f"rate limit must be > 0 requests/s, got {self.rate}")
        if not (math.isfinite(self.burst) and self.burst >= 1):
            raise SecurityConfigError(f"rate limit burst must be >= 1, got {self.burst}")

    def describe(self) -> str:
        return f"{self.rate:g} requests/s (bursts of {self.burst:g})"


_UNITS = {"s": 1.0, "sec": 1.0, "m": 60.0, "min": 60.0, "h": 3600.0}


def parse_rate_limit(text: str, burst: float | None = None) -> RateLimit | None:
    """``"20/s"``, ``"600/min"``, ``"5"`` (per second) -> a :class:`RateLimit`; ``"0"`` or
    ``"off"`` -> None (no limit). ``burst`` defaults to one second's worth (at least 1)."""
    raw = text.strip().lower()
    if raw in ("0", "off", "none"):
        return None
    count, _, unit = raw.partition("/")
    try:
        n = float(count)
    except ValueError:
        n = math.nan
    per = _UNITS.get(unit.strip() or "s")
    if per is None or not math.isfinite(n) or n < 0:
        raise SecurityConfigError(
            f"rate limit {text!r} is not N/s, N/min or N/h (e.g. 20/s); 0 or off turns it off"
        )
    if n == 0:
        return None
    rate = n / per
    return RateLimit(rate, float(burst) if burst is not None else max(1.0, rate))


class TokenBuckets:
    """One token bucket per caller; :meth:`take` spends a token or says how long to wait.

    Thread-safe; holds at most ``max_buckets`` callers (least recently seen dropped, which only
    ever forgives: a dropped caller starts again with a full bucket).
    """

    def __init__(
        self,
        limit: RateLimit,
        *,
        clock: Callable[[], float] = time.monotonic,
        max_buckets: int = MAX_BUCKETS,
    ) -> None:
        self.limit = limit
        self._clock = clock
        self._max = max_buckets
        self._lock = threading.Lock()
        self._buckets: OrderedDict[str, tuple[float, float]] = OrderedDict()  # who -> tokens, t

    def take(self, who: str) -> float:
        """0.0 if ``who`` may go ahead (a token spent), else seconds until a token is back."""
        now = self._clock()
        with self._lock:
            tokens, then = self._buckets.pop(who, (self.limit.burst, now))
            tokens = min(self.limit.burst, tokens + (now - then) * self.limit.rate)
            if tokens >= 1.0:
                tokens -= 1.0
                wait = 0.0
            else:
                wait = (1.0 - tokens) / self.limit.rate
            self._buckets[who] = (tokens, now)
            while len(self._buckets) > self._max:
                self._buckets.popitem(last=False)
        return wait


# ------------------------------------------------------------------------------------ settings


def _env_auth(env: Mapping[str, str]) -> bool | None:
    raw = env.get(ENV_AUTH, "").strip().lower()
    if not raw:
        return None
    if raw in ("off", "on"):
        return raw == "on"
    raise SecurityConfigError(f"{ENV_AUTH}={raw!r}: use 'off' (no API keys; local use) or 'on'")


@dataclass(frozen=True)
class SecuritySettings:
    """How the gateway guards its API (see the module docstring). Holds key digests only."""

    api_keys: Iterable[str] = field(default=(), repr=False, compare=False)
    """Accepted bearer tokens (turned into SHA-256 digests at construction; not kept)."""
    auth: bool = True
    """False only when asked for explicitly (``--no-auth``): then there must be no keys."""
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    rate_limit: RateLimit | None = field(default_factory=lambda: parse_rate_limit("20/s"))
    """Per key (per client address when auth is off); None: no limit."""
    cors_origins: tuple[str, ...] = ()
    """Origins allowed to call the API from a browser page; empty: CORS off."""
    digests: tuple[bytes, ...] = field(init=False, repr=False)
    fingerprints: tuple[str, ...] = field(init=False)

    def __post_init__(self) -> None:
        keys = list(dict.fromkeys(self.api_keys))
        for i, key in enumerate(keys, 1):
            _check_key(key, f"number {i}")
        object.__setattr__(self, "api_keys", ())
        object.__setattr__(self, "digests", tuple(_digest(k) for k in keys))
        object.__setattr__(self, "fingerprints", tuple(fingerprint(k) for k in keys))
        object.__setattr__(self, "cors_origins", tuple(self.cors_origins))
        if self.auth and not keys:
            raise SecurityConfigError(
                "the gateway has no API keys, so it will not start: put keys (one a line) in a "
                f"file and pass --api-keys-file FILE (or set {ENV_API_KEYS_FILE}=FILE), or set "
                f"{ENV_API_KEYS}=KEY1,KEY2; {_MAKE_KEY_HINT}. For local use only, --no-auth "
                f"(or {ENV_AUTH}=off) runs it without keys"
            )
        if not self.auth and keys:
            raise SecurityConfigError(
                f"auth is off (--no-auth or {ENV_AUTH}=off) but {len(keys)} API key(s) are "
                f"configured (--api-keys-file, {ENV_API_KEYS_FILE} or {ENV_API_KEYS}): drop one "
                "or the other"
            )
        if not isinstance(self.max_body_bytes, int) or self.max_body_bytes < 1:
            raise SecurityConfigError(
                f"max body size must be a whole number of bytes >= 1, got {self.max_body_bytes}"
            )
        for origin in self.cors_origins:
            if origin != "*" and not re.match(r"^https?://[^/\s]+$", origin):
                raise SecurityConfigError(
                    f"CORS origin {origin!r} is not scheme://host[:port] (e.g. "
                    "http://localhost:3000, no path or trailing slash) or *"
                )

    @classmethod
    def disabled(cls, **kw: Any) -> SecuritySettings:
        """No API keys (local use and tests); limits and CORS as given."""
        return cls(auth=False, **kw)

    @classmethod
    def from_sources(
        cls,
        *,
        keys_file: str | Path | None = None,
        no_auth: bool = False,
        env: Mapping[str, str] | None = None,
        **kw: Any,
    ) -> SecuritySettings:
        """Settings from the command line's values and the environment (``env``, default
        ``os.environ``): the keys of ``keys_file`` (else ``PROMPTSERVO_API_KEYS_FILE``) plus
        ``PROMPTSERVO_API_KEYS``; auth off when ``no_auth`` or ``PROMPTSERVO_AUTH=off``."""
        if env is None:
            import os

            env = os.environ
        env_auth = _env_auth(env)
        auth = not no_auth and env_auth is not False
        keys: list[str] = []
        path = keys_file or env.get(ENV_API_KEYS_FILE, "").strip() or None
        if path:
            keys += load_key_file(path)
        for i, key in enumerate(env.get(ENV_API_KEYS, "").split(","), 1):
            if key.strip():
                keys.append(_check_key(key.strip(), f"number {i} in {ENV_API_KEYS}"))
        return cls(api_keys=keys, auth=auth, **kw)

    def check(self, token: str) -> str | None:
        """The fingerprint of the key ``token`` is, or None; constant time in the token."""
        presented = _digest(token)
        found = -1
        for i, digest in enumerate(self.digests):
            if hmac.compare_digest(presented, digest):
                found = i
        return self.fingerprints[found] if found >= 0 else None

    def describe(self) -> str:
        """A line for the start-up log (fingerprints only)."""
        auth = (
            f"API keys required ({len(self.digests)}: {', '.join(self.fingerprints)})"
            if self.auth
            else "auth OFF (--no-auth): anyone who reaches the port can drive the robots"
        )
        rate = self.rate_limit.describe() if self.rate_limit else "no rate limit"
        cors = f"CORS for {', '.join(self.cors_origins)}" if self.cors_origins else "CORS off"
        per = "per key" if self.auth else "per client address"
        return f"{auth}; {rate} {per}; bodies up to {self.max_body_bytes} bytes; {cors}"


# ------------------------------------------------------------------------------------ ASGI

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def is_protected(path: str) -> bool:
    """Does ``path`` need a key? Everything under ``/v1/``."""
    return path.startswith(PROTECTED_PREFIX) or path == PROTECTED_PREFIX.rstrip("/")


def redact_token(query: str) -> str:
    """``query`` with any ``token=`` value replaced by ``***`` (for logs)."""
    if "token=" not in query:
        return query
    return urlencode(
        [(k, "***" if k == "token" else v) for k, v in parse_qsl(query, keep_blank_values=True)],
        safe="*",
    )


class RedactTokenFilter(logging.Filter):
    """Masks ``token=`` in uvicorn's access log lines (belt and braces: the middleware already
    strips the token from the scope those lines are built from)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.args, tuple) and any(
            isinstance(a, str) and "token=" in a for a in record.args
        ):
            record.args = tuple(_redact_path(a) if isinstance(a, str) else a for a in record.args)
        return True


def _redact_path(text: str) -> str:
    path, sep, query = text.partition("?")
    return f"{path}{sep}{redact_token(query)}" if sep else text


def _header(scope: Scope, name: bytes) -> str | None:
    for key, value in scope.get("headers") or ():
        if key.lower() == name:
            return bytes(value).decode("latin-1")
    return None


def _take_query_token(scope: Scope) -> str | None:
    """Remove ``token`` from the query string in place (the same scope feeds the access log);
    its value, if there was one."""
    raw = bytes(scope.get("query_string") or b"").decode("latin-1")
    if "token=" not in raw:
        return None
    pairs = parse_qsl(raw, keep_blank_values=True)
    token = next((v for k, v in pairs if k == "token"), None)
    if token is not None:
        scope["query_string"] = urlencode([(k, v) for k, v in pairs if k != "token"]).encode()
    return token


async def _json_error(
    send: Send, status: int, detail: str, headers: Mapping[str, str] | None = None
) -> None:
    body = json.dumps({"detail": detail}).encode()
    raw = [
        (b"content-type", b"application/json"),
        (b"content-length", str(len(body)).encode()),
    ]
    raw += [(k.lower().encode(), v.encode()) for k, v in (headers or {}).items()]
    await send({"type": "http.response.start", "status": status, "headers": raw})
    await send({"type": "http.response.body", "body": body})


class SecurityMiddleware:
    """The ASGI middleware described in the module docstring."""

    def __init__(
        self,
        app: ASGIApp,
        settings: SecuritySettings,
        *,
        on_reject: Callable[[Rejection], object] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.app = app
        self.settings = settings
        self.on_reject = on_reject
        limit = settings.rate_limit
        self.buckets = TokenBuckets(limit, clock=clock) if limit is not None else None

    def _reject(self, kind: Rejection) -> None:
        if self.on_reject is not None:
            try:
                self.on_reject(kind)
            except Exception:
                log.exception("security on_reject callback failed")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        path = scope.get("path", "")
        method = scope.get("method", "GET")
        if is_protected(path):
            who, problem = self._authenticate(scope)
            if problem is not None and self.buckets is not None:
                who = f"anonymous:{_client(scope)}"  # refused attempts count against the client
                if await self._over_limit(scope, receive, send, who):
                    return
            if problem is not None:
                kind, detail = problem
                self._reject(kind)
                log.info("401 %s %s from %s: %s", method, path, _client(scope), kind)
                await self._refuse(
                    scope, receive, send, 401, detail, {"WWW-Authenticate": 'Bearer realm="api"'}
                )
                return
            if self.buckets is not None and await self._over_limit(scope, receive, send, who):
                return
        if scope["type"] == "http":
            await self._limit_body(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def _over_limit(self, scope: Scope, receive: Receive, send: Send, who: str) -> bool:
        """Take one request from ``who``'s bucket; True (after answering 429) when empty."""
        assert self.buckets is not None
        wait = self.buckets.take(who)
        if wait <= 0:
            return False
        self._reject("rate_limited")
        retry = max(1, math.ceil(wait))
        whom = "API key" if who.startswith("key:") else "client"
        await self._refuse(
            scope,
            receive,
            send,
            429,
            f"rate limit of {self.buckets.limit.describe()} exceeded for this {whom}; "
            f"retry in {retry} s",
            {"Retry-After": str(retry)},
        )
        return True

    def _authenticate(self, scope: Scope) -> tuple[str, tuple[Rejection, str] | None]:
        """``(caller id, None)``, or ``("", (rejection, message))``."""
        query_token = _take_query_token(scope)
        if not self.settings.auth:
            return f"client:{_client(scope)}", None
        method = scope.get("method", "GET")
        header = _header(scope, b"authorization")
        token: str | None = None
        if header is not None:
            scheme, _, value = header.strip().partition(" ")
            if scheme.lower() != "bearer" or not value.strip():
                return "", (
                    "auth_invalid",
                    "the Authorization header must be 'Bearer <API key>'",
                )
            token = value.strip()
        elif query_token is not None:
            if scope["type"] == "http" and method not in ("GET", "HEAD"):
                return "", (
                    "auth_missing",
                    f"?token= is accepted on GET only; send 'Authorization: Bearer <API key>' "
                    f"with {method}",
                )
            token = query_token
        if token is None:
            return "", (
                "auth_missing",
                "this endpoint needs an API key: send 'Authorization: Bearer <API key>' (or "
                "?token=<API key> on a GET); the gateway's operator has the keys",
            )
        found = self.settings.check(token)
        if found is None:
            return "", ("auth_invalid", "the API key is not valid for this gateway")
        scope.setdefault("state", {})["api_key"] = found
        return f"key:{found}", None

    async def _refuse(
        self,
        scope: Scope,
        receive: Receive,
        send: Send,
        status: int,
        detail: str,
        headers: Mapping[str, str],
    ) -> None:
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            # 1008 policy violation; uvicorn turns a close before accept into HTTP 403
            await send({"type": "websocket.close", "code": 1008, "reason": detail[:120]})
            return
        await _json_error(send, status, detail, headers)

    async def _limit_body(self, scope: Scope, receive: Receive, send: Send) -> None:
        limit = self.settings.max_body_bytes
        too_large = (
            f"request body is larger than the gateway accepts ({limit} bytes, "
            "--max-body-bytes); send a smaller one"
        )
        length = _header(scope, b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await _json_error(send, 400, f"Content-Length {length!r} is not a number")
                return
            if declared > limit:
                self._reject("body_too_large")
                await _json_error(send, 413, too_large)
                return
        elif "chunked" in (_header(scope, b"transfer-encoding") or "").lower():
            # no length announced: read the body here (at most `limit` bytes), then replay it
            chunks: list[bytes] = []
            seen = 0
            while True:
                message = await receive()
                if message["type"] != "http.request":  # the client went away
                    return
                chunk = bytes(message.get("body", b""))
                seen += len(chunk)
                if seen > limit:
                    self._reject("body_too_large")
                    await _json_error(send, 413, too_large)
                    return
                chunks.append(chunk)
                if not message.get("more_body", False):
                    break
            replay: list[Message] = [
                {"type": "http.request", "body": b"".join(chunks), "more_body": False}
            ]

            async def replayed() -> Message:
                return replay.pop() if replay else await receive()

            await self.app(scope, replayed, send)
            return
        await self.app(scope, receive, send)


def _client(scope: Scope) -> str:
    client = scope.get("client")
    return str(client[0]) if client else "unknown"
