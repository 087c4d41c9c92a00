"""The gateway's Prometheus metrics, served at ``GET /metrics`` on the gateway's own port.

Each app builds its own :class:`GatewayMetrics` on a
:class:`~services.bus.observability.ServiceMetrics` (its own ``CollectorRegistry``, with the
``promptservo_service_info`` and ``process_*`` collectors every service has), so tests can run
many apps in one process and a scrape shows exactly one gateway.

:class:`MetricsMiddleware` counts every HTTP request by method, route *template*
(``/v1/tasks/{task_id}``, not the id: bounded cardinality) and status, including the 401, 413
and 429 the security middleware answers before any route runs.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator

from prometheus_client import Counter, Gauge, Histogram
from starlette.routing import BaseRoute, Mount, compile_path

from services.bus.messages import TERMINAL_STATES
from services.bus.observability import ServiceMetrics
from services.gateway.registry import TaskRecord
from services.gateway.security import ASGIApp, Message, Receive, Rejection, Scope, Send

__all__ = ["GatewayMetrics", "MetricsMiddleware", "route_template"]

UNMATCHED = "unmatched"
"""The ``route`` label of requests no route matches (so random paths add no series)."""

_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})
_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 10.0)


class GatewayMetrics:
    """Counters and gauges of one gateway app (names prefixed ``promptservo_gateway_``)."""

    def __init__(self, instance: str = "gateway", base: ServiceMetrics | None = None) -> None:
        self.base = base if base is not None else ServiceMetrics("gateway", instance)
        self.registry = self.base.registry
        m = self.base
        self.requests: Counter = m.counter(
            "promptservo_gateway_http_requests_total",
            "HTTP requests answered, by method, route template and status code",
            ("method", "route", "status"),
        )
        self.request_seconds: Histogram = m.histogram(
            "promptservo_gateway_http_request_duration_seconds",
            "Time from request to the end of the response, by route template",
            ("route",),
            buckets=_LATENCY_BUCKETS,
        )
        self.tasks_created: Counter = m.counter(
            "promptservo_gateway_tasks_created_total", "Tasks accepted by POST /v1/tasks"
        )
        self.task_outcomes: Counter = m.counter(
            "promptservo_gateway_task_outcomes_total",
            "Tasks that ended, by final state (succeeded, failed, cancelled)",
            ("state",),
        )
        for state in TERMINAL_STATES:
            self.task_outcomes.labels(state=state)
        self.tasks_active: Gauge = m.gauge(
            "promptservo_gateway_tasks_active", "Tasks not ended yet (each holds its robot)"
        )
        self.auth_failures: Counter = m.counter(
            "promptservo_gateway_auth_failures_total",
            "Requests refused with 401, by reason (missing or invalid key)",
            ("reason",),
        )
        for reason in ("missing", "invalid"):
            self.auth_failures.labels(reason=reason)
        self.rate_limited: Counter = m.counter(
            "promptservo_gateway_rate_limited_requests_total",
            "Requests refused with 429 by the per-key rate limit",
        )
        self.body_too_large: Counter = m.counter(
            "promptservo_gateway_request_body_too_large_total",
            "Requests refused with 413 (body over --max-body-bytes)",
        )
        self.store_errors: Counter = m.counter(
            "promptservo_gateway_store_errors_total",
            "Failed writes of task records to the SQLite store",
        )
        self.tasks_restored: Counter = m.counter(
            "promptservo_gateway_tasks_restored_total",
            "Tasks read back from the store when the gateway started",
        )

    def watch_active(self, count: Callable[[], int]) -> None:
        """Read the active-task gauge from ``count()`` at every scrape."""
        self.tasks_active.set_function(lambda: float(count()))

    def on_task(self, record: TaskRecord) -> None:
        """A registry listener: count creations and outcomes (each task ends exactly once)."""
        if record.revision == 0:
            self.tasks_created.inc()
        if record.terminal:
            self.task_outcomes.labels(state=record.state).inc()

    def on_reject(self, kind: Rejection) -> None:
        """The security middleware's callback."""
        if kind == "auth_missing":
            self.auth_failures.labels(reason="missing").inc()
        elif kind == "auth_invalid":
            self.auth_failures.labels(reason="invalid").inc()
        elif kind == "rate_limited":
            self.rate_limited.inc()
        elif kind == "body_too_large":
            self.body_too_large.inc()

    def render(self, accept: str | None = None) -> tuple[bytes, str]:
        return self.base.render(accept)


def _templates(routes: Iterable[BaseRoute], prefix: str = "") -> Iterator[tuple[str, bool]]:
    """``(template, is_mount)`` of every route under ``routes``, descending into included
    routers (FastAPI wraps those in a route of their own that has no ``path``)."""
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            context = getattr(route, "include_context", None)
            yield from _templates(inner.routes, prefix + str(getattr(context, "prefix", "")))
        elif isinstance(getattr(route, "path", None), str):
            yield prefix + route.path, isinstance(route, Mount)  # type: ignore[attr-defined]


def route_template(routes: Iterable[BaseRoute], path: str) -> str:
    """The template of the first route whose path matches ``path`` (any method), else
    :data:`UNMATCHED`; for requests that never reached the router (refused with 401, 429)."""
    for template, mount in _templates(routes):
        if mount:
            if path == template or path.startswith(template.rstrip("/") + "/"):
                return template
        elif compile_path(template)[0].match(path):
            return template
    return UNMATCHED


class MetricsMiddleware:
    """Counts each HTTP request once its response has started (status known) or failed (500).

    The duration is observed when the response ends, so a stream (Server-Sent Events) counts
    for as long as it was open.
    """

    def __init__(
        self,
        app: ASGIApp,
        metrics: GatewayMetrics,
        routes: Callable[[], Iterable[BaseRoute]],
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.app = app
        self.metrics = metrics
        self.routes = routes
        self.clock = clock

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = self.clock()
        status: list[int] = []

        async def watched(message: Message) -> None:
            if message["type"] == "http.response.start":
                status.append(int(message["status"]))
            await send(message)

        try:
            await self.app(scope, receive, watched)
        except Exception:
            if not status:
                status.append(500)  # what the server error middleware answers
            raise
        finally:
            code = str(status[0]) if status else "499"  # client went away before an answer
            matched = getattr(scope.get("route"), "path", None)  # set by the router
            route = (
                matched
                if isinstance(matched, str)
                else route_template(self.routes(), str(scope.get("path", "")))
            )
            method = str(scope.get("method", "GET"))
            self.metrics.requests.labels(
                method=method if method in _METHODS else "other", route=route, status=code
            ).inc()
            self.metrics.request_seconds.labels(route=route).observe(self.clock() - start)
