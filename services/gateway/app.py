"""The REST gateway: accept prompts as tasks, hand them to the servo over the bus, report.

:func:`create_app` builds the FastAPI app around a :class:`~services.gateway.bus.GatewayBus`
and a :class:`~services.gateway.registry.TaskRegistry`; both are injected (``Depends``) into
the handlers through ``app.state``, so there are no module globals and tests build as many apps
as they like. Startup starts the bus and a sweep of the task timeouts; shutdown (uvicorn's
answer to SIGTERM or Ctrl-C) stops both.

Around the routes: :class:`~services.gateway.security.SecurityMiddleware` (API keys on
``/v1/``, rate limit, body size), CORS only when origins are configured, and
:class:`~services.gateway.metrics.MetricsMiddleware` outermost, so ``GET /metrics`` counts the
401s and 429s too. With ``db``, tasks live in a :class:`~services.gateway.store.TaskStore` as
well and are read back (and reconciled, see :meth:`TaskRegistry.restore`) at the next start.

Imports neither torch nor anything that does: the gateway runs on hosts without a GPU stack.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Annotated, Any, Final

from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from services import __version__
from services.bus.messages import TaskState
from services.bus.observability import log_ids
from services.gateway.artifacts import router as artifacts_router
from services.gateway.bus import GatewayBus
from services.gateway.dashboard import router as dashboard_router
from services.gateway.http import (
    AllowMiddleware,
    field_error,
    http_error,
    mount_docs,
    validation_error,
)
from services.gateway.metrics import GatewayMetrics, MetricsMiddleware
from services.gateway.models import (
    ErrorMessage,
    Health,
    RobotView,
    Task,
    TaskCreate,
    TaskSummary,
)
from services.gateway.registry import RobotBusyError, TaskRecord, TaskRegistry, UnknownTaskError
from services.gateway.security import SecurityMiddleware, SecuritySettings, is_protected
from services.gateway.segment import router as segment_router
from services.gateway.settings import GatewaySettings
from services.gateway.store import TaskStore
from services.gateway.supervision import SupervisedServicesView, supervisor_view

__all__ = ["Gateway", "create_app", "router"]

log = logging.getLogger("promptservo.gateway")

RETRY_AFTER_S = 2
"""``Retry-After`` sent with 503: services announce themselves within about a second."""

DESCRIPTION = """\
Send a prompt, the arm servos onto what it refers to.

A task moves through `queued` (accepted, waiting for a servo to pick it up), then `probing`
(the servo estimates its Jacobian), `servoing`, `grasping`, and ends `succeeded`, `failed` or
`cancelled`. Poll `GET /v1/tasks/{id}` to follow it; `DELETE` it to stop the arm.

Every `/v1/` endpoint needs an API key: `Authorization: Bearer <key>` (a GET may pass
`?token=<key>` instead). 401: no or a wrong key; 429: over the per-key rate limit (see
`Retry-After`); 413: body too large.
"""


class Gateway:
    """What the handlers share: the bus, the task registry, the settings and the clock (and
    the metrics, and the task store when there is one)."""

    def __init__(
        self,
        bus: GatewayBus,
        registry: TaskRegistry,
        settings: GatewaySettings,
        clock: Callable[[], int],
        *,
        metrics: GatewayMetrics | None = None,
        store: TaskStore | None = None,
    ) -> None:
        self.bus = bus
        self.registry = registry
        self.settings = settings
        self.clock = clock
        self.started_ns = clock()
        self.metrics = metrics if metrics is not None else GatewayMetrics()
        self.store = store

    def sweep(self) -> list[TaskRecord]:
        """Apply the task timeouts; a task the gateway fails is also cancelled on the bus, in
        case its servo got it late or is only slow to report."""
        ended = self.registry.expire(servo_live=self.servo_live())
        for record in ended:
            log.warning(
                "task %s on %s %s: %s",
                record.id,
                record.robot,
                record.state,
                record.reason,
                extra=log_ids(record.robot, record.id),
            )
            if record.state == "failed":
                self.bus.send_task(record.to_spec("cancel"))
        return ended

    def servo_live(self) -> bool | None:
        """Whether a servo liveliness token is seen (None: the bus does not watch servos)."""
        live = self.bus.live_services()
        return bool(live["servo"]) if "servo" in live else None

    def robot_views(self) -> list[RobotView]:
        now = self.clock()
        active = self.registry.active_tasks()
        return [
            RobotView.from_sighting(
                s, now_ns=now, timeout_s=self.settings.robot_timeout_s, active=active.get(robot)
            )
            for robot, s in sorted(self.bus.robots().items())
        ]

    def connected_robots(self) -> list[str]:
        return [r.id for r in self.robot_views() if r.connected]

    def services_view(self) -> SupervisedServicesView:
        live = {
            name: list(instances) for name, instances in sorted(self.bus.live_services().items())
        }
        required = list(self.settings.required_services)
        missing = [name for name in required if not live.get(name)]
        return SupervisedServicesView(
            services=live,
            required=required,
            missing=missing,
            ready=not missing,
            supervisor=supervisor_view(),
        )

    def resolve_robot(self, requested: str | None) -> str:
        """The robot a new task goes to; 422 on ``robot`` when it cannot be decided."""
        views = {r.id: r for r in self.robot_views()}
        connected = [r for r, v in views.items() if v.connected]
        listed = ", ".join(connected) if connected else "none"
        hint = "start a robot (e.g. `promptservo sim`) and wait for its joint states"
        if requested is None:
            if len(connected) == 1:
                return connected[0]
            if not connected:
                raise field_error(
                    "robot_none",
                    ("body", "robot"),
                    f"no robot is connected, so none can be chosen: {hint}",
                    None,
                )
            raise field_error(
                "robot_ambiguous",
                ("body", "robot"),
                f"{len(connected)} robots are connected ({listed}): name one in 'robot'",
                None,
            )
        if requested in connected:
            return requested
        seen = views.get(requested)
        why = (
            f"robot {requested!r} sent no joint state for {seen.seen_ago_s:.1f} s"
            if seen is not None
            else f"robot {requested!r} is unknown"
        )
        raise field_error(
            "robot_unknown", ("body", "robot"), f"{why}; connected robots: {listed}", requested
        )

    def require_services(self) -> None:
        """503 naming each required service with no live instance."""
        missing = self.services_view().missing
        if missing:
            raise HTTPException(
                status.HTTP_503_SERVICE_UNAVAILABLE,
                detail=(
                    f"no live instance of {', '.join(missing)}: a task needs "
                    f"{', '.join(self.settings.required_services)}; start the missing service(s) "
                    f"(e.g. `promptservo {missing[0]}`) and retry"
                ),
                headers={"Retry-After": str(RETRY_AFTER_S)},
            )

    def health(self) -> Health:
        bus = self.bus.health()
        services = self.services_view()
        return Health(
            status="ok" if bus.ok else "unavailable",
            bus=bus.detail,
            ready=services.ready,
            missing_services=services.missing,
            robots_connected=len(self.connected_robots()),
            tasks_active=len(self.registry.active_tasks()),
            uptime_s=round((self.clock() - self.started_ns) / 1e9, 3),
        )


def get_gateway(request: Request) -> Gateway:
    """The app's :class:`Gateway`, with the task timeouts applied, so every answer is current."""
    gateway: Gateway = request.app.state.gateway
    gateway.sweep()
    return gateway


GatewayDep = Annotated[Gateway, Depends(get_gateway)]

router = APIRouter()

_NOT_FOUND = {404: {"model": ErrorMessage, "description": "No task with that id"}}
BODY_RESPONSES: Final[dict[int | str, dict[str, Any]]] = {
    400: {"model": ErrorMessage, "description": "Content-Length is not a number"},
    413: {"model": ErrorMessage, "description": "The body is larger than --max-body-bytes"},
}
"""What the security middleware answers before a body reaches a handler (D12)."""


@router.post(
    "/v1/tasks",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Task,
    tags=["tasks"],
    summary="Start a task",
    responses={
        **BODY_RESPONSES,
        409: {"model": ErrorMessage, "description": "The robot already has an active task"},
        503: {"model": ErrorMessage, "description": "A service a task needs is not running"},
    },
)
def create_task(body: TaskCreate, gateway: GatewayDep, response: Response) -> Task:
    """Queue a task on a robot and publish it to the robot's task key.

    422 names the field at fault; 409 when the robot is busy; 503 names the services (segmenter,
    composer, servo) that have no live instance.
    """
    robot = gateway.resolve_robot(body.robot)
    gateway.require_services()
    record = gateway.registry.create(
        robot=robot, prompt=body.prompt, constraints=body.constraints, grasp=body.grasp
    )
    gateway.bus.send_task(record.to_spec("start"))
    response.headers["Location"] = f"/v1/tasks/{record.id}"
    return Task.from_record(record)


@router.get("/v1/tasks", response_model=list[TaskSummary], tags=["tasks"], summary="List tasks")
def list_tasks(
    gateway: GatewayDep,
    robot: Annotated[str | None, Query(description="Only this robot's tasks.")] = None,
    state: Annotated[TaskState | None, Query(description="Only tasks in this state.")] = None,
    limit: Annotated[int, Query(ge=1, le=1000, description="At most this many.")] = 100,
) -> list[TaskSummary]:
    """Tasks, newest first (without their error history; get one task for that)."""
    records = gateway.registry.tasks(robot=robot, state=state, limit=limit)
    return [TaskSummary.from_record(r) for r in records]


@router.get(
    "/v1/tasks/{task_id}",
    response_model=Task,
    tags=["tasks"],
    summary="Get a task",
    responses=_NOT_FOUND,
)
def get_task(task_id: str, gateway: GatewayDep) -> Task:
    """State, reason, error history and timestamps of one task."""
    return Task.from_record(gateway.registry.get(task_id))


@router.delete(
    "/v1/tasks/{task_id}",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=Task,
    tags=["tasks"],
    summary="Cancel a task",
    responses={
        200: {"model": Task, "description": "Already ended, or cancelled before a servo ran it"},
        **_NOT_FOUND,
    },
)
def cancel_task(task_id: str, gateway: GatewayDep, response: Response) -> Task:
    """Stop a task: the servo holds the arm still and reports ``cancelled``.

    202 while the cancel travels to the servo (the task stays active, ``cancel_requested``
    true, until it confirms); 200 when there was nothing to wait for.
    """
    outcome = gateway.registry.request_cancel(task_id)
    if outcome.kind != "finished":
        gateway.bus.send_task(outcome.record.to_spec("cancel"))
    if outcome.kind != "requested":
        response.status_code = status.HTTP_200_OK
    return Task.from_record(outcome.record)


@router.get("/v1/robots", response_model=list[RobotView], tags=["robots"], summary="List robots")
def list_robots(gateway: GatewayDep) -> list[RobotView]:
    """Robots seen through their joint states, with their last state and whether busy."""
    return gateway.robot_views()


@router.get(
    "/v1/services",
    response_model=SupervisedServicesView,
    tags=["services"],
    summary="List services",
)
def list_services(gateway: GatewayDep) -> SupervisedServicesView:
    """Live instances by service, from their liveliness tokens; under `promptservo up`, also
    each process it runs, with its restarts and last exit."""
    return gateway.services_view()


@router.get(
    "/healthz",
    response_model=Health,
    tags=["health"],
    summary="Health",
    responses={503: {"model": Health, "description": "The gateway cannot use the bus"}},
)
def healthz(gateway: GatewayDep, response: Response) -> Health:
    """200 while the gateway can use the bus (``ready`` says whether tasks can start)."""
    health = gateway.health()
    if health.status != "ok":
        response.status_code = status.HTTP_503_SERVICE_UNAVAILABLE
    return health


@router.get("/metrics", include_in_schema=False)
def metrics(request: Request) -> Response:
    """Prometheus metrics of this gateway (text format; OpenMetrics when asked for)."""
    gateway: Gateway = request.app.state.gateway
    body, content_type = gateway.metrics.render(request.headers.get("accept"))
    return Response(body, media_type=content_type)


async def _sweep_forever(gateway: Gateway) -> None:
    while True:
        await asyncio.sleep(gateway.settings.sweep_interval_s)
        try:
            gateway.sweep()
        except Exception:
            log.exception("task sweep failed")


def _log_state_changes(record: TaskRecord) -> None:
    event = record.events[-1]
    if event.at_ns == record.updated_ns:
        log.info(
            "task %s on %s: %s %s",
            record.id,
            record.robot,
            event.state,
            event.reason,
            extra=log_ids(record.robot, record.id),
        )


def create_app(
    bus: GatewayBus,
    settings: GatewaySettings | None = None,
    *,
    registry: TaskRegistry | None = None,
    clock: Callable[[], int] = time.time_ns,
    security: SecuritySettings | None = None,
    db: str | Path | None = None,
    metrics: GatewayMetrics | None = None,
) -> FastAPI:
    """The gateway app on ``bus``. ``registry`` defaults to an in-memory one built from
    ``settings``; pass another to keep tasks elsewhere.

    ``security`` defaults to :meth:`SecuritySettings.from_sources` on the environment, which
    raises :class:`~services.gateway.security.SecurityConfigError` when no API key is
    configured and auth is not explicitly off (``PROMPTSERVO_AUTH=off``): pass
    ``SecuritySettings.disabled()`` for local use and tests. ``db``: an SQLite file (or
    ``":memory:"``) to keep tasks in, read back at once; None keeps them in memory only.
    ``metrics`` defaults to a fresh :class:`GatewayMetrics` (its own registry).
    """
    settings = settings or GatewaySettings()
    if security is None:
        security = SecuritySettings.from_sources()
    if metrics is None:
        metrics = GatewayMetrics(instance=str(getattr(bus, "instance", "gateway")))
    if registry is None:
        registry = TaskRegistry(
            ack_timeout_s=settings.ack_timeout_s,
            status_timeout_s=settings.status_timeout_s,
            max_tasks=settings.max_tasks,
            max_history=settings.max_history,
            clock=clock,
        )
    registry.add_listener(_log_state_changes)
    registry.add_listener(metrics.on_task)
    metrics.watch_active(lambda: len(registry.active_tasks()))
    store = to_cancel = None
    if db is not None:
        store = TaskStore(
            db,
            max_tasks=settings.max_tasks,
            max_history=settings.max_history,
            on_error=lambda exc: metrics.store_errors.inc(),
        )
        try:
            registry.add_listener(store.save)
            to_cancel = _restore(registry, store, metrics)
        except BaseException:
            store.close()
            raise
    gateway = Gateway(bus, registry, settings, clock, metrics=metrics, store=store)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        bus.start(registry.apply_status)
        for record in to_cancel or ():  # tasks the restart ended, or whose cancel was pending
            bus.send_task(record.to_spec("cancel"))
        sweeper = asyncio.create_task(_sweep_forever(gateway))
        try:
            yield
        finally:
            sweeper.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await sweeper
            bus.close()
            if store is not None:
                await asyncio.to_thread(store.close)

    app = FastAPI(
        title="promptservo gateway",
        version=__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
        docs_url=None,  # served below from the package's own assets, not a CDN
        redoc_url=None,
    )
    app.state.gateway = gateway
    mount_docs(app)
    app.include_router(router)
    app.include_router(segment_router)  # POST /v1/segment
    app.include_router(dashboard_router)  # GET /, /static/*, /v1/robots/{robot}/stream
    app.include_router(artifacts_router)  # GET /v1/tasks/{id}/artifacts[/{name}]

    async def not_found(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status.HTTP_404_NOT_FOUND)

    async def conflict(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=status.HTTP_409_CONFLICT)

    app.add_exception_handler(UnknownTaskError, not_found)
    app.add_exception_handler(RobotBusyError, conflict)
    app.add_exception_handler(RequestValidationError, validation_error)
    app.add_exception_handler(StarletteHTTPException, http_error)
    _guard(app, security, metrics)
    log.info("gateway security: %s", security.describe())
    return app


def _restore(registry: TaskRegistry, store: TaskStore, metrics: GatewayMetrics) -> list[TaskRecord]:
    """Read the stored tasks back into ``registry``; the ones to cancel on the bus."""
    records = store.load(limit=registry.max_tasks)
    to_cancel = registry.restore(records)
    metrics.tasks_restored.inc(len(records))
    if records:
        active = len(registry.active_tasks())
        failed = sum(1 for r in to_cancel if r.terminal)
        log.info(
            "restored %d task(s) from %s: %d still active (followed while their servo reports), "
            "%d failed by the restart",
            len(records),
            store.path,
            active,
            failed,
        )
    return to_cancel


_AUTH_RESPONSES: dict[str, dict[str, Any]] = {
    "401": {
        "description": "No API key, or a wrong one",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorMessage"}}},
    },
    "429": {
        "description": "Over the per-key rate limit; retry after `Retry-After` seconds",
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorMessage"}}},
    },
}


def _guard(app: FastAPI, security: SecuritySettings, metrics: GatewayMetrics) -> None:
    """The middleware stack (innermost first: allowed methods, security, CORS, metrics) and the
    OpenAPI description of the API key, so ``/docs`` can send it ("Authorize")."""
    app.add_middleware(AllowMiddleware, routes=lambda: app.router.routes)
    app.add_middleware(SecurityMiddleware, settings=security, on_reject=metrics.on_reject)
    if security.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(security.cors_origins),
            allow_methods=["GET", "POST", "DELETE", "OPTIONS"],
            allow_headers=["Authorization", "Content-Type"],
            expose_headers=["Location", "Retry-After"],
            max_age=600,
        )
    app.add_middleware(MetricsMiddleware, metrics=metrics, routes=lambda: app.router.routes)

    plain_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = plain_openapi()
        if security.auth:
            components = schema.setdefault("components", {})
            components.setdefault("securitySchemes", {})["apiKey"] = {
                "type": "http",
                "scheme": "bearer",
                "description": "An API key of this gateway (GET also accepts ?token=KEY)",
            }
            components.setdefault("schemas", {}).setdefault(
                "ErrorMessage", ErrorMessage.model_json_schema()
            )
            for path, operations in schema.get("paths", {}).items():
                if not is_protected(path):
                    continue
                for operation in operations.values():
                    operation.setdefault("security", [{"apiKey": []}])
                    for code, response in _AUTH_RESPONSES.items():
                        operation.setdefault("responses", {}).setdefault(code, response)
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
