"""The wire codec: compact binary framing of messages, and their array blobs.

Payloads never use pickle: a consumer must be able to refuse what it does not understand, and
nothing received from the network may execute code.

Framing (all integers big-endian)::

    offset 0   3 bytes  magic b"PSB"
    offset 3   1 byte   framing version (1)
    offset 4   4 bytes  header length H
    offset 8   4 bytes  CRC-32 of everything after offset 12
    offset 12  H bytes  UTF-8 JSON header {"type", "version", "fields", "arrays"}
    then       blobs    one per entry of header["arrays"], in that order

Scalar fields travel in the JSON header; every ndarray field is a blob declared with its dtype,
shape and codec: ``raw`` (C-order bytes, little-endian) or ``png`` (lossless, via
``cv2.imencode``; uint8 images only, RGB order on the wire as in memory). :func:`decode` refuses a
payload whose framing, checksum, type or version is not the one expected, with a
:class:`ContractError` that says what was received, what was expected, and what to do.

Pure: numpy and the standard library; OpenCV is imported only when a PNG is encoded or decoded.
The message classes register themselves in ``MESSAGE_TYPES`` when :mod:`services.bus.messages`
is imported (importing any ``services.bus`` module does that).
"""

from __future__ import annotations

import dataclasses
import json
import math
import struct
import zlib
from typing import Any, Final

import numpy as np

from services.bus.contract import (
    _U1,
    MESSAGE_TYPES,
    ArraySpec,
    ContractError,
    M,
    Message,
    _check_array,
    _json_default,
)

__all__ = [
    "FRAMING_VERSION",
    "MAGIC",
    "PNG_COMPRESSION",
    "decode",
    "decode_png",
    "encode",
    "encode_png",
    "peek",
]

MAGIC: Final = b"PSB"
FRAMING_VERSION: Final = 1
_PREFIX: Final = struct.Struct(">3sBII")
PNG_COMPRESSION: Final = 1
"""zlib level for PNG blobs, with the RLE strategy: measured on 224x224 images, that is faster
than OpenCV's default (level 1, default strategy) and 20 % smaller on rendered scenes, and as
small on probability maps; higher levels cost several times more for a few percent."""


def _cv2() -> Any:
    try:
        import cv2
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError(
            "PNG blobs need OpenCV: pip install opencv-python-headless (or send raw encoding)"
        ) from exc
    return cv2


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG of a uint8 HxW or HxWx3 (RGB) image; what the gateway can serve as is."""
    img = _check_array("encode_png", "image", ArraySpec(_U1, (2, 3), image=True), image)
    assert img is not None
    cv2 = _cv2()
    bgr = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [
        cv2.IMWRITE_PNG_COMPRESSION,
        PNG_COMPRESSION,
        cv2.IMWRITE_PNG_STRATEGY,
        cv2.IMWRITE_PNG_STRATEGY_RLE,
    ]
    ok, buf = cv2.imencode(".png", bgr, params)
    if not ok:  # pragma: no cover - OpenCV does not fail on valid uint8 images
        raise ContractError(f"OpenCV could not PNG-encode an image of shape {img.shape}")
    return buf.tobytes()


def decode_png(data: bytes | bytearray | memoryview) -> np.ndarray:
    """PNG bytes -> uint8 HxW (gray) or HxWx3 (RGB); ``ContractError`` if they are not a PNG."""
    cv2 = _cv2()
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ContractError(f"{len(data)} bytes are not a decodable PNG image")
    if img.dtype != np.uint8:
        raise ContractError(f"PNG holds {img.dtype} pixels; only 8-bit images are accepted")
    if img.ndim == 3 and img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    elif img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


# ------------------------------------------------------------------------------------ framing


def encode(msg: Message) -> bytes:
    """Serialise a message to its framed bytes."""
    cls = type(msg)
    if not isinstance(msg, Message) or MESSAGE_TYPES.get(cls.TYPE) is not cls:
        raise ContractError(f"cannot encode {type(msg).__name__}: not a registered bus message")
    codec = getattr(msg, "encoding", "raw")
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(msg):
        if f.name not in cls.ARRAYS:
            fields[f.name] = getattr(msg, f.name)
    arrays: list[dict[str, Any]] = []
    blobs: list[bytes | memoryview] = []
    for name, spec in cls.ARRAYS.items():
        arr = getattr(msg, name)
        if arr is None:
            continue
        use_png = spec.image and codec == "png"
        blob = encode_png(arr) if use_png else memoryview(arr.reshape(-1).view(np.uint8))
        arrays.append(
            {
                "name": name,
                "codec": "png" if use_png else "raw",
                "dtype": arr.dtype.str,
                "shape": list(arr.shape),
                "nbytes": len(blob),
            }
        )
        blobs.append(blob)
    try:
        header = json.dumps(
            {"type": cls.TYPE, "version": cls.VERSION, "fields": fields, "arrays": arrays},
            separators=(",", ":"),
            allow_nan=False,
            default=_json_default,
        ).encode()
    except (TypeError, ValueError) as exc:
        raise ContractError(f"cannot encode {msg.schema}: a field is not JSON: {exc}") from None
    crc = zlib.crc32(header)
    for blob in blobs:
        crc = zlib.crc32(blob, crc)
    return b"".join([_PREFIX.pack(MAGIC, FRAMING_VERSION, len(header), crc), header, *blobs])


def _as_buffer(payload: Any) -> bytes | bytearray | memoryview:
    if isinstance(payload, bytes | bytearray | memoryview):
        return payload
    to_bytes = getattr(payload, "to_bytes", None)  # zenoh.ZBytes, without importing zenoh
    if callable(to_bytes):
        return to_bytes()
    raise ContractError(f"cannot decode a {type(payload).__name__}; pass bytes or zenoh.ZBytes")


def _read_header(buf: bytes | bytearray | memoryview) -> tuple[dict[str, Any], int]:
    n = len(buf)
    if n < _PREFIX.size:
        raise ContractError(
            f"payload is {n} bytes, shorter than the {_PREFIX.size}-byte frame prefix: truncated, "
            "or not a promptservo bus message"
        )
    magic, framing, hlen, crc = _PREFIX.unpack_from(buf)
    if magic != MAGIC:
        raise ContractError(
            f"payload starts with {bytes(buf[:4])!r}, not the promptservo magic {MAGIC!r}: "
            "something that does not speak the promptservo bus contract publishes on this key"
        )
    if framing != FRAMING_VERSION:
        raise ContractError(
            f"payload uses framing v{framing}, this build reads framing v{FRAMING_VERSION}: "
            "upgrade the producer or the consumer so both use the same promptservo version"
        )
    if _PREFIX.size + hlen > n:
        raise ContractError(
            f"payload is truncated: header claims {hlen} bytes but only {n - _PREFIX.size} follow"
        )
    if zlib.crc32(memoryview(buf)[_PREFIX.size :]) != crc:
        raise ContractError(f"payload is corrupted: CRC-32 mismatch over its {n} bytes")
    try:
        header = json.loads(bytes(buf[_PREFIX.size : _PREFIX.size + hlen]))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ContractError(f"payload header is not valid JSON: {exc}") from None
    if not isinstance(header, dict) or not {"type", "version", "fields", "arrays"} <= set(header):
        raise ContractError("payload header lacks type/version/fields/arrays")
    return header, _PREFIX.size + hlen


def peek(payload: Any) -> tuple[str, int]:
    """``(type, version)`` of a framed payload, without decoding its fields."""
    header, _ = _read_header(_as_buffer(payload))
    return str(header["type"]), int(header["version"])


def _speaks(cls: type[Message]) -> str:
    return f"{cls.TYPE} v{cls.VERSION} ({cls.__name__})"


def decode(payload: Any, expected_type: type[M] | None = None) -> M:
    """Parse framed bytes (or a ``zenoh.ZBytes``) into a message; refuse anything off-contract.

    With ``expected_type``, a message of another type is refused too: a consumer subscribed to
    camera keys must not act on a mask that was published there by mistake.
    """
    buf = _as_buffer(payload)
    header, offset = _read_header(buf)
    kind, version = header["type"], header["version"]
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if expected_type is not None and cls is not expected_type:
        raise ContractError(
            f"expected {_speaks(expected_type)} but received {kind} v{version}: check that the "
            f"producer publishes {expected_type.__name__} on this key (and nothing else does)"
        )
    if cls is None:
        raise ContractError(
            f"received unknown message type {kind!r} v{version}; this build speaks "
            f"{', '.join(sorted(MESSAGE_TYPES))}: upgrade the consumer, or fix the producer"
        )
    if version != cls.VERSION:
        newer = "producer" if isinstance(version, int) and version > cls.VERSION else "consumer"
        raise ContractError(
            f"received {kind} v{version} but this consumer speaks {kind} v{cls.VERSION}; the "
            f"{newer} is newer: upgrade the producer or consumer so both speak the same {kind} "
            "version"
        )
    values: dict[str, Any] = dict(header["fields"]) if isinstance(header["fields"], dict) else {}
    arrays = header["arrays"] if isinstance(header["arrays"], list) else []
    for entry in arrays:
        name, arr, offset = _read_array(cls, entry, buf, offset)
        values[name] = arr
    if offset != len(buf):
        raise ContractError(f"payload has {len(buf) - offset} unexpected bytes after its arrays")
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ContractError(
            f"{kind} v{version} payload has fields {unknown} that {_speaks(cls)} does not define: "
            "producer and consumer disagree on the schema without a version bump"
        )
    missing = [
        f.name
        for f in dataclasses.fields(cls)
        if f.name not in values
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ContractError(f"{kind} v{version} payload lacks required fields {missing}")
    try:
        return cls(**values)  # type: ignore[return-value]
    except ContractError as exc:
        raise ContractError(f"received {kind} v{version} with invalid content: {exc}") from None
    except (TypeError, ValueError) as exc:
        raise ContractError(f"received {kind} v{version} that does not fit: {exc}") from None


def _read_array(
    cls: type[Message], entry: Any, buf: bytes | bytearray | memoryview, offset: int
) -> tuple[str, np.ndarray, int]:
    try:
        name, codec, dtype = str(entry["name"]), str(entry["codec"]), np.dtype(entry["dtype"])
        shape = tuple(int(s) for s in entry["shape"])
        nbytes = int(entry["nbytes"])
    except (KeyError, TypeError, ValueError) as exc:
        raise ContractError(f"malformed array entry {entry!r} in {cls.TYPE}: {exc}") from None
    spec = cls.ARRAYS.get(name)
    if spec is None:
        raise ContractError(f"{cls.TYPE} v{cls.VERSION} has no array field {name!r}")
    if dtype != spec.dtype:
        raise ContractError(f"{cls.TYPE}.{name} arrived as {dtype.str}, expected {spec.dtype.str}")
    if nbytes < 0 or offset + nbytes > len(buf) or any(s < 0 for s in shape):
        raise ContractError(f"{cls.TYPE}.{name} declares {nbytes} bytes beyond the payload end")
    blob = memoryview(buf)[offset : offset + nbytes]
    if codec == "raw":
        if math.prod(shape) * dtype.itemsize != nbytes:
            raise ContractError(
                f"{cls.TYPE}.{name}: shape {list(shape)} of {dtype.str} needs "
                f"{math.prod(shape) * dtype.itemsize} bytes, the blob has {nbytes}"
            )
        arr = np.frombuffer(blob, dtype=dtype).reshape(shape).copy()
    elif codec == "png" and spec.image:
        arr = decode_png(blob)
        if arr.shape != shape:
            raise ContractError(
                f"{cls.TYPE}.{name}: PNG decodes to {arr.shape}, header declares {shape}"
            )
    else:
        raise ContractError(f"{cls.TYPE}.{name} uses codec {codec!r}; expected raw or png")
    return name, arr, offset + nbytes
