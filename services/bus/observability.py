"""Metrics and logs every service shares: Prometheus metrics in a per-service registry, a tiny
HTTP exporter (``/metrics`` and ``/healthz``), the ``--metrics-port`` / ``--log-format`` flags,
and JSON log lines that carry the robot and task ids.

No module globals hold metrics: each service builds its own :class:`ServiceMetrics` (its own
``CollectorRegistry``), so several services can run in one process (the tests do) and every
scrape shows exactly one service's numbers.

Log lines about a robot or a task pass the ids with ``extra=log_ids(robot, task)``; the JSON
formatter writes them as the ``robot`` and ``task`` fields (text logs keep the plain message,
which names them already). This module imports neither torch nor zenoh.

=============================  ==============================  ==============================
flag                           environment                     default
=============================  ==============================  ==============================
``--metrics-port PORT``        ``PROMPTSERVO_METRICS_PORT``    ``0``: no exporter
``--metrics-host ADDR``        ``PROMPTSERVO_METRICS_HOST``    ``0.0.0.0`` (scrapable by peers)
``--log-format text|json``     ``PROMPTSERVO_LOG_FORMAT``      ``text``
=============================  ==============================  ==============================
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import IO, Final
from urllib.parse import urlsplit

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    Info,
    PlatformCollector,
    ProcessCollector,
)
from prometheus_client.exposition import choose_encoder

from services import __version__

__all__ = [
    "DEFAULT_METRICS_HOST",
    "ENV_LOG_FORMAT",
    "ENV_METRICS_HOST",
    "ENV_METRICS_PORT",
    "LOG_FORMATS",
    "METRIC_PREFIX",
    "JsonFormatter",
    "MessageFailures",
    "MetricsServer",
    "ObservabilityConfigError",
    "ObservabilitySettings",
    "ServiceMetrics",
    "add_observability_arguments",
    "configure_logging",
    "configure_logging_from_args",
    "log_ids",
    "start_metrics",
]

ENV_METRICS_PORT: Final = "PROMPTSERVO_METRICS_PORT"
ENV_METRICS_HOST: Final = "PROMPTSERVO_METRICS_HOST"
ENV_LOG_FORMAT: Final = "PROMPTSERVO_LOG_FORMAT"
LOG_FORMATS: Final = ("text", "json")
DEFAULT_METRICS_HOST: Final = "0.0.0.0"
METRIC_PREFIX: Final = "promptservo_"
TEXT_FORMAT: Final = "%(asctime)s %(levelname)s %(name)s: %(message)s"

log = logging.getLogger("promptservo.observability")


class ObservabilityConfigError(ValueError):
    """A metrics or logging setting that cannot work (bad port, format, level, busy port)."""


# ------------------------------------------------------------------------------------ settings


def _port(value: object, where: str) -> int:
    try:
        port = int(str(value).strip())
    except ValueError:
        raise ObservabilityConfigError(
            f"{where}={value!r} is not a port number (1-65535, or 0 to turn metrics off)"
        ) from None
    if not 0 <= port <= 65535:
        raise ObservabilityConfigError(
            f"{where}={port} is out of range (1-65535, or 0 to turn metrics off)"
        )
    return port


def _log_format(value: str, where: str) -> str:
    fmt = value.strip().lower()
    if fmt not in LOG_FORMATS:
        raise ObservabilityConfigError(
            f"{where}={value!r} is not a log format; use one of {', '.join(LOG_FORMATS)}"
        )
    return fmt


@dataclass(frozen=True)
class ObservabilitySettings:
    """Where to serve metrics and how to write logs. ``metrics_port`` 0: no exporter."""

    metrics_port: int = 0
    metrics_host: str = DEFAULT_METRICS_HOST
    log_format: str = "text"

    def __post_init__(self) -> None:
        _port(self.metrics_port, "metrics port")
        _log_format(self.log_format, "log format")
        if not self.metrics_host.strip():
            raise ObservabilityConfigError("metrics host is empty; use e.g. 0.0.0.0 or 127.0.0.1")

    @classmethod
    def from_env(cls, env: Mapping[str, str] | None = None) -> ObservabilitySettings:
        """Settings from ``PROMPTSERVO_METRICS_*`` and ``PROMPTSERVO_LOG_FORMAT`` only."""
        env = os.environ if env is None else env
        raw_port = env.get(ENV_METRICS_PORT, "").strip()
        raw_fmt = env.get(ENV_LOG_FORMAT, "").strip()
        return cls(
            metrics_port=_port(raw_port, ENV_METRICS_PORT) if raw_port else 0,
            metrics_host=env.get(ENV_METRICS_HOST, "").strip() or DEFAULT_METRICS_HOST,
            log_format=_log_format(raw_fmt, ENV_LOG_FORMAT) if raw_fmt else "text",
        )

    @classmethod
    def from_args(
        cls, args: argparse.Namespace, env: Mapping[str, str] | None = None
    ) -> ObservabilitySettings:
        """Settings from :func:`add_observability_arguments` flags, else the environment.

        Missing attributes (a ``Namespace`` built by hand) fall back to the environment too.
        """
        base = cls.from_env(env)
        port = getattr(args, "metrics_port", None)
        host = getattr(args, "metrics_host", None)
        fmt = getattr(args, "log_format", None)
        return cls(
            metrics_port=_port(port, "--metrics-port") if port is not None else base.metrics_port,
            metrics_host=host if host is not None else base.metrics_host,
            log_format=_log_format(fmt, "--log-format") if fmt is not None else base.log_format,
        )


def add_observability_arguments(parser: argparse.ArgumentParser) -> argparse._ArgumentGroup:
    """Add ``--metrics-port``, ``--metrics-host`` and ``--log-format`` (read back with
    :meth:`ObservabilitySettings.from_args`); defaults None so the environment can fill in."""
    g = parser.add_argument_group(
        "metrics and logs",
        f"Prometheus exporter and log format; each flag falls back to {ENV_METRICS_PORT}, "
        f"{ENV_METRICS_HOST}, {ENV_LOG_FORMAT}",
    )
    g.add_argument(
        "--metrics-port",
        type=int,
        metavar="PORT",
        default=None,
        help='serve Prometheus metrics at http://HOST:PORT/metrics and {"status":"ok"} at '
        "/healthz (default 0: off)",
    )
    g.add_argument(
        "--metrics-host",
        metavar="ADDR",
        default=None,
        help=f"address the metrics server binds (default {DEFAULT_METRICS_HOST}; 127.0.0.1 "
        "keeps it local)",
    )
    g.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default=None,
        help="text (default) or json: one JSON object a line with ts, level, service, "
        "instance, logger, msg, and robot/task when known",
    )
    return g


# ------------------------------------------------------------------------------------ metrics


class ServiceMetrics:
    """One service's metrics, in its own registry (never the global default one).

    Also holds ``promptservo_service_info{service,instance,version}`` and the standard
    ``process_*`` (CPU, memory, file descriptors; Linux) and ``python_info`` collectors.
    """

    def __init__(self, service: str, instance: str) -> None:
        self.service = service
        self.instance = instance
        self.registry = CollectorRegistry(auto_describe=True)
        self._failures: MessageFailures | None = None
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        Info("promptservo_service", "the service this process runs", registry=self.registry).info(
            {"service": service, "instance": instance, "version": __version__}
        )

    @staticmethod
    def _check(name: str) -> None:
        if not name.startswith(METRIC_PREFIX):
            raise ValueError(f"metric {name!r} must start with {METRIC_PREFIX!r}")

    def counter(self, name: str, documentation: str, labels: Sequence[str] = ()) -> Counter:
        """A counter; ``name`` ends in ``_total`` (as it is exposed)."""
        self._check(name)
        if not name.endswith("_total"):
            raise ValueError(f"counter {name!r} must end with '_total'")
        return Counter(name, documentation, list(labels), registry=self.registry)

    def gauge(self, name: str, documentation: str, labels: Sequence[str] = ()) -> Gauge:
        self._check(name)
        return Gauge(name, documentation, list(labels), registry=self.registry)

    def histogram(
        self,
        name: str,
        documentation: str,
        labels: Sequence[str] = (),
        buckets: Iterable[float] = Histogram.DEFAULT_BUCKETS,
    ) -> Histogram:
        self._check(name)
        return Histogram(
            name, documentation, list(labels), registry=self.registry, buckets=tuple(buckets)
        )

    def render(self, accept: str | None = None) -> tuple[bytes, str]:
        """The exposition (Prometheus text, or OpenMetrics when ``accept`` asks) and its
        content type."""
        encoder, content_type = choose_encoder(accept or "")
        return encoder(self.registry), content_type

    @property
    def failures(self) -> MessageFailures:
        """This service's :class:`MessageFailures` (made on first use, so services that never
        handle bus messages expose no such counter)."""
        if self._failures is None:
            self._failures = MessageFailures(self)
        return self._failures


def topic_of(key: str) -> str:
    """The label a key is counted under: the topic of a robot key (``promptservo/robots/<r>/
    mask`` -> ``mask``), so the label set stays small however many robots there are."""
    parts = str(key).split("/")
    if len(parts) == 4 and parts[:2] == ["promptservo", "robots"]:
        return parts[3]
    return "/".join(parts[:2]) if len(parts) > 1 else str(key)


class MessageFailures:
    """Messages a service could not use, counted and logged, so one bad message costs only itself.

    ``promptservo_message_failures_total{topic, stage}``: ``stage="decode"`` for a message
    refused by the contract (see ``ChannelSubscriber.on_reject``), ``stage="handle"`` for one
    whose handling raised (:meth:`guard`), ``stage="refused"`` for a valid message the service
    will not act on (:meth:`refused`). Logs are rate-limited per topic and stage to one line
    per second plus a count, so a flood of bad messages cannot flood the log.
    """

    LOG_EVERY_S: Final = 1.0

    def __init__(self, metrics: ServiceMetrics) -> None:
        self.counter = metrics.counter(
            "promptservo_message_failures_total",
            "bus messages refused on decode or whose handling raised (logged and skipped)",
            ["topic", "stage"],
        )
        self._lock = threading.Lock()
        self._logged: dict[tuple[str, str], tuple[float, int]] = {}

    def _log(self, topic: str, stage: str, text: str, exc: BaseException | None) -> None:
        now = time.monotonic()
        with self._lock:
            last, missed = self._logged.get((topic, stage), (-1e9, 0))
            if now - last < self.LOG_EVERY_S:
                self._logged[(topic, stage)] = (last, missed + 1)
                return
            self._logged[(topic, stage)] = (now, 0)
        more = f" ({missed} more since the last report)" if missed else ""
        log.warning("%s%s", text, more, exc_info=exc if stage == "handle" else None)

    def rejected(self, key: str, exc: BaseException) -> None:
        """A message on ``key`` that did not decode (a ``ChannelSubscriber.on_reject`` hook)."""
        topic = topic_of(key)
        self.counter.labels(topic, "decode").inc()
        self._log(topic, "decode", f"refused a message on {key}: {exc}", exc)

    def refused(self, topic: str, reason: str) -> None:
        """A well-formed message the service will not act on (e.g. a joint target out of range)."""
        self.counter.labels(topic, "refused").inc()
        self._log(topic, "refused", reason, None)

    def failed(self, key: str, exc: BaseException) -> None:
        """Handling a message from ``key`` raised (a ``ChannelSubscriber.on_error`` hook; the
        subscriber has logged it already)."""
        self.counter.labels(topic_of(key), "handle").inc()

    def watch(self, *subscribers: object) -> None:
        """Count what these subscribers refuse or fail on (sets ``on_reject`` and ``on_error``)."""
        for sub in subscribers:
            sub.on_reject = self.rejected  # type: ignore[attr-defined]
            sub.on_error = self.failed  # type: ignore[attr-defined]

    @contextlib.contextmanager
    def guard(self, topic: str, what: str = "") -> Iterator[None]:
        """Run the handling of one message; an exception is counted, logged, and swallowed."""
        try:
            yield
        except Exception as exc:
            self.counter.labels(topic, "handle").inc()
            self._log(topic, "handle", f"handling {what or topic} failed: {exc!r}", exc)


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], metrics: ServiceMetrics) -> None:
        if ":" in address[0]:
            self.address_family = socket.AF_INET6
        self.metrics = metrics
        super().__init__(address, _Handler)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "promptservo-metrics"

    def _send(self, code: int, body: bytes, content_type: str, head: bool) -> None:
        self.send_response(code)
        self.send_header("Content-Type", content_type)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if not head:
            self.wfile.write(body)

    def _route(self, head: bool) -> None:
        path = urlsplit(self.path).path.rstrip("/") or "/"
        if path == "/metrics":
            try:
                body, ctype = self.server.metrics.render(self.headers.get("Accept"))
            except Exception as exc:  # a failing collector: say so instead of a dropped socket
                log.exception("rendering metrics failed")
                self._send(500, f"metrics failed: {exc}\n".encode(), "text/plain", head)
                return
            self._send(200, body, ctype, head)
        elif path == "/healthz":
            self._send(200, b'{"status":"ok"}', "application/json", head)
        else:
            self._send(404, b"not found: try /metrics or /healthz\n", "text/plain", head)

    def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
        self._route(head=False)

    def do_HEAD(self) -> None:  # noqa: N802
        self._route(head=True)

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        log.debug("%s %s", self.address_string(), format % args)  # a scrape is not news


class MetricsServer:
    """``/metrics`` and ``/healthz`` over HTTP on a daemon thread, until :meth:`close`.

    ``port`` 0 binds a free port (read it back from :attr:`port`); the service flags use 0 to
    mean "off" instead, see :func:`start_metrics`.
    """

    def __init__(
        self, metrics: ServiceMetrics, port: int = 0, host: str = DEFAULT_METRICS_HOST
    ) -> None:
        try:
            self._httpd = _Server((host, port), metrics)
        except OSError as exc:
            raise ObservabilityConfigError(
                f"cannot serve metrics on {host}:{port}: {exc.strerror or exc}; is another "
                f"process using the port? Pick another with --metrics-port or {ENV_METRICS_PORT}"
            ) from None
        self.host = host
        self._thread = threading.Thread(
            target=self._httpd.serve_forever,
            kwargs={"poll_interval": 0.1},
            name=f"metrics:{metrics.service}",
            daemon=True,
        )
        self._thread.start()
        self._closed = False

    @property
    def port(self) -> int:
        return int(self._httpd.server_address[1])

    @property
    def url(self) -> str:
        """Where a local client reaches it (the wildcard addresses map to loopback)."""
        host = {"0.0.0.0": "127.0.0.1", "::": "::1"}.get(self.host, self.host)
        return f"http://[{host}]:{self.port}" if ":" in host else f"http://{host}:{self.port}"

    def close(self) -> None:
        """Stop serving and free the port (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._httpd.shutdown()
        self._httpd.server_close()
        self._thread.join(2.0)

    def __enter__(self) -> MetricsServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def start_metrics(metrics: ServiceMetrics, settings: ObservabilitySettings) -> MetricsServer | None:
    """The exporter ``settings`` ask for, started; None when ``metrics_port`` is 0 (off)."""
    if settings.metrics_port == 0:
        return None
    server = MetricsServer(metrics, settings.metrics_port, settings.metrics_host)
    log.info(
        "%s metrics at http://%s:%d/metrics",
        metrics.service,
        settings.metrics_host,
        server.port,
    )
    return server


# ------------------------------------------------------------------------------------ logging


def log_ids(robot: str | None = None, task: str | None = None) -> dict[str, str]:
    """``extra=`` for a log call about a robot and/or task: ``log.info(..., extra=log_ids(r, t))``.

    Ids that are None are left out, so the JSON line has no ``"task": null`` noise.
    """
    out: dict[str, str] = {}
    if robot:
        out["robot"] = str(robot)
    if task:
        out["task"] = str(task)
    return out


class JsonFormatter(logging.Formatter):
    """One JSON object a line: ``ts`` (ISO 8601 UTC), ``level``, ``service``, ``instance``,
    ``logger``, ``msg``, then ``robot`` and ``task`` when the call passed them (see
    :func:`log_ids`), and ``exc`` with the traceback when there is one."""

    def __init__(self, service: str, instance: str) -> None:
        super().__init__()
        self.service = service
        self.instance = instance

    def format(self, record: logging.LogRecord) -> str:
        ts = dt.datetime.fromtimestamp(record.created, tz=dt.UTC)
        out: dict[str, object] = {
            "ts": ts.isoformat(timespec="milliseconds").replace("+00:00", "Z"),
            "level": record.levelname,
            "service": self.service,
            "instance": self.instance,
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for key in ("robot", "task"):
            value = getattr(record, key, None)
            if value is not None and value != "":
                out[key] = str(value)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        if record.stack_info:
            out["stack"] = self.formatStack(record.stack_info)
        return json.dumps(out, ensure_ascii=False, default=str)


def _level(level: str | int) -> int:
    if isinstance(level, int):
        return level
    name = str(level).strip().upper()
    value = logging.getLevelName(name)
    if not isinstance(value, int):
        raise ObservabilityConfigError(
            f"log level {level!r} is not one of DEBUG, INFO, WARNING, ERROR, CRITICAL"
        )
    return value


def configure_logging(
    service: str,
    instance: str,
    fmt: str = "text",
    level: str | int = "INFO",
    stream: IO[str] | None = None,
) -> logging.Handler:
    """Send the root logger to ``stream`` (stderr) as ``text`` or ``json`` lines.

    Replaces the handler an earlier call installed (and only that one), so calling it again
    (tests, a restart in-process) does not double every line. Returns the handler.
    """
    fmt = _log_format(fmt, "log format")
    numeric = _level(level)
    handler = logging.StreamHandler(stream if stream is not None else sys.stderr)
    if fmt == "json":
        handler.setFormatter(JsonFormatter(service, instance))
    else:
        handler.setFormatter(logging.Formatter(TEXT_FORMAT))
    handler._promptservo = True  # type: ignore[attr-defined]
    root = logging.getLogger()
    for old in list(root.handlers):
        if getattr(old, "_promptservo", False):
            root.removeHandler(old)
            with contextlib.suppress(Exception):
                old.close()
    root.addHandler(handler)
    root.setLevel(numeric)
    return handler


def configure_logging_from_args(
    service: str, instance: str, args: argparse.Namespace
) -> ObservabilitySettings:
    """What a service's ``serve()`` calls first: logging as ``--log-format`` / ``--log-level``
    say; a bad setting exits with a message that names it (no traceback)."""
    try:
        settings = ObservabilitySettings.from_args(args)
        configure_logging(
            service, instance, settings.log_format, getattr(args, "log_level", "INFO")
        )
    except ObservabilityConfigError as exc:
        raise SystemExit(f"{service}: {exc}") from None
    return settings
