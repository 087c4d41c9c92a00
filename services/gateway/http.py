"""The gateway's HTTP plumbing, apart from its routes: errors in FastAPI's own shape whatever
their input (D6, D11), complete ``Allow`` headers (D13), and Swagger UI and ReDoc served from
the ``fastapi-offline`` package instead of a CDN."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Final

import fastapi_offline
from fastapi import FastAPI, Request, Response, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.responses import HTMLResponse, JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match, Mount
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send

__all__ = [
    "DOCS_ASSETS",
    "AllowMiddleware",
    "allowed_methods",
    "field_error",
    "http_error",
    "json_safe",
    "mount_docs",
    "validation_error",
]


def field_error(
    kind: str, loc: tuple[str | int, ...], msg: str, value: Any
) -> RequestValidationError:
    """A 422 in FastAPI's own shape (``{"detail": [{"type", "loc", "msg", "input"}]}``) for
    checks that need more than the body, such as whether the named robot is connected."""
    return RequestValidationError([{"type": kind, "loc": loc, "msg": msg, "input": value}])


def json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by its JSON-literal spelling ("NaN",
    "Infinity", "-Infinity"), so an error that echoes such input can still be sent (D6)."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


async def validation_error(request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's 422, with inputs made serialisable (a NaN literal in a body answered 500)."""
    assert isinstance(exc, RequestValidationError)
    errors = json_safe(jsonable_encoder(exc.errors()))
    return JSONResponse({"detail": errors}, status_code=status.HTTP_422_UNPROCESSABLE_CONTENT)


async def http_error(request: Request, exc: Exception) -> Response:
    """Starlette's HTTP errors, except that a 422 always carries FastAPI's list ``detail``
    (D11: a handler's ``HTTPException(422, "text")`` answered a plain string)."""
    assert isinstance(exc, StarletteHTTPException)
    headers = dict(exc.headers or {})
    if exc.status_code in (204, 304):
        return Response(status_code=exc.status_code, headers=headers)
    detail: Any = exc.detail
    if exc.status_code == status.HTTP_422_UNPROCESSABLE_CONTENT and isinstance(detail, str):
        where = "path" if request.path_params else "query"
        detail = [{"type": "value_error", "loc": [where], "msg": detail, "input": None}]
    return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=headers)


_METHODS: Final = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


def allowed_methods(routes: Iterable[BaseRoute], scope: Scope) -> set[str]:
    """Every method some route answers at the scope's path (asked through Starlette's own
    ``Route.matches``, so included routers count too); empty when no route has the path."""
    methods: set[str] = set()
    for method in _METHODS:
        probe = {**scope, "method": method}
        for route in routes:
            if isinstance(route, Mount):  # static files: read-only whatever it matches
                if method in ("GET", "HEAD") and route.matches(probe)[0] is Match.FULL:
                    methods.add(method)
                    break
            elif route.matches(probe)[0] is Match.FULL:
                methods.add(method)
                break
    if methods:
        methods.add("OPTIONS")
    return methods


class AllowMiddleware:
    """``OPTIONS`` answers 204 with the complete ``Allow`` of its path, and every 405 carries
    that same ``Allow`` (D13: Starlette listed only the methods of the first route that matched
    the path, e.g. ``POST`` alone for ``/v1/tasks``)."""

    def __init__(self, app: ASGIApp, routes: Callable[[], Iterable[BaseRoute]]) -> None:
        self.app = app
        self.routes = routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        asked = dict(scope)  # the router updates the scope in place (a Mount's root_path)
        if scope.get("method") == "OPTIONS":
            methods = allowed_methods(self.routes(), asked)
            if methods:
                allow = ", ".join(sorted(methods))
                await Response(status_code=204, headers={"Allow": allow})(scope, receive, send)
                return

        async def send_with_allow(message: Message) -> None:
            if message["type"] == "http.response.start" and message.get("status") == 405:
                allow = ", ".join(sorted(allowed_methods(self.routes(), asked)))
                headers = [(k, v) for k, v in message.get("headers", []) if k.lower() != b"allow"]
                message = {**message, "headers": [*headers, (b"allow", allow.encode())]}
            await send(message)

        await self.app(scope, receive, send_with_allow)


DOCS_ASSETS: Final = "/docs-assets"
"""Where the Swagger UI and ReDoc files of the ``fastapi-offline`` package are served."""


def mount_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI) and ``/redoc`` from assets shipped in a package, so they work on
    a robot network without internet; FastAPI's defaults load them from a CDN."""
    static = Path(fastapi_offline.__file__).parent / "static"
    app.mount(DOCS_ASSETS, StaticFiles(directory=static), name="docs-assets")
    title = f"{app.title} - API"
    oauth2 = "/docs/oauth2-redirect"

    @app.get("/docs", include_in_schema=False)
    def swagger() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=str(app.openapi_url),
            title=title,
            oauth2_redirect_url=oauth2,
            swagger_js_url=f"{DOCS_ASSETS}/swagger-ui-bundle.js",
            swagger_css_url=f"{DOCS_ASSETS}/swagger-ui.css",
            swagger_favicon_url=f"{DOCS_ASSETS}/favicon.png",
        )

    @app.get(oauth2, include_in_schema=False)
    def swagger_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=str(app.openapi_url),
            title=title,
            redoc_js_url=f"{DOCS_ASSETS}/redoc.standalone.js",
            redoc_favicon_url=f"{DOCS_ASSETS}/favicon.png",
            with_google_fonts=False,
        )
