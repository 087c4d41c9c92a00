"""The wire contract: every message round-trips, and anything off-contract is refused clearly."""

from __future__ import annotations

import faulthandler
import json
import os
import struct
import subprocess
import sys
import threading
import zlib
from collections import Counter
from collections.abc import Callable
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh

from services.bus import keys
from services.bus.messages import (
    MAGIC,
    MESSAGE_TYPES,
    CameraFrame,
    Constraints,
    ContractError,
    FrameCounter,
    JointCommand,
    JointState,
    MaskFrame,
    Message,
    SegmentReply,
    SegmentRequest,
    ServiceInfo,
    TaskSpec,
    TaskStatus,
    absence_reason,
    decode,
    decode_png,
    encode,
    encode_png,
    judged_absent,
    peek,
)
from services.bus.runtime import (
    ShutdownFlag,
    install_signal_handlers,
    rendezvous_assign,
    rendezvous_owner,
    rendezvous_score,
)

RNG = np.random.default_rng(7)


def scene(h: int = 48, w: int = 64) -> np.ndarray:
    """A rendered-looking RGB image: flat table, two coloured shapes, a little texture."""
    img = np.full((h, w, 3), (200, 190, 170), np.uint8)
    cv2.rectangle(img, (5, 6), (25, 30), (240, 220, 30), -1)
    cv2.circle(img, (45, 30), 10, (30, 80, 220), -1)
    img[::7, :, :] -= 20
    return img


def prob_map(h: int = 48, w: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    return (255 / (1 + np.exp(-(10 - np.hypot(yy - 20, xx - 30))))).astype(np.uint8)


def mask(**kw: object) -> MaskFrame:
    """A valid MaskFrame with ``kw`` changed."""
    fields: dict[str, object] = dict(
        robot="a", frame_id=0, source_frame_id=0, source_stamp_ns=0, prob=prob_map(),
        prompt="x", segmenter="s", latency_ms=1.0,
    )  # fmt: skip
    return MaskFrame(**{**fields, **kw})  # type: ignore[arg-type]


def samples() -> dict[str, Message]:
    """One or more instances of every message type, covering the edge cases."""
    out: dict[str, Message] = {
        "camera-rgb-raw": CameraFrame(robot="arm-1", frame_id=0, image=scene()),
        "camera-rgb-png": CameraFrame(
            robot="arm-1",
            frame_id=1,
            image=scene(),
            encoding="png",
            camera={"fx": 300.5, "cx": 32, "pose": [0.1, 0.2, 1.0], "name": "top"},
        ),
        "camera-gray-raw": CameraFrame(robot="a", frame_id=2, image=scene()[..., 0].copy()),
        "camera-gray-png": CameraFrame(
            robot="a", frame_id=3, image=scene()[..., 1].copy(), encoding="png"
        ),
        "camera-noise-png": CameraFrame(
            robot="a",
            frame_id=4,
            image=RNG.integers(0, 256, (17, 9, 3), dtype=np.uint8),
            encoding="png",
        ),
        "camera-1x1": CameraFrame(robot="a", frame_id=5, image=np.array([[7]], np.uint8)),
        "joints-full": JointState(
            robot="arm-1",
            frame_id=10,
            q=[0.1, -0.5, 1.2],
            dq=np.array([0.0, 0.01, -0.02]),
            ee_pose=[0.3, 0.4, np.pi / 3],
            gripper_opening=0.05,
            gripper_lowered=True,
            grasped="banana",
            task_id="t-7",
            verdict="failed",
            verdict_reason="wrong_object: closed on mug-1, not banana-2",
            command_id=41,
            tracks_commands=True,
        ),
        "joints-minimal": JointState(robot="arm-1", frame_id=11, q=np.array([1.0, 2.0])),
        "joints-empty": JointState(robot="arm-1", frame_id=12, q=[]),
        "command": JointCommand(
            robot="arm-1", frame_id=20, q_target=[0.2, 0.3, -0.1], task_id="t-1", gripper="close"
        ),
        "command-gripper-only": JointCommand(
            robot="arm-1", frame_id=21, q_target=[], gripper="lower", hold=True
        ),
        "mask-png": MaskFrame(
            robot="arm-1",
            frame_id=30,
            source_frame_id=1,
            source_stamp_ns=123,
            prob=prob_map(),
            prompt="the yellow banana",
            segmenter="seg-0",
            latency_ms=12.5,
            task_id="t-1",
            infer_ms=7.25,
            batch=3,
            presence=0.0412,
            presence_threshold=0.138,
        ),
        "mask-raw": MaskFrame(
            robot="arm-1",
            frame_id=31,
            source_frame_id=1,
            source_stamp_ns=123,
            prob=prob_map(5, 3),
            prompt="",
            segmenter="seg-0",
            latency_ms=0,
            encoding="raw",
        ),
        "constraints-found": Constraints(
            robot="arm-1",
            frame_id=40,
            source_frame_id=30,
            source_stamp_ns=123,
            task_id="t-1",
            found=True,
            constraints=("p2p", "par"),
            labels=("p2p_x", "p2p_y", "par"),
            error=[3.0, -4.0, 0.1],
            raw=np.array([3.0, -4.0, 0.2]),
            points={"target": [10.0, 20.0], "ee": np.array([13.0, 16.0])},
            lines={"target_axis": [0.6, 0.8, -10.0]},
            segments=[("p2p", [13.0, 16.0], [10.0, 20.0])],
            error_px=5.0,
            image_shape=(48, 64),
        ),
        "constraints-not-found": Constraints(
            robot="arm-1",
            frame_id=41,
            source_frame_id=31,
            found=False,
            reason="mask is empty (max probability 0.02 < 0.5)",
            error=[],
        ),
        "task-start": TaskSpec(
            robot="arm-1",
            frame_id=50,
            task_id="t-1",
            prompt="the red mug",
            constraints=("p2p", "l2l"),
            grasp=True,
            options={"max_steps": 80, "gain": 0.5},
        ),
        "task-cancel": TaskSpec(robot="arm-1", frame_id=51, task_id="t-1", action="cancel"),
        "status-running": TaskStatus(
            robot="arm-1",
            frame_id=60,
            task_id="t-1",
            state="servoing",
            step=3,
            history=[(0, 40.0), (1, 22.5), (2, 9.0)],
            error=[3.0, 4.0],
            created_ns=1,
            started_ns=2,
        ),
        "status-queued": TaskStatus(robot="arm-1", frame_id=61, task_id="t-2", state="queued"),
        "service-info": ServiceInfo(
            service="segmenter",
            instance="seg-0",
            version="0.1.0",
            pid=42,
            host="box",
            robots=("arm-1", "arm-2"),
            details={"device": "cpu", "model": "tabletop-tiny"},
        ),
        "segment-request": SegmentRequest(frame_id=70, image=scene(), prompt="the blue cup"),
        "segment-request-raw-robot": SegmentRequest(
            robot="arm-2", frame_id=71, image=scene()[..., 2].copy(), prompt="x", encoding="raw"
        ),
        "segment-reply": SegmentReply(
            frame_id=80,
            request_frame_id=70,
            prob=prob_map(),
            prompt="the blue cup",
            segmenter="seg-0",
            latency_ms=31.0,
        ),
        "segment-reply-judged": SegmentReply(
            frame_id=81,
            request_frame_id=71,
            prob=np.zeros((4, 6), np.uint8),
            prompt="a stapler",
            segmenter="seg-0",
            latency_ms=29.0,
            presence=0.5,
            presence_threshold=0.5,
        ),
    }
    return out


SAMPLES = samples()


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_round_trip(name: str) -> None:
    msg = SAMPLES[name]
    payload = encode(msg)
    assert payload[:3] == MAGIC
    back = decode(payload, type(msg))
    assert type(back) is type(msg)
    assert back == msg
    assert decode(payload) == msg  # without expected type, too
    assert peek(payload) == (msg.TYPE, msg.VERSION)
    for field_name in msg.ARRAYS:
        arr = getattr(back, field_name)
        if arr is not None:
            assert arr.flags.writeable, f"{name}.{field_name} arrives read-only"
            assert arr.dtype == getattr(msg, field_name).dtype


def test_every_message_type_is_covered_and_on_its_key() -> None:
    assert {m.TYPE for m in SAMPLES.values()} == set(MESSAGE_TYPES)
    for msg in SAMPLES.values():
        if msg.TYPE in keys.TOPICS:
            assert keys.parse_robot_key(msg.key) == (msg.robot, msg.TYPE)
        else:
            with pytest.raises(ContractError, match="no per-robot key"):
                _ = msg.key


def test_messages_are_immutable_and_compare_by_value() -> None:
    msg = SAMPLES["joints-full"]
    with pytest.raises(AttributeError):
        msg.frame_id = 3  # type: ignore[misc]
    assert msg.replace(frame_id=99) != msg
    assert msg.replace(frame_id=99).replace(frame_id=msg.frame_id) == msg
    other = msg.replace(q=msg.q + 1e-9)
    assert other != msg
    assert "image=<uint8 48x64x3>" in repr(SAMPLES["camera-rgb-raw"])


def test_png_is_a_real_rgb_png_and_smaller_for_scenes() -> None:
    img = scene(96, 128)
    raw = encode(CameraFrame(robot="a", frame_id=0, image=img))
    png = encode(CameraFrame(robot="a", frame_id=0, image=img, encoding="png"))
    assert len(png) < len(raw) / 4
    blob = encode_png(img)
    assert blob[:8] == b"\x89PNG\r\n\x1a\n"
    bgr = cv2.imdecode(np.frombuffer(blob, np.uint8), cv2.IMREAD_COLOR)
    np.testing.assert_array_equal(bgr[..., ::-1], img)  # any PNG viewer sees the right colours
    np.testing.assert_array_equal(decode_png(blob), img)
    with pytest.raises(ContractError, match="not a decodable PNG"):
        decode_png(b"definitely not a png")


def test_decode_accepts_zbytes() -> None:
    msg = SAMPLES["command"]
    assert decode(zenoh.ZBytes(encode(msg)), JointCommand) == msg
    assert decode(bytearray(encode(msg))) == msg
    assert decode(memoryview(encode(msg))) == msg


# ------------------------------------------------------------------------------------ refusal


def reframe(payload: bytes, mutate: Callable[[dict[str, Any]], None]) -> bytes:
    """Rewrite a payload's JSON header (with a valid checksum), as a foreign producer would."""
    _, framing, hlen, _ = struct.unpack_from(">3sBII", payload)
    header = json.loads(payload[12 : 12 + hlen])
    mutate(header)
    new = json.dumps(header).encode()
    body = new + payload[12 + hlen :]
    return struct.pack(">3sBII", MAGIC, framing, len(new), zlib.crc32(body)) + body


def test_version_mismatch_is_refused_with_what_to_do() -> None:
    payload = encode(SAMPLES["camera-rgb-raw"])
    newer = reframe(payload, lambda h: h.update(version=2))
    with pytest.raises(ContractError) as exc:
        decode(newer, CameraFrame)
    text = str(exc.value)
    assert "camera v2" in text and "camera v1" in text
    assert "producer is newer" in text and "upgrade the producer or consumer" in text
    older = reframe(payload, lambda h: h.update(version=0))
    with pytest.raises(ContractError, match="consumer is newer"):
        decode(older)


def test_joint_state_verdict_needs_its_task_and_a_known_value() -> None:
    js = SAMPLES["joints-full"]
    back = decode(encode(js), JointState)
    assert (back.task_id, back.verdict, back.verdict_reason) == (
        "t-7", "failed", "wrong_object: closed on mug-1, not banana-2"
    )  # fmt: skip
    assert back.command_id == 41
    # v2 added task_id / verdict / verdict_reason; v3 referent; v4 command_id
    assert JointState.VERSION == 4
    with pytest.raises(ContractError, match="command_id must be >= 0"):
        JointState(robot="arm-1", frame_id=1, q=[0.0], command_id=-1, tracks_commands=True)
    with pytest.raises(ContractError, match="needs tracks_commands"):
        JointState(robot="arm-1", frame_id=1, q=[0.0], command_id=3)
    with pytest.raises(ContractError, match="command_id must be an integer"):
        JointState(robot="arm-1", frame_id=1, q=[0.0], command_id=1.5)  # type: ignore[arg-type]
    with pytest.raises(ContractError, match="needs the task_id"):
        JointState(robot="arm-1", frame_id=1, q=[0.0], verdict="succeeded")
    with pytest.raises(ContractError, match="'succeeded', 'failed' or null"):
        JointState(robot="arm-1", frame_id=1, q=[0.0], task_id="t", verdict="maybe")  # type: ignore[arg-type]


def test_presence_travels_with_the_mask_and_says_why_a_map_is_empty() -> None:
    # MaskFrame v3 / SegmentReply v2: the model's judgement that the referent is in view
    assert (MaskFrame.VERSION, SegmentReply.VERSION) == (3, 2)
    back = decode(encode(SAMPLES["mask-png"]), MaskFrame)
    assert (back.presence, back.presence_threshold) == (0.0412, 0.138)
    why = absence_reason(back)
    assert why == "the segmenter judged 'the yellow banana' not in view (presence 0.041 < 0.138)"
    assert absence_reason(SAMPLES["mask-raw"]) is None  # no presence head: nothing judged
    assert absence_reason(mask(presence=0.138, presence_threshold=0.138)) is None  # at: present
    assert judged_absent(back) and not judged_absent(SAMPLES["mask-raw"])
    assert not judged_absent(mask(presence=0.138, presence_threshold=0.138))
    reply = decode(encode(SAMPLES["segment-reply-judged"]), SegmentReply)
    assert absence_reason(reply) is None and reply.presence == 0.5
    assert "not in view" in (absence_reason(mask(presence=0.0, presence_threshold=1.0)) or "")
    # a v2 producer (no presence fields) is refused by name, not misread
    older = reframe(encode(SAMPLES["mask-raw"]), lambda h: h.update(version=2))
    with pytest.raises(ContractError, match="mask v2 but this consumer speaks mask v3"):
        decode(older, MaskFrame)
    # a hostile payload: presence smuggled in as NaN or out of range is refused on decode
    for bad in (float("nan"), 2.0, -0.5, True):
        payload = reframe(
            encode(SAMPLES["mask-png"]), lambda h, v=bad: h["fields"].update(presence=v)
        )
        with pytest.raises(ContractError):
            decode(payload, MaskFrame)


def test_wrong_type_is_refused() -> None:
    payload = encode(SAMPLES["joints-full"])
    with pytest.raises(ContractError) as exc:
        decode(payload, CameraFrame)
    assert "expected camera v1 (CameraFrame)" in str(exc.value)
    assert f"received joints v{JointState.VERSION}" in str(exc.value)
    unknown = reframe(payload, lambda h: h.update(type="pointcloud"))
    with pytest.raises(ContractError, match="unknown message type 'pointcloud'"):
        decode(unknown)


def flip(payload: bytes, index: int) -> bytes:
    b = bytearray(payload)
    b[index] ^= 0x01
    return bytes(b)


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda p: b"", "shorter than the 12-byte frame prefix"),
        (lambda p: p[:10], "shorter than the 12-byte frame prefix"),
        (lambda p: b"GIF89a" + p[6:], "not the promptservo magic"),
        (lambda p: p[:3] + b"\x02" + p[4:], "framing v2"),
        (lambda p: p[:-1], "CRC-32 mismatch"),
        (lambda p: p + b"\x00", "CRC-32 mismatch"),
        (lambda p: flip(p, len(p) - 5), "CRC-32 mismatch"),  # one pixel bit
        (lambda p: flip(p, 20), "CRC-32 mismatch"),  # inside the header
        (lambda p: p[:4] + struct.pack(">I", 10**6) + p[8:], "header claims 1000000 bytes"),
        (lambda p: bytes(RNG.integers(0, 256, 300, dtype=np.uint8)), "not the promptservo magic"),
    ],
)
def test_corrupted_payload_is_refused(make: Callable[[bytes], bytes], match: str) -> None:
    payload = encode(SAMPLES["camera-rgb-raw"])
    with pytest.raises(ContractError, match=match):
        decode(make(payload), CameraFrame)


def _set_array(array: str, **changes: Any) -> Callable[[dict[str, Any]], None]:
    def mutate(h: dict[str, Any]) -> None:
        next(a for a in h["arrays"] if a["name"] == array).update(changes)

    return mutate


@pytest.mark.parametrize(
    ("sample", "mutate", "match"),
    [
        ("camera-rgb-raw", _set_array("image", shape=[48, 64, 4]), "needs 12288 bytes"),
        ("camera-rgb-png", _set_array("image", shape=[64, 48, 3]), "PNG decodes to"),
        ("camera-rgb-raw", _set_array("image", dtype="<f4"), "arrived as <f4, expected |u1"),
        ("camera-rgb-raw", _set_array("image", codec="jpeg"), "codec 'jpeg'"),
        ("camera-rgb-raw", _set_array("image", name="depth"), "no array field 'depth'"),
        ("camera-rgb-raw", _set_array("image", nbytes=10**9), "beyond the payload end"),
        ("camera-rgb-raw", lambda h: h["fields"].update(exposure=3), "does not define"),
        ("camera-rgb-raw", lambda h: h["fields"].pop("robot"), r"lacks required fields \['robot"),
        ("camera-rgb-raw", lambda h: h["arrays"].clear(), "unexpected bytes after its arrays"),
        ("camera-rgb-raw", lambda h: h["fields"].update(robot="a/b"), "invalid content"),
        ("command", lambda h: h["fields"].update(gripper="twist"), "gripper must be one of"),
        ("status-queued", lambda h: h["fields"].update(step="3"), "step must be an integer"),
        ("status-queued", lambda h: h.pop("fields"), "lacks type/version/fields/arrays"),
    ],
)
def test_off_schema_payload_is_refused(
    sample: str, mutate: Callable[[dict[str, Any]], None], match: str
) -> None:
    msg = SAMPLES[sample]
    with pytest.raises(ContractError, match=match):
        decode(reframe(encode(msg), mutate), type(msg))


@pytest.mark.parametrize(
    ("build", "match"),
    [
        (lambda: CameraFrame(robot="a", frame_id=0, image=np.zeros((4, 4, 3))), "must be uint8"),
        (
            lambda: CameraFrame(robot="a", frame_id=0, image=np.zeros((4, 4, 4), np.uint8)),
            r"HxW or HxWx3",
        ),
        (lambda: CameraFrame(robot="a", frame_id=0, image=np.zeros((0, 4), np.uint8)), "empty"),
        (
            lambda: CameraFrame(robot="a", frame_id=0, image=np.zeros(4, np.uint8)),
            "2-D or 3-D",
        ),
        (
            lambda: CameraFrame(robot="a", frame_id=0, image=scene(), encoding="jpeg"),
            "encoding must be one of raw, png",
        ),
        (lambda: CameraFrame(robot="a b", frame_id=0, image=scene()), "contains spaces"),
        (lambda: CameraFrame(robot="a", frame_id=-1, image=scene()), "frame_id must be >= 0"),
        (lambda: CameraFrame(robot="a", frame_id=True, image=scene()), "must be an integer"),
        (
            lambda: CameraFrame(robot="a", frame_id=0, image=scene(), camera={"K": object()}),
            "only JSON values",
        ),
        (lambda: JointState(robot="a", frame_id=0, q=[1, 2], dq=[1]), "dq has shape"),
        (lambda: JointState(robot="a", frame_id=0, q=[["x"]]), "must be numeric"),
        (lambda: JointState(robot="a", frame_id=0, q=[[1.0]]), "must be 1-D"),
        (lambda: JointCommand(robot="a", frame_id=0, q_target=[1], gripper="grab"), "one of"),
        (lambda: mask(latency_ms=float("nan")), "latency_ms must be finite"),
        (lambda: mask(infer_ms=-1.0), "infer_ms must be >= 0"),
        (lambda: mask(batch=0), "batch must be >= 1"),
        (lambda: mask(presence=float("nan"), presence_threshold=0.1), "presence must be finite"),
        (lambda: mask(presence=1.5, presence_threshold=0.1), r"probability in \[0, 1\]"),
        (lambda: mask(presence=0.2, presence_threshold=-0.1), r"threshold must be a probability"),
        (lambda: mask(presence=0.2), "travel together"),
        (lambda: mask(presence_threshold=0.2), "travel together"),
        (lambda: mask(presence="0.2", presence_threshold=0.2), "must be a number"),
        (
            lambda: Constraints(
                robot="a", frame_id=0, source_frame_id=0, found=True, error=[1, 2], labels=("a",)
            ),
            "1 labels for 2 error components",
        ),
        (lambda: TaskSpec(robot="a", frame_id=0, task_id="t", prompt="  "), "prompt is empty"),
        (lambda: TaskSpec(robot="a", frame_id=0, task_id="t/1", prompt="x"), "contains '/'"),
        (lambda: TaskStatus(robot="a", frame_id=0, task_id="t", state="done"), "state must be"),
        (
            lambda: TaskStatus(robot="a", frame_id=0, task_id="t", state="queued", history=[1]),
            "must be 2-D",
        ),
        (lambda: SegmentRequest(frame_id=0, image=scene(), prompt=""), "prompt is empty"),
        (lambda: JointState(frame_id=0, q=[1.0]), "robot"),
    ],
)
def test_building_an_off_contract_message_fails_clearly(
    build: Callable[[], Message], match: str
) -> None:
    with pytest.raises((ContractError, TypeError), match=match):
        build()


def test_nan_inside_joint_arrays_is_refused() -> None:
    # D1: a non-finite joint state would be acted on; it is refused when built (and decoded).
    with pytest.raises(ContractError, match="finite"):
        JointState(robot="a", frame_id=0, q=[np.nan, 1.0, np.inf])


def test_frame_counter_is_monotonic_across_threads() -> None:
    counter = FrameCounter(start=5)
    got: list[int] = []
    lock = threading.Lock()

    def take() -> None:
        ids = [counter() for _ in range(500)]
        assert ids == sorted(ids)
        with lock:
            got.extend(ids)

    threads = [threading.Thread(target=take) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(got) == list(range(5, 5 + 2000))


# ------------------------------------------------------------------------------------ keys


def test_robot_keys_are_explicit_and_parse_back() -> None:
    makers = {
        "camera": keys.camera_key,
        "joints": keys.joints_key,
        "command": keys.command_key,
        "mask": keys.mask_key,
        "constraints": keys.constraints_key,
        "task": keys.task_key,
        "status": keys.status_key,
    }
    assert set(makers) == set(keys.TOPICS)
    for topic, make in makers.items():
        key = make("arm-1")
        assert key == f"promptservo/robots/arm-1/{topic}"
        assert keys.parse_robot_key(key) == ("arm-1", topic)
        assert keys.robot_from_key(zenoh.KeyExpr(key)) == "arm-1"
        wildcard = keys.all_robots_key(topic)
        assert wildcard == f"promptservo/robots/*/{topic}"
        assert zenoh.KeyExpr(wildcard).includes(key)
        assert zenoh.KeyExpr(keys.robot_pattern("arm-1")).includes(key)
        assert not zenoh.KeyExpr(keys.robot_pattern("arm-2")).includes(key)
    assert not zenoh.KeyExpr(keys.all_robots_key("camera")).includes(keys.mask_key("arm-1"))


def test_service_keys() -> None:
    assert keys.alive_key("segmenter", "seg-0") == "promptservo/alive/segmenter/seg-0"
    assert keys.parse_alive_key("promptservo/alive/segmenter/seg-0") == ("segmenter", "seg-0")
    assert zenoh.KeyExpr(keys.alive_pattern("segmenter")).includes(keys.alive_key("segmenter", "x"))
    assert not zenoh.KeyExpr(keys.alive_pattern("segmenter")).includes(
        keys.alive_key("composer", "x")
    )
    assert zenoh.KeyExpr(keys.alive_pattern()).includes(keys.alive_key("composer", "x"))
    assert keys.segment_key("seg-0") == "promptservo/segment/seg-0"
    assert keys.parse_segment_key(keys.segment_key("seg-0")) == "seg-0"
    assert zenoh.KeyExpr(keys.segment_pattern()).includes(keys.segment_key("seg-0"))
    assert keys.parse_info_key(keys.info_key("servo", "s1")) == ("servo", "s1")
    assert zenoh.KeyExpr(keys.info_pattern()).includes(keys.info_key("servo", "s1"))


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ("a/b", "contains '/'"),
        ("arm*", "contains '\\*'"),
        ("$arm", "contains '\\$'"),
        ("arm 1", "contains spaces"),
        ("arm\t1", "whitespace"),
        ("arm?", "contains '\\?'"),
        ("", "is empty"),
        ("-arm", "outside the allowed set"),
        ("x" * 65, "longer than 64"),
        ("bras-é", "outside the allowed set"),
    ],
)
def test_invalid_ids_are_refused_clearly(bad: str, match: str) -> None:
    with pytest.raises(ValueError, match=match) as exc:
        keys.camera_key(bad)
    assert "letters, digits" in str(exc.value)
    with pytest.raises(ValueError, match=match):
        keys.alive_key("segmenter", bad)


@pytest.mark.parametrize(
    "key",
    [
        "promptservo/robots/arm-1",
        "promptservo/robots/arm-1/camera/extra",
        "promptservo/robots/arm-1/lidar",
        "promptservo/robots/*/camera",
        "other/robots/arm-1/camera",
    ],
)
def test_non_robot_keys_do_not_parse(key: str) -> None:
    with pytest.raises(ValueError):
        keys.parse_robot_key(key)


def test_other_parsers_refuse_foreign_keys() -> None:
    for parse, key in [
        (keys.parse_alive_key, "promptservo/alive/segmenter"),
        (keys.parse_alive_key, "promptservo/alive/a/b/c"),
        (keys.parse_segment_key, "promptservo/segment/a/b"),
        (keys.parse_segment_key, "promptservo/segment/"),
        (keys.parse_info_key, "promptservo/alive/a/b"),
    ]:
        with pytest.raises(ValueError):
            parse(key)
    with pytest.raises(ValueError, match="unknown robot topic 'lidar'"):
        keys.robot_key("arm-1", "lidar")


# ------------------------------------------------------------------------------------ hashing


def test_rendezvous_spreads_robots_evenly() -> None:
    robots = [f"arm-{i}" for i in range(2000)]
    instances = ["seg-a", "seg-b", "seg-c", "seg-d"]
    counts = Counter(rendezvous_assign(robots, instances).values())
    assert set(counts) == set(instances)
    assert all(400 <= c <= 600 for c in counts.values()), counts  # 500 +- 20 %


def test_rendezvous_moves_only_the_departed_instances_robots() -> None:
    robots = [f"arm-{i}" for i in range(1000)]
    before = rendezvous_assign(robots, ["seg-a", "seg-b", "seg-c"])
    after = rendezvous_assign(robots, ["seg-a", "seg-c"])
    moved = {r for r in robots if before[r] != after[r]}
    assert moved == {r for r in robots if before[r] == "seg-b"}
    assert Counter(after[r] for r in moved).keys() == {"seg-a", "seg-c"}  # spread, not piled
    grown = rendezvous_assign(robots, ["seg-a", "seg-b", "seg-c", "seg-d"])
    assert {grown[r] for r in robots if grown[r] != before[r]} == {"seg-d"}


def test_rendezvous_is_order_independent_and_handles_no_instances() -> None:
    assert rendezvous_owner("arm-1", ["x", "y", "z"]) == rendezvous_owner("arm-1", ["z", "x", "y"])
    assert rendezvous_owner("arm-1", []) is None
    assert rendezvous_owner("arm-1", ["only"]) == "only"


def test_rendezvous_score_is_stable_across_processes() -> None:
    code = (
        "from services.bus.runtime import rendezvous_score as s;"
        "print(s('arm-1', 'seg-a'), s('arm-2', 'seg-b'))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env
    )
    assert out.stdout.split() == [
        str(rendezvous_score("arm-1", "seg-a")),
        str(rendezvous_score("arm-2", "seg-b")),
    ]


# ------------------------------------------------------------------------------------ shutdown


def test_sigterm_and_sigint_set_the_shutdown_flag() -> None:
    import signal

    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}
    wakeup = signal.set_wakeup_fd(-1)
    signal.set_wakeup_fd(wakeup)
    try:
        # no shutdown watchdog in the test process (tests/test_shutdown.py runs it in children)
        flag = install_signal_handlers(deadline_s=None)
        assert not flag.is_set()
        signal.raise_signal(signal.SIGTERM)
        assert flag.is_set() and flag.signal == "SIGTERM"
        with pytest.raises(KeyboardInterrupt):  # a second signal forces the exit
            signal.raise_signal(signal.SIGINT)
        own = install_signal_handlers(ShutdownFlag(), deadline_s=None)
        signal.raise_signal(signal.SIGINT)
        assert own.wait(0) and own.signal == "SIGINT"
    finally:
        faulthandler.cancel_dump_traceback_later()
        signal.set_wakeup_fd(wakeup)
        for s, h in saved.items():
            signal.signal(s, h)


def test_signal_handlers_need_the_main_thread() -> None:
    errors: list[BaseException] = []

    def run() -> None:
        try:
            install_signal_handlers()
        except RuntimeError as exc:
            errors.append(exc)

    t = threading.Thread(target=run)
    t.start()
    t.join()
    assert errors and "main thread" in str(errors[0])


def test_task_status_carries_the_honest_verdict() -> None:
    st = TaskStatus(robot="arm-1", frame_id=1, task_id="t", state="succeeded",
                    grasped="lemon-1", referent="banana-2", correct=False)  # fmt: skip
    back = decode(encode(st), TaskStatus)
    assert (back.grasped, back.referent, back.correct) == ("lemon-1", "banana-2", False)
    with pytest.raises(ContractError, match="true or false"):
        TaskStatus(robot="arm-1", frame_id=1, task_id="t", state="failed", correct="yes")  # type: ignore[arg-type]
    js = JointState(robot="arm-1", frame_id=1, q=[0.0], task_id="t", referent="banana-2")
    assert decode(encode(js), JointState).referent == "banana-2"


def test_service_info_types_joint_limits_and_active_tasks() -> None:
    info = ServiceInfo(service="sim", instance="sim-0",
                       joint_limits={"robot-0": ([-2.0, -2.8, -2.5], [2.0, 2.8, 2.5])},
                       active_tasks={"robot-0": ("t-1", "the yellow banana")})  # fmt: skip
    back = decode(encode(info), ServiceInfo)
    assert back.joint_limits == {"robot-0": ((-2.0, -2.8, -2.5), (2.0, 2.8, 2.5))}
    assert back.active_tasks == {"robot-0": ("t-1", "the yellow banana")}
    for bad in ({"robot-0": ([0.0], [0.0])}, {"robot-0": ([0.0, 1.0], [1.0])},
                {"robot-0": ([float("nan")], [1.0])}, {"a/b": ([0.0], [1.0])}, [1, 2]):  # fmt: skip
        with pytest.raises(ContractError):
            ServiceInfo(service="sim", instance="sim-0", joint_limits=bad)  # type: ignore[arg-type]
    with pytest.raises(ContractError):
        ServiceInfo(service="segmenter", instance="s", active_tasks={"r": ("bad id!", "x")})
