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
import reprlib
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
    "MAX_HEADER_BYTES",
    "MAX_IMAGE_PIXELS",
    "MAX_INT_DIGITS",
    "MAX_JSON_DEPTH",
    "PNG_COMPRESSION",
    "decode",
    "decode_png",
    "encode",
    "encode_png",
    "peek",
    "png_size",
]

MAGIC: Final = b"PSB"
FRAMING_VERSION: Final = 1
_PREFIX: Final = struct.Struct(">3sBII")
MAX_HEADER_BYTES: Final = 1 << 20
"""Largest JSON header accepted (1 MiB): real headers are a few hundred bytes to a few KiB."""
MAX_JSON_DEPTH: Final = 32
"""Deepest nesting accepted in a header (real ones nest 4 deep: header, fields, options, list)."""
MAX_INT_DIGITS: Final = 20
"""Longest integer literal accepted: 20 characters hold every int64 and uint64, and refusing
longer ones keeps Python's 4,300-digit int limit (a ``ValueError``) and its quadratic
conversion cost out of reach."""
MAX_FLOAT_CHARS: Final = 64
"""Longest float literal accepted (a float64 needs at most 24)."""
MAX_IMAGE_PIXELS: Final = 1 << 24
"""Largest image a PNG blob may declare (16.8 Mpx, e.g. 4096 x 4096), checked before inflating
it, so a small compressed blob cannot claim gigabytes."""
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


_PNG_SIGNATURE: Final = b"\x89PNG\r\n\x1a\n"
_PNG_IHDR: Final = struct.Struct(">I4sII")


def png_size(data: bytes | bytearray | memoryview) -> tuple[int, int]:
    """``(height, width)`` from a PNG's IHDR chunk, read without inflating anything."""
    head = bytes(data[: len(_PNG_SIGNATURE) + _PNG_IHDR.size])
    if len(head) < len(_PNG_SIGNATURE) + _PNG_IHDR.size or not head.startswith(_PNG_SIGNATURE):
        raise ContractError(f"{len(data)} bytes are not a decodable PNG image (no signature, IHDR)")
    _, chunk, width, height = _PNG_IHDR.unpack_from(head, len(_PNG_SIGNATURE))
    if chunk != b"IHDR":
        raise ContractError("PNG image does not start with its IHDR chunk")
    return height, width


def decode_png(data: bytes | bytearray | memoryview) -> np.ndarray:
    """PNG bytes -> uint8 HxW (gray) or HxWx3 (RGB); ``ContractError`` if they are not a PNG.

    The size the PNG declares is checked against :data:`MAX_IMAGE_PIXELS` before it is inflated.
    """
    height, width = png_size(data)
    if height * width > MAX_IMAGE_PIXELS:
        raise ContractError(
            f"PNG image declares {height}x{width} pixels, more than the {MAX_IMAGE_PIXELS} accepted"
        )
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
    if hlen > MAX_HEADER_BYTES:
        raise ContractError(
            f"payload header claims {hlen} bytes, more than the {MAX_HEADER_BYTES} accepted"
        )
    if _PREFIX.size + hlen > n:
        raise ContractError(
            f"payload is truncated: header claims {hlen} bytes but only {n - _PREFIX.size} follow"
        )
    if zlib.crc32(memoryview(buf)[_PREFIX.size :]) != crc:
        raise ContractError(f"payload is corrupted: CRC-32 mismatch over its {n} bytes")
    header = _parse_json(bytes(buf[_PREFIX.size : _PREFIX.size + hlen]))
    if not isinstance(header, dict) or not {"type", "version", "fields", "arrays"} <= set(header):
        raise ContractError("payload header lacks type/version/fields/arrays")
    return header, _PREFIX.size + hlen


def _parse_int(text: str) -> int:
    if len(text.lstrip("-")) > MAX_INT_DIGITS:
        raise ContractError(
            f"payload header holds a {len(text)}-character integer; at most {MAX_INT_DIGITS} "
            "digits are accepted"
        )
    return int(text)


def _parse_float(text: str) -> float:
    if len(text) > MAX_FLOAT_CHARS:
        raise ContractError(
            f"payload header holds a {len(text)}-character number; at most {MAX_FLOAT_CHARS} "
            "characters are accepted"
        )
    value = float(text)
    if not math.isfinite(value):
        raise ContractError(f"payload header holds {text!r}, which overflows a float64")
    return value


def _parse_constant(text: str) -> Any:
    raise ContractError(f"payload header holds {text}: JSON has no non-finite numbers")


def _parse_json(raw: bytes) -> Any:
    """Strict JSON: UTF-8, finite short numbers, bounded depth, no lone surrogates."""
    try:
        value = json.loads(
            raw.decode("utf-8"),
            parse_int=_parse_int,
            parse_float=_parse_float,
            parse_constant=_parse_constant,
        )
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ContractError(f"payload header is not valid JSON: {exc}") from None
    except RecursionError:
        raise ContractError("payload header nests too deeply to parse") from None
    _check_json_tree(value)
    return value


def _check_json_tree(value: Any) -> None:
    """Refuse nesting beyond :data:`MAX_JSON_DEPTH` and strings that are not valid Unicode.

    Iterative, so a deep tree costs no recursion here; JSON escapes can smuggle lone surrogates
    (``"\\ud800"``) that later fail in every ``str.encode``.
    """
    stack: list[tuple[Any, int]] = [(value, 1)]
    while stack:
        node, depth = stack.pop()
        if isinstance(node, str):
            _check_text(node)
        elif isinstance(node, dict | list):
            if depth > MAX_JSON_DEPTH:
                raise ContractError(
                    f"payload header nests deeper than the {MAX_JSON_DEPTH} levels accepted"
                )
            if isinstance(node, dict):
                for key, item in node.items():
                    _check_text(key)
                    stack.append((item, depth + 1))
            else:
                stack.extend((item, depth + 1) for item in node)


def _check_text(text: str) -> None:
    try:
        text.encode("utf-8")
    except UnicodeEncodeError:
        raise ContractError(
            f"payload header holds a string with a lone surrogate: {_brief(text)}"
        ) from None


_REPR: Final = reprlib.Repr()
_REPR.maxstring = 80
_REPR.maxother = 80


def _brief(value: Any) -> str:
    """A repr short enough for a log line, whatever a hostile producer sent."""
    return _REPR.repr(value)


def peek(payload: Any) -> tuple[str, int]:
    """``(type, version)`` of a framed payload, without decoding its fields."""
    try:
        header, _ = _read_header(_as_buffer(payload))
        kind, version = header["type"], header["version"]
    except ContractError:
        raise
    except Exception as exc:
        raise ContractError(f"payload could not be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(kind, str) or isinstance(version, bool) or not isinstance(version, int):
        raise ContractError(f"payload header has type {_brief(kind)} and version {_brief(version)}")
    return kind, version


def _speaks(cls: type[Message]) -> str:
    return f"{cls.TYPE} v{cls.VERSION} ({cls.__name__})"


def decode(payload: Any, expected_type: type[M] | None = None) -> M:
    """Parse framed bytes (or a ``zenoh.ZBytes``) into a message; refuse anything off-contract.

    With ``expected_type``, a message of another type is refused too: a consumer subscribed to
    camera keys must not act on a mask that was published there by mistake.
    """
    try:
        return _decode(payload, expected_type)
    except ContractError:
        raise
    except Exception as exc:
        # The checks above and in the message classes are meant to catch everything; this is
        # the guarantee behind them: no byte string raises anything but ContractError.
        raise ContractError(
            f"payload could not be decoded ({type(exc).__name__}: {_brief(str(exc))})"
        ) from None


def _decode(payload: Any, expected_type: type[M] | None) -> M:
    buf = _as_buffer(payload)
    header, offset = _read_header(buf)
    kind, version = header["type"], header["version"]
    if not isinstance(kind, str) or isinstance(version, bool) or not isinstance(version, int):
        raise ContractError(f"payload header has type {_brief(kind)} and version {_brief(version)}")
    cls = MESSAGE_TYPES.get(kind) if isinstance(kind, str) else None
    if expected_type is not None and cls is not expected_type:
        raise ContractError(
            f"expected {_speaks(expected_type)} but received {kind[:80]} v{version}: check "
            f"that the producer publishes {expected_type.__name__} on this key"
            " (and nothing else does)"
        )
    if cls is None:
        raise ContractError(
            f"received unknown message type {kind[:80]!r} v{version}; this build speaks "
            f"{', '.join(sorted(MESSAGE_TYPES))}: upgrade the consumer, or fix the producer"
        )
    if version != cls.VERSION:
        newer = "producer" if isinstance(version, int) and version > cls.VERSION else "consumer"
        raise ContractError(
            f"received {kind} v{version} but this consumer speaks {kind} v{cls.VERSION}; the "
            f"{newer} is newer: upgrade the producer or consumer so both speak the same {kind} "
            "version"
        )
    if not isinstance(header["fields"], dict) or not isinstance(header["arrays"], list):
        raise ContractError(f"{kind} v{version} header needs a fields object and an arrays list")
    values: dict[str, Any] = dict(header["fields"])
    arrays = header["arrays"]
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
        name, codec, dtype_str = entry["name"], entry["codec"], entry["dtype"]
        shape, nbytes = entry["shape"], entry["nbytes"]
        if not (isinstance(name, str) and isinstance(codec, str) and isinstance(dtype_str, str)):
            raise TypeError("name, codec and dtype must be strings")
        if len(dtype_str) > 8:
            raise ValueError(f"dtype {_brief(dtype_str)} is not a plain numeric dtype")
        if not isinstance(shape, list) or len(shape) > 4:
            raise TypeError("shape must be a list of at most 4 sizes")
        if not all(type(v) is int for v in [*shape, nbytes]):
            raise TypeError("shape and nbytes must be integers")
        dtype = np.dtype(dtype_str)
        shape = tuple(shape)
    except (KeyError, TypeError, ValueError) as exc:
        raise ContractError(f"malformed array entry {_brief(entry)} in {cls.TYPE}: {exc}") from None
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
        if png_size(blob) != shape[:2]:
            raise ContractError(
                f"{cls.TYPE}.{name}: PNG decodes to {png_size(blob)}, header declares {shape}"
            )
        arr = decode_png(blob)
        if arr.shape != shape:
            raise ContractError(
                f"{cls.TYPE}.{name}: PNG decodes to {arr.shape}, header declares {shape}"
            )
    else:
        raise ContractError(f"{cls.TYPE}.{name} uses codec {codec!r}; expected raw or png")
    return name, arr, offset + nbytes
