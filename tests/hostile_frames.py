"""Hostile bus payloads, shared by the decoder's property tests and the stack fuzz test.

Each builder returns raw bytes as a hostile producer would publish them: framed with a valid
prefix and CRC where that matters (so the payload reaches the JSON and array checks instead of
stopping at the checksum), or plain garbage.
"""

from __future__ import annotations

import json
import struct
import zlib
from typing import Any

import numpy as np

from services.bus.messages import (
    MAGIC,
    CameraFrame,
    Constraints,
    JointCommand,
    JointState,
    MaskFrame,
    Message,
    TaskSpec,
    TaskStatus,
    encode,
)

PREFIX = struct.Struct(">3sBII")


def frame(header: bytes | str | dict[str, Any], *blobs: bytes, framing: int = 1) -> bytes:
    """A payload with a correct prefix and CRC around ``header`` (JSON text or a dict)."""
    if isinstance(header, dict):
        header = json.dumps(header, separators=(",", ":"))
    raw = header.encode() if isinstance(header, str) else header
    crc = zlib.crc32(raw)
    for blob in blobs:
        crc = zlib.crc32(blob, crc)
    return b"".join([PREFIX.pack(MAGIC, framing, len(raw), crc), raw, *blobs])


def split(payload: bytes) -> tuple[dict[str, Any], bytes]:
    """``(header, blobs)`` of a valid payload."""
    _, _, hlen, _ = PREFIX.unpack_from(payload)
    return json.loads(payload[PREFIX.size : PREFIX.size + hlen]), payload[PREFIX.size + hlen :]


def sample_messages(robot: str = "robot-0") -> list[Message]:
    """One valid message of each robot-scoped type."""
    img = np.zeros((8, 8, 3), np.uint8)
    img[2:5, 3:6] = (200, 30, 40)
    prob = np.zeros((8, 8), np.uint8)
    prob[2:5, 3:6] = 255
    return [
        CameraFrame(robot=robot, frame_id=1, image=img, encoding="png"),
        JointState(robot=robot, frame_id=1, q=np.zeros(3), dq=np.zeros(3), ee_pose=np.zeros(3)),
        MaskFrame(
            robot=robot,
            frame_id=1,
            source_frame_id=1,
            source_stamp_ns=1,
            prob=prob,
            prompt="the red block",
            segmenter="seg-0",
            latency_ms=1.0,
        ),
        Constraints(
            robot=robot,
            frame_id=1,
            source_frame_id=1,
            found=True,
            error=np.ones(2),
            raw=np.ones(2),
            labels=("x", "y"),
        ),
        JointCommand(robot=robot, frame_id=1, q_target=np.zeros(3)),
        TaskSpec(robot=robot, frame_id=1, task_id="fuzz-task", prompt="the red block"),
        TaskStatus(robot=robot, frame_id=1, task_id="fuzz-task", state="queued"),
    ]


def deep_json(depth: int) -> str:
    return "[" * depth + "]" * depth


def hostile_payloads(valid: bytes) -> dict[str, bytes]:
    """Named hostile variants of one valid payload (its type and robot kept where it matters)."""
    header, blobs = split(valid)
    kind = header["type"]
    fields = header["fields"]
    out: dict[str, bytes] = {
        "empty": b"",
        "garbage": bytes(range(256)) * 4,
        "magic-only": MAGIC,
        "truncated-prefix": valid[:7],
        "truncated-header": valid[: PREFIX.size + 5],
        "truncated-blob": valid[:-3] if blobs else valid[:-1],
        "bad-crc": valid[:-1] + bytes([valid[-1] ^ 0xFF]),
        "framing-v9": frame(split(valid)[0], blobs, framing=9),
        "header-not-json": frame(b"{not json" + b"\xff\xfe"),
        "header-not-object": frame("[1,2,3]"),
        "header-huge-claim": PREFIX.pack(MAGIC, 1, 0xFFFFFFFF, 0) + b"{}",
        "deep-json-header": frame(deep_json(100_000)),
        "deep-json-field": frame(
            json.dumps({**header, "fields": {**fields, "robot": "__DEEP__"}}).replace(
                '"__DEEP__"', deep_json(40)
            ),
            blobs,
        ),
        "huge-int": frame(
            json.dumps({**header, "fields": {**fields, "frame_id": 0}}).replace(
                '"frame_id": 0', '"frame_id": ' + "9" * 50_000
            ),
            blobs,
        ),
        "int-over-int64": frame({**header, "fields": {**fields, "frame_id": 2**70}}, blobs),
        "nan-literal": frame(
            json.dumps({**header, "fields": {**fields, "frame_id": 0}}).replace(
                '"frame_id": 0', '"frame_id": NaN'
            ),
            blobs,
        ),
        "float-overflow": frame(
            json.dumps({**header, "fields": {**fields, "stamp_ns": 0}}).replace(
                '"stamp_ns": 0', '"stamp_ns": 1e999'
            ),
            blobs,
        ),
        "lone-surrogate": frame(
            json.dumps({**header, "fields": {**fields, "robot": "\ud800"}}), blobs
        ),
        "wrong-version": frame({**header, "version": 99}, blobs),
        "version-not-int": frame({**header, "version": [1]}, blobs),
        "wrong-type": frame({**header, "type": "bogus"}, blobs),
        "type-not-str": frame({**header, "type": {"a": 1}}, blobs),
        "fields-wrong-types": frame({**header, "fields": {k: [[{}]] for k in fields}}, blobs),
        "arrays-not-list": frame({**header, "arrays": {"x": 1}}, blobs),
        "array-entry-junk": frame({**header, "arrays": [1, "x", None]}, blobs),
    }
    if header["arrays"]:
        entry = header["arrays"][0]
        bad_entries = {
            "array-shape-33d": {**entry, "shape": [1] * 33},
            "array-shape-huge": {**entry, "shape": [2**62, 2**62]},
            "array-shape-negative": {**entry, "shape": [-1]},
            "array-dtype-object": {**entry, "dtype": "|O"},
            "array-dtype-struct": {**entry, "dtype": {"names": ["a"], "formats": ["<f8"]}},
            "array-dtype-long": {**entry, "dtype": "(100000000000,)f8"},
            "array-codec-bogus": {**entry, "codec": "zip"},
            "array-nbytes-huge": {**entry, "nbytes": 2**40},
        }
        for name, bad in bad_entries.items():
            out[name] = frame({**header, "arrays": [bad, *header["arrays"][1:]]}, blobs)
    nan_arrays = {
        "joints": ("q", 3),
        "command": ("q_target", 3),
        "constraints": ("error", 2),
    }
    if kind in nan_arrays:
        name, n = nan_arrays[kind]
        arrays = [e for e in header["arrays"] if e["name"] != name]
        rest = b"".join(
            blobs[_offset(header, e) : _offset(header, e) + e["nbytes"]] for e in arrays
        )
        for label, value in (("nan", np.nan), ("inf", np.inf)):
            blob = np.full(n, value, "<f8").tobytes()
            entry = {"name": name, "codec": "raw", "dtype": "<f8", "shape": [n], "nbytes": n * 8}
            out[f"{label}-array"] = frame({**header, "arrays": [entry, *arrays]}, blob, rest)
    if kind == "camera":
        # A 200 x 100,000 px PNG claimed by a 1 kB blob: refused before it is inflated.
        png = bytes.fromhex("89504e470d0a1a0a0000000d49484452") + struct.pack(">II", 100_000, 200)
        entry = {"name": "image", "codec": "png", "dtype": "|u1", "shape": [200, 100_000, 3]}
        out["png-bomb-claim"] = frame(
            {**header, "arrays": [{**entry, "nbytes": len(png) + 1000}]}, png + bytes(1000)
        )
    return out


def _offset(header: dict[str, Any], entry: dict[str, Any]) -> int:
    off = 0
    for e in header["arrays"]:
        if e is entry:
            return off
        off += e["nbytes"]
    raise KeyError(entry["name"])


def all_hostile(robot: str = "robot-0") -> dict[str, dict[str, bytes]]:
    """``TYPE -> {variant: payload}`` for every robot-scoped message type."""
    return {m.TYPE: hostile_payloads(encode(m)) for m in sample_messages(robot)}
