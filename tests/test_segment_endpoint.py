"""POST /v1/segment: uploads, errors and the OpenAPI description on the in-memory bus; then the
real thing over Zenoh, the segmenter's responder running a tiny (tabletop-micro) model."""

from __future__ import annotations

import socket
import struct
import threading
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from services.bus.messages import SegmentReply, SegmentRequest, decode_png
from services.gateway.app import create_app
from services.gateway.bus import InMemoryBus
from services.gateway.security import SecuritySettings
from services.gateway.segment import ImageError, decode_image, image_size
from services.gateway.settings import MAX_PROMPT_LENGTH

pytestmark = pytest.mark.timeout(120)

KEY = "segment-test-key-0123456789"


def picture(h: int = 40, w: int = 60, seed: int = 0) -> np.ndarray:
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def png_bytes(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", rgb[..., ::-1] if rgb.ndim == 3 else rgb)
    assert ok
    return buf.tobytes()


def jpeg_bytes(rgb: np.ndarray, **kw: int) -> bytes:
    params = [cv2.IMWRITE_JPEG_PROGRESSIVE, kw.get("progressive", 0)]
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], params)
    assert ok
    return buf.tobytes()


def brightness(req: SegmentRequest) -> SegmentReply:
    """A stand-in segmenter: the mask is the image's red channel."""
    return SegmentReply(
        frame_id=1,
        request_frame_id=req.frame_id,
        prob=np.ascontiguousarray(req.image[..., 0]),
        prompt=req.prompt,
        segmenter="seg-a",
        latency_ms=3.25,
    )


@pytest.fixture
def bus() -> InMemoryBus:
    return InMemoryBus()


@pytest.fixture
def client(bus: InMemoryBus) -> Iterator[TestClient]:
    app = create_app(bus, security=SecuritySettings(api_keys=(KEY,), rate_limit=None))
    with TestClient(app, headers={"Authorization": f"Bearer {KEY}"}) as c:
        yield c


def upload(client: TestClient, data: bytes, prompt: str | None = "the red marker", **kw: Any):
    form = {"prompt": prompt} if prompt is not None else {}
    return client.post(
        "/v1/segment", files={"image": ("scene.png", data, "image/png")}, data=form, **kw
    )


def only_error(response: Any, status: int = 422) -> dict[str, Any]:
    assert response.status_code == status, response.text
    (error,) = response.json()["detail"]
    return error


# ------------------------------------------------------------------------------------ uploads


def test_multipart_upload_returns_the_mask_png_of_the_input_size(
    client: TestClient, bus: InMemoryBus
) -> None:
    bus.serve_segment("seg-a", brightness)
    img = picture()
    r = upload(client, png_bytes(img), "  the red marker ")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert r.headers["x-segmenter"] == "seg-a" and r.headers["x-mask-size"] == "60x40"
    assert float(r.headers["x-segment-latency-ms"]) == pytest.approx(3.2, abs=0.06)
    mask = decode_png(r.content)
    assert mask.shape == (40, 60) and mask.dtype == np.uint8
    assert np.array_equal(mask, img[..., 0])  # lossless end to end
    ((instance, sent),) = bus.segment_requests
    assert instance == "seg-a" and sent.prompt == "the red marker"
    assert np.array_equal(sent.image, img)


def test_a_referent_judged_absent_says_so_in_the_headers(
    client: TestClient, bus: InMemoryBus
) -> None:
    def judged(req: SegmentRequest) -> SegmentReply:
        return SegmentReply(
            frame_id=1, request_frame_id=req.frame_id, prob=np.zeros(req.image.shape[:2], np.uint8),
            prompt=req.prompt, segmenter="seg-a", latency_ms=2.0, presence=0.0312,
            presence_threshold=0.138,
        )  # fmt: skip

    bus.serve_segment("seg-a", judged)
    r = upload(client, png_bytes(picture()), "a stapler")
    assert r.status_code == 200, r.text
    assert r.headers["x-presence"] == "0.0312" and r.headers["x-presence-threshold"] == "0.1380"
    assert r.headers["x-presence-verdict"] == "absent" and not decode_png(r.content).any()
    bus.serve_segment("seg-a", brightness)  # a model without a presence head: no such headers
    r = upload(client, png_bytes(picture()), "a stapler")
    assert r.status_code == 200 and "x-presence" not in r.headers


def test_raw_body_upload_with_the_prompt_in_the_query(client: TestClient, bus: InMemoryBus) -> None:
    bus.serve_segment("seg-a", brightness)
    img = picture(31, 17, seed=2)
    r = client.post(
        "/v1/segment",
        content=jpeg_bytes(img, progressive=1),
        params={"prompt": "the mug"},
        headers={"Content-Type": "image/jpeg"},
    )
    assert r.status_code == 200, r.text
    assert decode_png(r.content).shape == (31, 17)
    gray = png_bytes(img[..., 1])  # gray PNGs become RGB for the segmenter
    r = client.post("/v1/segment?prompt=x", content=gray, headers={"Content-Type": "image/png"})
    assert r.status_code == 200 and bus.segment_requests[-1][1].image.shape == (31, 17, 3)


def test_requests_spread_over_the_live_segmenters(client: TestClient, bus: InMemoryBus) -> None:
    for name in ("seg-a", "seg-b", "seg-c"):
        bus.serve_segment(name, brightness)
    data = png_bytes(picture(8, 8))
    for _ in range(30):
        assert upload(client, data).status_code == 200
    used = {instance for instance, _ in bus.segment_requests}
    assert used == {"seg-a", "seg-b", "seg-c"}


# ------------------------------------------------------------------------------------ errors


def test_no_live_segmenter_is_503_with_retry_after(client: TestClient) -> None:
    r = upload(client, png_bytes(picture()))
    assert r.status_code == 503 and r.headers["retry-after"]
    assert "no live segmenter" in r.json()["detail"]


def test_bad_images_and_prompts_are_422_naming_the_field(
    client: TestClient, bus: InMemoryBus
) -> None:
    bus.serve_segment("seg-a", brightness)
    good = png_bytes(picture())
    err = only_error(upload(client, b"GIF89a not what we read"))
    assert err["loc"] == ["body", "image"] and "not a PNG or JPEG" in err["msg"]
    err = only_error(upload(client, good[:33] + b"\0" * 50))  # header intact, pixels garbage
    assert err["loc"] == ["body", "image"] and "could not be decoded" in err["msg"]
    err = only_error(upload(client, b""))
    assert "empty" in err["msg"]
    for prompt in ("", "   ", None):
        err = only_error(upload(client, good, prompt))
        assert err["loc"] == ["body", "prompt"] and "prompt is empty" in err["msg"]
    err = only_error(upload(client, good, "x" * (MAX_PROMPT_LENGTH + 1)))
    assert f"at most {MAX_PROMPT_LENGTH}" in err["msg"]
    r = client.post("/v1/segment", data={"prompt": "the mug"}, files={"other": ("a", b"1")})
    assert only_error(r)["loc"] == ["body", "image"]
    r = client.post("/v1/segment", content=b"{}", headers={"Content-Type": "application/json"})
    assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
    r = upload(client, good, params={"timeout_s": 0})
    assert r.status_code == 422
    assert bus.segment_requests == []  # nothing bad reached the segmenter


def test_a_decompression_bomb_is_refused_from_its_header(
    client: TestClient, bus: InMemoryBus
) -> None:
    bus.serve_segment("seg-a", brightness)
    ihdr = struct.pack(">IIBBBBB", 100_000, 100_000, 8, 2, 0, 0, 0)
    chunk = struct.pack(">I", len(ihdr)) + b"IHDR" + ihdr
    bomb = b"\x89PNG\r\n\x1a\n" + chunk + struct.pack(">I", zlib.crc32(b"IHDR" + ihdr))
    err = only_error(upload(client, bomb))
    assert "100000x100000" in err["msg"] and "at most" in err["msg"]


def test_timeouts_refusals_and_wrong_masks(client: TestClient, bus: InMemoryBus) -> None:
    data = png_bytes(picture())
    bus.set_instances("segmenter", "seg-silent")  # alive, but nobody answers
    r = upload(client, data, params={"timeout_s": 0.5})
    assert r.status_code == 504 and "did not answer within 0.5 s" in r.json()["detail"]

    def refuse(req: SegmentRequest) -> SegmentReply:
        raise RuntimeError("CUDA out of memory")

    bus.serve_segment("seg-silent", None)
    bus.serve_segment("seg-bad", refuse)
    r = upload(client, data)
    assert r.status_code == 502 and "CUDA out of memory" in r.json()["detail"]

    def small(req: SegmentRequest) -> SegmentReply:
        return brightness(req).replace(prob=np.zeros((4, 4), np.uint8))

    bus.serve_segment("seg-bad", small)
    r = upload(client, data)
    assert r.status_code == 502 and "4x4 mask for a 60x40 image" in r.json()["detail"]


def test_the_api_key_guards_it(bus: InMemoryBus) -> None:
    bus.serve_segment("seg-a", brightness)
    app = create_app(bus, security=SecuritySettings(api_keys=(KEY,), rate_limit=None))
    with TestClient(app) as anonymous:
        assert upload(anonymous, png_bytes(picture())).status_code == 401
        assert bus.segment_requests == []


def test_openapi_documents_both_upload_forms_and_the_png_answer(client: TestClient) -> None:
    op = client.get("/openapi.json").json()["paths"]["/v1/segment"]["post"]
    body = op["requestBody"]["content"]
    assert {"multipart/form-data", "image/png", "image/jpeg"} <= set(body)
    assert set(body["multipart/form-data"]["schema"]["required"]) == {"image"}  # or ?prompt=
    assert "image/png" in op["responses"]["200"]["content"]
    assert {"422", "502", "503", "504"} <= set(op["responses"])
    assert {p["name"] for p in op["parameters"]} == {"prompt", "timeout_s"}


# ------------------------------------------------------------------------------------ pure


def test_form_parsing_is_byte_exact(client: TestClient, bus: InMemoryBus) -> None:
    """python-multipart (Starlette's form parser) hands the file over byte for byte, even when
    it holds CRLFs and boundary-like runs; a truncated or boundary-less body is a 422."""
    bus.serve_segment("seg-a", brightness)
    img = picture(9, 11, seed=4)
    data = png_bytes(img) + b"\r\n--\r\n\r\n--x"  # trailing bytes after IEND: still a PNG
    r = client.post(
        "/v1/segment",
        files={"image": ("a b.png", data, "image/png")},
        data={"prompt": "the r\u00e9d marker"},
    )
    assert r.status_code == 200, r.text
    ((_, sent),) = bus.segment_requests
    assert np.array_equal(sent.image, img) and sent.prompt == "the r\u00e9d marker"
    req = httpx.Request(
        "POST", "http://gw/v1/segment", files={"image": ("a.png", data, "image/png")}
    )
    body, ctype = req.read(), req.headers["content-type"]
    for bad_body, bad_type in ((body[:-10], ctype), (body, "multipart/form-data")):
        r = client.post("/v1/segment", content=bad_body, headers={"content-type": bad_type})
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["type"] in ("multipart_invalid", "image_missing"), r.text


def test_the_hand_written_multipart_parser_is_gone() -> None:
    import services.gateway.segment as segment

    assert not hasattr(segment, "parse_form_data") and not hasattr(segment, "FormPart")


def test_image_size_reads_headers_only() -> None:
    img = picture(23, 45)
    assert image_size(png_bytes(img)) == ("png", 45, 23)
    assert image_size(jpeg_bytes(img)) == ("jpeg", 45, 23)
    assert image_size(jpeg_bytes(img, progressive=1)) == ("jpeg", 45, 23)
    assert decode_image(png_bytes(img)).tolist() == img.tolist()
    with pytest.raises(ImageError, match="truncated"):
        image_size(jpeg_bytes(img)[:6])


# ------------------------------------------------------------------------------------ Zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def until(pred: Callable[[], Any], timeout: float = 10.0) -> Any:
    deadline = time.monotonic() + timeout
    while not (got := pred()) and time.monotonic() < deadline:
        time.sleep(0.02)
    return got


def test_over_zenoh_the_segmenter_answers_with_its_model(tmp_path: Path) -> None:
    """Gateway (ZenohGatewayBus) and segmenter responder (a tiny CLIPUNetr checkpoint) on a
    loopback router: the mask is the model's own prediction at the input size; an --oracle
    segmenter refuses uploads (502); a live instance without the responder is 503; a slow one
    is 504."""
    torch = pytest.importorskip("torch")
    from services.bus.runtime import declare_liveliness, open_router
    from services.bus.session import BusSettings, open_session
    from services.gateway.zenoh_bus import ZenohGatewayBus
    from services.segmenter.checkpoint import save_checkpoint
    from services.segmenter.inference import Segmenter
    from services.segmenter.model.registry import build_model
    from services.segmenter.service import model_predictor, serialised, serve_segment

    torch.manual_seed(0)
    # a presence head with threshold 0: every referent judged present, so the maps stay as the
    # decoder made them and the judgement travels in the headers
    model = build_model(
        "clipunetr", "tabletop-micro", input_size=32, presence=8, presence_threshold=0.0
    )
    ckpt = save_checkpoint(model, tmp_path / "micro")
    predictor = serialised(model_predictor(str(ckpt), "cpu", 2))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router([endpoint])
    settings = BusSettings(mode="client", connect=(endpoint,), multicast=False)
    seg = open_session(settings)
    closables: list[Any] = []
    try:
        closables.append(serve_segment(seg, "seg-model", predictor))
        closables.append(serve_segment(seg, "seg-oracle", predictor, oracle=True))
        tokens = [declare_liveliness(seg, "segmenter", "seg-model")]
        gw_bus = ZenohGatewayBus.open(settings, instance="gw-seg")
        closables.append(gw_bus)
        app = create_app(gw_bus, security=SecuritySettings.disabled())
        img = picture(50, 70, seed=5)
        with TestClient(app) as client:
            assert until(lambda: gw_bus.live_services()["segmenter"] == ("seg-model",))
            r = upload(client, png_bytes(img), "the yellow banana")
            assert r.status_code == 200, r.text
            assert r.headers["x-segmenter"] == "seg-model"
            mask = decode_png(r.content)
            assert mask.shape == (50, 70)
            local = Segmenter.load(ckpt, device="cpu")
            (direct,), (presence,) = local.predict_scored([img], ["the yellow banana"])
            expect = np.clip(np.rint(direct * 255), 0, 255).astype(np.uint8)
            assert np.abs(mask.astype(int) - expect.astype(int)).max() <= 1
            assert mask.std() > 0  # a real map, not a constant
            assert presence is not None
            assert float(r.headers["x-presence"]) == pytest.approx(presence, abs=1e-4)
            assert r.headers["x-presence-threshold"] == "0.0000"
            assert r.headers["x-presence-verdict"] == "present"

            tokens[0].undeclare()
            tokens = [declare_liveliness(seg, "segmenter", "seg-oracle")]
            assert until(lambda: gw_bus.live_services()["segmenter"] == ("seg-oracle",))
            r = upload(client, png_bytes(img))
            assert r.status_code == 502 and "--oracle" in r.json()["detail"]

            tokens[0].undeclare()
            tokens = [declare_liveliness(seg, "segmenter", "seg-old")]
            assert until(lambda: gw_bus.live_services()["segmenter"] == ("seg-old",))
            r = upload(client, png_bytes(img), params={"timeout_s": 5})
            assert r.status_code == 503 and "nothing answers" in r.json()["detail"]

            gate = threading.Event()

            def slow(frames: Any, prompts: Any) -> Any:
                gate.wait(5)
                return predictor(frames, prompts)

            closables.append(serve_segment(seg, "seg-old", slow))
            t0 = time.monotonic()
            r = upload(client, png_bytes(img), params={"timeout_s": 0.5})
            gate.set()
            assert r.status_code == 504 and time.monotonic() - t0 < 4
        for token in tokens:
            token.undeclare()
    finally:
        for closable in closables:
            closable.close()
        seg.close()
        router.close()
