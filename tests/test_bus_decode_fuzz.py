"""D1: any byte string decodes to a message or to ContractError, and nothing else.

Property-based (hypothesis) over random bytes, mutated valid frames (re-framed with a correct
CRC so the mutation reaches the JSON and array checks), random JSON headers, deep nesting, huge
integers, non-finite numbers and arrays, and wrong versions and types.
"""

from __future__ import annotations

import contextlib
import json
import os
from typing import Any

import numpy as np
import pytest
from hostile_frames import all_hostile, deep_json, frame, sample_messages, split
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from services.bus import codec
from services.bus.messages import (
    MESSAGE_TYPES,
    Constraints,
    ContractError,
    JointCommand,
    JointState,
    Message,
    TaskStatus,
    decode,
    encode,
    peek,
)

VALID = [encode(m) for m in sample_messages()]
TYPES: list[type[Message] | None] = [None, *MESSAGE_TYPES.values()]
FUZZ = settings(
    max_examples=int(os.environ.get("PROMPTSERVO_FUZZ_EXAMPLES", "300")),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
"""300 examples per property in CI; docs/reliability.md has a run with many more."""


def decodes_or_refuses(payload: Any, expected: type[Message] | None = None) -> Message | None:
    """The property: a Message, or ContractError; any other exception fails the test."""
    try:
        msg = decode(payload, expected)
    except ContractError as exc:
        # decode's last-resort wrapper turns any stray exception into ContractError; the
        # explicit checks must have caught it first, with a message that says what was wrong.
        assert "could not be decoded" not in str(exc), exc
        return None
    assert isinstance(msg, Message)
    encode(msg)  # what was accepted is a valid message again
    return msg


json_values = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**80), max_value=2**80)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=4)
    ),
    max_leaves=20,
)


@FUZZ
@given(st.binary(max_size=512), st.sampled_from(TYPES))
def test_random_bytes(data: bytes, expected: type[Message] | None) -> None:
    decodes_or_refuses(data, expected)
    with contextlib.suppress(ContractError):
        peek(data)


@FUZZ
@given(st.sampled_from(VALID), st.data())
def test_mutated_frames(valid: bytes, data: st.DataObject) -> None:
    buf = bytearray(valid)
    for _ in range(data.draw(st.integers(1, 4))):
        op = data.draw(st.sampled_from(["flip", "cut", "insert"]))
        i = data.draw(st.integers(0, max(len(buf) - 1, 0)))
        if op == "flip" and buf:
            buf[i] ^= data.draw(st.integers(1, 255))
        elif op == "cut":
            del buf[i : i + data.draw(st.integers(1, 16))]
        else:
            buf[i:i] = data.draw(st.binary(min_size=1, max_size=16))
    decodes_or_refuses(bytes(buf))
    # The same mutation of the header text, re-framed with a valid CRC.
    header, blobs = split(valid)
    text = bytearray(json.dumps(header).encode())
    j = data.draw(st.integers(0, len(text) - 1))
    text[j : j + data.draw(st.integers(0, 4))] = data.draw(st.binary(max_size=6))
    decodes_or_refuses(frame(bytes(text), blobs))


@FUZZ
@given(st.sampled_from(VALID), st.data(), json_values)
def test_random_json_in_header(valid: bytes, data: st.DataObject, value: Any) -> None:
    header, blobs = split(valid)
    where = data.draw(st.sampled_from(["field", "new-field", "array-entry", "top", "header"]))
    if where == "field":
        header["fields"][data.draw(st.sampled_from(sorted(header["fields"])))] = value
    elif where == "new-field":
        header["fields"]["extra"] = value
    elif where == "array-entry" and header["arrays"]:
        entry = header["arrays"][0]
        entry[data.draw(st.sampled_from(sorted(entry)))] = value
    elif where == "top":
        header[data.draw(st.sampled_from(["type", "version", "fields", "arrays"]))] = value
    else:
        header = value
    try:
        text = json.dumps(header)  # NaN/Infinity become bare literals, as a hostile peer sends
    except (ValueError, TypeError):
        return
    decodes_or_refuses(frame(text, blobs))


@pytest.mark.parametrize("depth", [33, 1_000, 100_000, 500_000])
def test_deep_json_refused(depth: int) -> None:
    with pytest.raises(ContractError, match="nest"):
        decode(frame(deep_json(depth)))


def test_depth_limit_allows_real_headers() -> None:
    header, blobs = split(VALID[5])  # the TaskSpec
    header["fields"]["options"] = {"a": json.loads(deep_json(codec.MAX_JSON_DEPTH - 4))}
    assert decode(frame(header, blobs)).options["a"] == json.loads(deep_json(28))


@pytest.mark.parametrize("digits", [21, 4_301, 100_000])
def test_huge_integers_refused(digits: int) -> None:
    header, blobs = split(VALID[0])
    text = json.dumps(header).replace('"frame_id": 1', '"frame_id": ' + "7" * digits)
    with pytest.raises(ContractError, match="integer"):
        decode(frame(text, blobs))


def test_int64_extremes_still_accepted() -> None:
    msg = sample_messages()[4].replace(frame_id=2**63 - 1, stamp_ns=2**63 - 1)
    assert decode(encode(msg)).frame_id == 2**63 - 1


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999", "-1e400"])
def test_non_finite_numbers_in_header_refused(literal: str) -> None:
    header, blobs = split(VALID[2])  # the MaskFrame: latency_ms is a float field
    text = json.dumps(header).replace('"latency_ms": 1.0', f'"latency_ms": {literal}')
    assert literal in text
    with pytest.raises(ContractError):
        decode(frame(text, blobs))


def test_oversized_header_refused_before_parsing() -> None:
    big = frame("[" + "0," * (codec.MAX_HEADER_BYTES // 2) + "0]")
    with pytest.raises(ContractError, match="more than"):
        decode(big)


@pytest.mark.parametrize(
    ("cls", "field", "kwargs"),
    [
        (JointCommand, "q_target", {}),
        (JointState, "q", {}),
        (JointState, "dq", {"q": np.zeros(3)}),
        (JointState, "ee_pose", {"q": np.zeros(3)}),
        (Constraints, "error", {"source_frame_id": 0, "found": True}),
        (Constraints, "raw", {"source_frame_id": 0, "found": True, "error": np.zeros(3)}),
        (TaskStatus, "error", {"task_id": "t", "state": "servoing"}),
        (TaskStatus, "history", {"task_id": "t", "state": "servoing"}),
    ],
)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_arrays_refused(
    cls: type[Message], field: str, kwargs: dict[str, Any], bad: float
) -> None:
    value = np.full((1, 2) if field == "history" else 3, bad)
    with pytest.raises(ContractError, match="finite"):
        cls(robot="r", frame_id=0, **kwargs, **{field: value})


def test_every_hostile_variant_refused() -> None:
    """The payloads the stack fuzz test publishes: each one is refused, by the right type too."""
    for kind, variants in all_hostile().items():
        for name, payload in variants.items():
            for expected in (None, MESSAGE_TYPES[kind]):
                with pytest.raises(ContractError) as refused:
                    decode(payload, expected)
                    pytest.fail(f"{kind}/{name} was accepted")
                assert "could not be decoded" not in str(refused.value), (kind, name)
