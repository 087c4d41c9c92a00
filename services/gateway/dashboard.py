"""The live dashboard: ``GET /`` (one page, no outside resources) and the robot event stream.

``GET /v1/robots/{robot}/stream`` is a Server-Sent Events stream (the browser's
``EventSource``, which cannot set headers, authenticates with ``?token=``). While it is open
the gateway watches the robot's ``camera``, ``mask`` and ``constraints`` keys
(:meth:`~services.gateway.bus.GatewayBus.watch`) and sends, at most ``fps`` times a second:

* ``frame``: the newest camera frame with the mask and the constraint geometry drawn on it by
  the composer's own :func:`~services.composer.overlay.draw_overlay`, as a JPEG (or PNG) data
  URL, plus what was drawn (only when something new arrived);
* ``task``: the robot's current task (its active one, else its latest) with the tail of its
  error history, whenever the task changes;
* ``robot``: connected, busy and active task, whenever they change.

A stream ends by itself after ``max_s`` (``EventSource`` reconnects at once, as told by the
``retry`` field), so open dashboards never hold a gateway shutdown for long.

The drawing is pure (:func:`render_view`): a mask or constraints older than ``stale_s``, or
from another task than the robot's current one, is not drawn, so nothing lingers over the live
image after a task ends.
"""

from __future__ import annotations

import asyncio
import base64
import json
from collections.abc import AsyncIterator
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, status
from fastapi import Path as PathParam
from fastapi.responses import FileResponse, StreamingResponse
from starlette.concurrency import run_in_threadpool

from services.bus import keys
from services.composer.wire import blank_composition as _blank
from services.composer.wire import from_message as composition_from
from services.gateway.bus import LiveView
from services.gateway.models import Task

if TYPE_CHECKING:
    from services.gateway.app import Gateway
    from services.gateway.registry import TaskRecord

__all__ = [
    "CONTENT_SECURITY_POLICY",
    "STATIC_DIR",
    "composition_from",
    "frame_event",
    "render_view",
    "router",
    "sse",
    "to_data_url",
]

STATIC_DIR: Final = Path(__file__).resolve().parent / "static"
STATIC_TYPES: Final = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".svg": "image/svg+xml",
    ".png": "image/png",
}
CONTENT_SECURITY_POLICY: Final = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; "
    "connect-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
"""The page loads only from the gateway itself (live images arrive as data URLs)."""

STALE_S: Final = 2.0
"""A mask or constraints message older than this is not drawn over the live image."""
MIN_SIDE: Final = 448
"""Frames are scaled up (by a whole factor) to at least this short side before drawing, so the
overlay's lines and text stay legible on small camera images (the sim's are 224 x 224)."""
HISTORY_ROWS: Final = 1000
"""Rows of error history sent with a task event (the newest)."""
KEEPALIVE_S: Final = 10.0
RETRY_MS: Final = 500

ImageFormat = Literal["jpeg", "png"]


# ------------------------------------------------------------------------------------ pure


def _fresh(received_ns: int, now_ns: int, stale_s: float) -> bool:
    return received_ns > 0 and now_ns - received_ns <= stale_s * 1e9


def _scale_factor(h: int, w: int, min_side: int) -> int:
    return max(1, min(4, -(-min_side // max(1, min(h, w)))))


def render_view(
    view: LiveView,
    *,
    now_ns: int,
    task_id: str | None = None,
    stale_s: float = STALE_S,
    min_side: int = MIN_SIDE,
) -> tuple[np.ndarray, dict[str, Any]] | None:
    """The overlay image (RGB uint8) of ``view`` and a summary of what was drawn; None
    without a camera frame. Masks and constraints that are stale, of another size than the
    frame, or of another task than ``task_id`` (when given) are left out."""
    import cv2

    from services.composer.overlay import draw_overlay

    frame = view.camera
    if frame is None:
        return None
    img = frame.image if frame.image.ndim == 3 else np.repeat(frame.image[..., None], 3, axis=2)
    h, w = img.shape[:2]

    def current(msg: Any, received_ns: int) -> bool:
        if msg is None or not _fresh(received_ns, now_ns, stale_s):
            return False
        return task_id is None or msg.task_id in (None, task_id)

    mask = view.mask if current(view.mask, view.mask_ns) else None
    cons = view.constraints if current(view.constraints, view.constraints_ns) else None
    if cons is not None and cons.image_shape is not None and tuple(cons.image_shape) != (h, w):
        cons = None  # geometry from another camera size cannot be placed on this frame
    k = _scale_factor(h, w, min_side)
    shape = (h * k, w * k)
    big = cv2.resize(img, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR) if k > 1 else img
    prob = None
    if mask is not None:
        prob = cv2.resize(mask.prob, (shape[1], shape[0]), interpolation=cv2.INTER_LINEAR)
        prob = prob.astype(np.float32) / 255.0
    comp = composition_from(cons, shape, k) if cons is not None else _blank(shape)
    title = mask.prompt if mask is not None else None
    out = draw_overlay(np.ascontiguousarray(big), prob, comp, title=title)
    summary: dict[str, Any] = {
        "width": int(w),
        "height": int(h),
        "camera_frame_id": int(frame.frame_id),
        "age_ms": round(max(0, now_ns - frame.stamp_ns) / 1e6, 1),
        "mask": None
        if mask is None
        else {
            "frame_id": int(mask.frame_id),
            "prompt": mask.prompt,
            "segmenter": mask.segmenter,
            "latency_ms": round(float(mask.latency_ms), 1),
            "coverage": round(float((mask.prob > 127).mean()), 4),
        },
        "constraints": None
        if cons is None
        else {
            "found": bool(cons.found),
            "reason": cons.reason,
            "labels": list(cons.labels),
            "raw": None if cons.raw is None else [float(v) for v in cons.raw],
            "error_px": cons.error_px,
        },
    }
    return out, summary


def to_data_url(rgb: np.ndarray, fmt: ImageFormat = "jpeg", quality: int = 80) -> str:
    """``data:image/...;base64,...`` of an RGB image, for an ``<img src>``."""
    import cv2

    bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
    if fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    else:
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover - OpenCV does not fail on valid uint8 images
        raise ValueError(f"could not encode a {rgb.shape} image as {fmt}")
    return f"data:image/{fmt};base64,{base64.b64encode(buf.tobytes()).decode('ascii')}"


def frame_event(
    view: LiveView, *, now_ns: int, task_id: str | None, fmt: ImageFormat
) -> dict[str, Any] | None:
    """The ``frame`` event's data: the overlay as a data URL plus its summary."""
    rendered = render_view(view, now_ns=now_ns, task_id=task_id)
    if rendered is None:
        return None
    image, summary = rendered
    return {"image": to_data_url(image, fmt), **summary}


def sse(event: str, data: Any) -> str:
    """One Server-Sent Event: ``event:`` and a one-line JSON ``data:``."""
    return f"event: {event}\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"


def task_event(record: TaskRecord | None) -> dict[str, Any] | None:
    """The ``task`` event's data: the task as ``GET /v1/tasks/{id}`` has it, history cut to
    the newest :data:`HISTORY_ROWS` rows."""
    if record is None:
        return None
    out = Task.from_record(record).model_dump(mode="json")
    out["history_rows"] = len(out["history"])
    out["history"] = out["history"][-HISTORY_ROWS:]
    return out


# ------------------------------------------------------------------------------------ HTTP

router = APIRouter()


def _static_file(name: str) -> FileResponse:
    path = STATIC_DIR / name
    media = STATIC_TYPES.get(path.suffix)
    if media is None or path.parent != STATIC_DIR or not path.is_file():
        raise HTTPException(status.HTTP_404_NOT_FOUND, detail=f"no static file {name!r}")
    return FileResponse(
        path,
        media_type=media,
        headers={"Content-Security-Policy": CONTENT_SECURITY_POLICY, "Cache-Control": "no-cache"},
    )


@router.get("/", tags=["dashboard"], summary="The dashboard page", response_class=FileResponse)
def dashboard() -> FileResponse:
    """The live dashboard: pick a robot, type a prompt, start or cancel a task, watch the camera
    with the mask and constraint overlay, the task state and the error plot."""
    return _static_file("index.html")


@router.get("/static/{name}", include_in_schema=False)
def static(name: str) -> FileResponse:
    return _static_file(name)


def _current_task(gateway: Gateway, robot: str) -> TaskRecord | None:
    active = gateway.registry.active_task(robot)
    if active is not None:
        return active
    latest = gateway.registry.tasks(robot=robot, limit=1)
    return latest[0] if latest else None


def _robot_event(gateway: Gateway, robot: str) -> dict[str, Any]:
    view = next((r for r in gateway.robot_views() if r.id == robot), None)
    if view is None:
        return {"id": robot, "connected": False, "busy": False, "active_task": None}
    return {
        "id": robot,
        "connected": view.connected,
        "busy": view.busy,
        "active_task": view.active_task,
    }


async def _events(
    request: Request, gateway: Gateway, robot: str, fps: float, fmt: ImageFormat, max_s: float
) -> AsyncIterator[str]:
    loop = asyncio.get_running_loop()
    period = 1.0 / fps
    end = loop.time() + max_s
    gateway.bus.watch(robot)
    try:
        yield f"retry: {RETRY_MS}\n" + sse("hello", {"robot": robot, "fps": fps, "max_s": max_s})
        last_sent = loop.time()
        last_task: object = ()
        last_robot: dict[str, Any] | None = None
        last_view: tuple[int, int, int] | None = None
        while not await request.is_disconnected():
            record = _current_task(gateway, robot)
            task_key = None if record is None else (record.id, record.revision, record.state)
            out: list[str] = []
            if task_key != last_task:
                out.append(sse("task", task_event(record)))
                last_task = task_key
            robot_now = _robot_event(gateway, robot)
            if robot_now != last_robot:
                out.append(sse("robot", robot_now))
                last_robot = robot_now
            view = await run_in_threadpool(gateway.bus.live_view, robot)  # decodes frames
            if view.camera is not None and view.revision != last_view:
                task_id = record.id if record is not None and record.active else None
                data = await run_in_threadpool(
                    frame_event, view, now_ns=gateway.clock(), task_id=task_id, fmt=fmt
                )
                if data is not None:
                    out.append(sse("frame", data))
                last_view = view.revision
            now = loop.time()
            if now >= end:
                out.append(sse("bye", {"reason": f"stream lasts {max_s:g} s; reconnect"}))
            if not out and now - last_sent >= KEEPALIVE_S:
                out.append(": keepalive\n\n")
            if out:
                yield "".join(out)
                last_sent = now
            if now >= end:
                return
            await asyncio.sleep(period)
    finally:
        gateway.bus.unwatch(robot)


@router.get(
    "/v1/robots/{robot}/stream",
    tags=["dashboard"],
    summary="Live view of a robot (Server-Sent Events)",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "Events hello, robot, task, frame, bye (see the description).",
        },
        404: {"description": "No such robot has been seen"},
    },
)
def stream(
    request: Request,
    robot: Annotated[str, PathParam(description="Robot id, as GET /v1/robots lists it.")],
    fps: Annotated[float, Query(ge=0.2, le=15, description="Most frame events a second.")] = 5.0,
    format: Annotated[  # noqa: A002 - the query parameter's public name
        ImageFormat, Query(description="Image format of the frame data URLs.")
    ] = "jpeg",
    max_s: Annotated[
        float, Query(ge=1, le=3600, description="The stream ends after this many seconds.")
    ] = 30.0,
) -> StreamingResponse:
    """Server-Sent Events for the dashboard: ``frame`` (the camera with the mask and constraint
    overlay as a data URL, at most ``fps`` a second, only when something new arrived),
    ``task`` (the robot's active or latest task with its error history), ``robot``
    (connected/busy) and, after ``max_s``, ``bye`` (``EventSource`` then reconnects).
    Browsers authenticate with ``?token=`` (EventSource cannot send headers)."""
    try:
        keys.validate_id(robot)
    except ValueError as exc:
        raise HTTPException(422, detail=str(exc)) from None
    gateway: Gateway = request.app.state.gateway
    if robot not in gateway.bus.robots():
        known = ", ".join(sorted(gateway.bus.robots())) or "none"
        raise HTTPException(
            status.HTTP_404_NOT_FOUND,
            detail=f"robot {robot!r} has not been seen on the bus (robots seen: {known})",
        )
    return StreamingResponse(
        _events(request, gateway, robot, fps, format, max_s),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )
