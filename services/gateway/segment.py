"""``POST /v1/segment``: one image and a prompt in, the segmenter's mask PNG out.

The gateway does no segmentation itself (it never imports torch): it reads the upload, checks
it is a PNG or JPEG of sane size, picks a live segmenter instance from the liveliness tokens and
asks it over the bus (:meth:`~services.gateway.bus.GatewayBus.segment`, a query on
``promptservo/segment/<instance>``). The answer is the probability map x 255 as an 8-bit gray
PNG of the input's size.

Two upload forms, because both are what clients reach for: ``multipart/form-data`` with an
``image`` file part and a ``prompt`` text part (a browser form, ``curl -F``), or the image
bytes as the raw body (``Content-Type: image/png`` or ``image/jpeg``, ``curl --data-binary``)
with ``?prompt=``. The multipart body is parsed by python-multipart (through Starlette's
``Request.form()``, FastAPI's own upload path), not by hand.

The image size is read from the PNG or JPEG header before anything is decoded, so a small
file that claims a huge image (a decompression bomb) is refused without allocating it.
"""

from __future__ import annotations

import random
import struct
from typing import Annotated, Any, Final

import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException as StarletteHTTPException

from services.bus.messages import ContractError, SegmentRequest, encode_png, judged_absent
from services.gateway.bus import (
    GatewayBus,
    SegmentError,
    SegmentRefused,
    SegmentTimeout,
    SegmentUnavailable,
)
from services.gateway.settings import (
    MAX_PROMPT_LENGTH,
    PROMPT_PATTERN,
    prompt_problem,
    strip_prompt,
)

__all__ = [
    "DEFAULT_TIMEOUT_S",
    "MAX_PIXELS",
    "MIN_TIMEOUT_S",
    "ImageError",
    "decode_image",
    "image_size",
    "router",
    "segment_image",
]

SEGMENTER: Final = "segmenter"
DEFAULT_TIMEOUT_S: Final = 10.0
"""How long the gateway waits for the segmenter (a cold GPU model can take a few seconds)."""
MAX_TIMEOUT_S: Final = 60.0
MIN_TIMEOUT_S: Final = 0.1
"""Shortest wait accepted: less cannot cover one bus round trip, so it could only time out
(``timeout_s=5e-324`` was accepted)."""
MAX_FORM_PARTS: Final = 8
"""Parts a form may have (it needs two: ``image`` and ``prompt``)."""
MAX_PIXELS: Final = 25_000_000
"""Largest image accepted (5000 x 5000): the segmenter works at a few hundred pixels anyway,
and the mask comes back at the input size."""
MAX_UPLOAD_BYTES: Final = 64 * 1024 * 1024
"""A last guard; the API middleware's ``--max-body-bytes`` (8 MiB by default) is the real one."""
RETRY_AFTER_S: Final = 2

PNG_SIGNATURE: Final = b"\x89PNG\r\n\x1a\n"
_JPEG_SOF: Final = frozenset({*range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC})
"""Start-of-frame markers (baseline, progressive, lossless...); C4, C8, CC are not frames."""
_RAW_TYPES: Final = ("image/png", "image/jpeg", "application/octet-stream")


class ImageError(ValueError):
    """The upload is not an image this endpoint reads (its message says what to send)."""


# ------------------------------------------------------------------------------------ pure


def image_size(data: bytes) -> tuple[str, int, int]:
    """``(format, width, height)`` from a PNG or JPEG header, without decoding the pixels."""
    if data.startswith(PNG_SIGNATURE):
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise ImageError("the PNG is truncated or has no IHDR header")
        width, height = struct.unpack(">II", data[16:24])
        return "png", int(width), int(height)
    if data.startswith(b"\xff\xd8"):
        i = 2
        while i + 4 <= len(data):
            if data[i] != 0xFF:
                raise ImageError(f"the JPEG is malformed (no marker at byte {i})")
            marker = data[i + 1]
            if marker == 0xFF:  # fill byte
                i += 1
                continue
            if marker in (0x01, *range(0xD0, 0xD9)):  # markers without a length
                i += 2
                continue
            (length,) = struct.unpack(">H", data[i + 2 : i + 4])
            if marker in _JPEG_SOF:
                if i + 9 > len(data):
                    break
                height, width = struct.unpack(">HH", data[i + 5 : i + 9])
                return "jpeg", int(width), int(height)
            if marker == 0xDA or length < 2:  # scan data before any frame header
                break
            i += 2 + length
        raise ImageError("the JPEG is truncated or has no frame header")
    head = data[:8].hex(" ") if data else "nothing"
    raise ImageError(
        f"the upload is not a PNG or JPEG image (it starts with {head}); send a .png or .jpg"
    )


def decode_image(data: bytes, *, max_pixels: int = MAX_PIXELS) -> np.ndarray:
    """PNG or JPEG bytes -> uint8 RGB (H, W, 3); gray and alpha become RGB, EXIF rotation is
    applied (so the mask matches the picture as it is shown). ``ImageError`` when unreadable."""
    if not data:
        raise ImageError("the image is empty (0 bytes)")
    fmt, width, height = image_size(data)
    if width < 1 or height < 1:
        raise ImageError(f"the {fmt.upper()} header says {width}x{height} pixels")
    if width * height > max_pixels:
        raise ImageError(
            f"the image is {width}x{height} pixels; at most {max_pixels:,} pixels are accepted "
            "(scale it down: the segmenter works at a few hundred pixels anyway)"
        )
    import cv2

    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ImageError(f"the {fmt.upper()} image ({len(data)} bytes) could not be decoded")
    return np.ascontiguousarray(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))


def check_prompt(prompt: str | None) -> str:
    """The prompt stripped; ``ValueError`` with what to send when empty, too long, or holding
    control characters."""
    problem = prompt_problem(prompt or "")
    text = strip_prompt(prompt or "")
    if problem is not None:
        raise ValueError(problem.replace("say what to look for", "say what to segment"))
    return text


def segment_image(
    bus: GatewayBus, image: np.ndarray, prompt: str, instance: str, timeout_s: float
) -> tuple[bytes, dict[str, str]]:
    """Ask ``instance`` for the mask of ``image``: its PNG and the response headers.

    Blocking (run it in a worker thread). A segmenter whose mask is not the image's size is
    refused (``SegmentRefused``): the promise to the client is a mask it can lay over its image.
    """
    req = SegmentRequest(frame_id=0, image=image, prompt=prompt, encoding="png")
    reply = bus.segment(req, instance, timeout_s)
    h, w = image.shape[:2]
    if reply.prob.shape != (h, w):
        raise SegmentRefused(
            f"segmenter {instance} answered a {reply.prob.shape[1]}x{reply.prob.shape[0]} mask "
            f"for a {w}x{h} image"
        )
    headers = {
        "X-Segmenter": reply.segmenter,
        "X-Segment-Latency-Ms": f"{reply.latency_ms:.1f}",
        "X-Mask-Size": f"{w}x{h}",
    }
    if reply.presence is not None and reply.presence_threshold is not None:
        # the model's judgement that the prompt's referent is in view (a model with a presence
        # head): below the threshold the mask is empty, and X-Presence-Verdict says so
        headers["X-Presence"] = f"{reply.presence:.4f}"
        headers["X-Presence-Threshold"] = f"{reply.presence_threshold:.4f}"
        headers["X-Presence-Verdict"] = "absent" if judged_absent(reply) else "present"
    return encode_png(reply.prob), headers


# ------------------------------------------------------------------------------------ HTTP


def _invalid(kind: str, loc: tuple[str, ...], msg: str) -> RequestValidationError:
    return RequestValidationError([{"type": kind, "loc": loc, "msg": msg, "input": None}])


async def _read_upload(request: Request, query_prompt: str | None) -> tuple[bytes, str | None]:
    """``(image bytes, prompt)`` from a multipart or raw upload; 422/415 when neither fits.

    A multipart body is parsed by Starlette's ``Request.form()`` (python-multipart underneath,
    FastAPI's own upload parser), with a part count bounded like the body size."""
    ctype = request.headers.get("content-type", "")
    media = ctype.split(";", 1)[0].strip().lower()
    if media not in ("multipart/form-data", *_RAW_TYPES):
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            detail=(
                f"Content-Type {media or 'missing'} is not accepted: send multipart/form-data "
                "with an 'image' file and a 'prompt' field, or the PNG/JPEG bytes as the body "
                "(Content-Type image/png or image/jpeg) with ?prompt="
            ),
        )
    if media != "multipart/form-data":
        body = await request.body()
        _check_size(len(body))
        return body, query_prompt
    try:
        form = await request.form(max_files=MAX_FORM_PARTS, max_fields=MAX_FORM_PARTS)
    except StarletteHTTPException as exc:  # python-multipart refused it (Starlette says why)
        why = f"malformed multipart body: {exc.detail}"
        raise _invalid("multipart_invalid", ("body",), why) from None
    except ValueError as exc:
        raise _invalid("multipart_invalid", ("body",), f"malformed multipart body: {exc}") from None
    try:
        image = form.get("image")
        if image is None:
            named = ", ".join(sorted(set(form.keys()))) or "none"
            raise _invalid(
                "image_missing",
                ("body", "image"),
                f"the form has no 'image' part (parts: {named}); send the file as image=@FILE",
            )
        if isinstance(image, str):
            raise _invalid(
                "image_missing",
                ("body", "image"),
                "the form's 'image' part is a text field, not a file: send it as image=@FILE",
            )
        data = await image.read()
        _check_size(len(data))
        prompt = form.get("prompt")
        if prompt is not None and not isinstance(prompt, str):
            prompt = (await prompt.read(MAX_UPLOAD_BYTES)).decode("utf-8", "replace")
    finally:
        await form.close()
    return data, prompt if prompt is not None else query_prompt


def _check_size(n: int) -> None:
    if n > MAX_UPLOAD_BYTES:
        raise HTTPException(
            status.HTTP_413_REQUEST_ENTITY_TOO_LARGE,
            detail=f"the upload is {n:,} bytes; at most {MAX_UPLOAD_BYTES:,} are accepted",
        )


_REQUEST_BODY: Final[dict[str, Any]] = {
    "required": True,
    "description": (
        "Either a form with an `image` file (PNG or JPEG) and a `prompt` field, or the image "
        "bytes as the whole body with the prompt in `?prompt=`."
    ),
    "content": {
        "multipart/form-data": {
            "schema": {
                "type": "object",
                "required": ["image"],  # the prompt may come as ?prompt= instead
                "properties": {
                    "image": {
                        "type": "string",
                        "format": "binary",
                        "description": "PNG or JPEG, at most 25 Mpx",
                    },
                    "prompt": {
                        "type": "string",
                        "minLength": 1,
                        "maxLength": MAX_PROMPT_LENGTH,
                        "pattern": PROMPT_PATTERN,
                        "description": (
                            "What to segment, e.g. 'the yellow banana' (required here or in "
                            "?prompt=; this field wins)"
                        ),
                    },
                },
            }
        },
        "image/png": {"schema": {"type": "string", "format": "binary"}},
        "image/jpeg": {"schema": {"type": "string", "format": "binary"}},
    },
}

router = APIRouter()


@router.post(
    "/v1/segment",
    tags=["segment"],
    summary="Segment one image",
    response_class=Response,
    responses={
        200: {
            "content": {"image/png": {"schema": {"type": "string", "format": "binary"}}},
            "description": (
                "The mask: 8-bit gray PNG of the input's size, probability x 255. Headers "
                "X-Segmenter (instance), X-Segment-Latency-Ms, X-Mask-Size (WxH); from a model "
                "with a presence head also X-Presence (the probability that the prompt's "
                "referent is in view), X-Presence-Threshold and X-Presence-Verdict (present "
                "or absent; an absent one's mask is empty)."
            ),
        },
        400: {"description": "Content-Length is not a number"},
        413: {"description": "The body is larger than --max-body-bytes"},
        415: {"description": "Neither multipart/form-data nor a PNG/JPEG body"},
        422: {"description": "Unreadable image, or empty or over-long prompt"},
        502: {"description": "The segmenter refused the request or answered wrongly"},
        503: {"description": "No segmenter instance is live (or none serves segmentation)"},
        504: {"description": "The segmenter did not answer in time"},
    },
    openapi_extra={"requestBody": _REQUEST_BODY},
)
async def segment(
    request: Request,
    prompt: Annotated[
        str | None,
        Query(description="The prompt, for a raw-body upload (a form's `prompt` field wins)."),
    ] = None,
    timeout_s: Annotated[
        float,
        Query(ge=MIN_TIMEOUT_S, le=MAX_TIMEOUT_S, description="Seconds to wait for the segmenter."),
    ] = DEFAULT_TIMEOUT_S,
) -> Response:
    """Upload an image and a prompt; get the mask PNG (probability x 255, the image's size),
    computed by a live segmenter instance over the bus.

    ```
    curl -H "Authorization: Bearer $KEY" -F image=@scene.png -F prompt="the red marker" \\
         -o mask.png http://127.0.0.1:8000/v1/segment
    ```
    """
    data, raw_prompt = await _read_upload(request, prompt)
    try:
        text = check_prompt(raw_prompt)
    except ValueError as exc:
        raise _invalid("prompt_invalid", ("body", "prompt"), str(exc)) from None
    try:
        image = await run_in_threadpool(decode_image, data)
    except ImageError as exc:
        raise _invalid("image_invalid", ("body", "image"), str(exc)) from None
    bus: GatewayBus = request.app.state.gateway.bus
    live = list(bus.live_services().get(SEGMENTER, ()))
    if not live:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            detail="no live segmenter instance: start one (`promptservo segmenter`) and retry",
            headers={"Retry-After": str(RETRY_AFTER_S)},
        )
    instance = random.choice(live)  # spreads the load; any live instance serves any request
    try:
        png, headers = await run_in_threadpool(segment_image, bus, image, text, instance, timeout_s)
    except SegmentTimeout as exc:
        raise HTTPException(status.HTTP_504_GATEWAY_TIMEOUT, detail=str(exc)) from None
    except SegmentUnavailable as exc:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE,
            detail=str(exc),
            headers={"Retry-After": str(RETRY_AFTER_S)},
        ) from None
    except (SegmentError, ContractError) as exc:
        raise HTTPException(status.HTTP_502_BAD_GATEWAY, detail=str(exc)) from None
    return Response(png, media_type="image/png", headers=headers)
