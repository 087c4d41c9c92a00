"""The bus room: the wire contract and Zenoh plumbing every service shares.

``keys`` (key expressions) and ``messages`` (typed messages, ``encode``/``decode``) are pure and
imported here; ``session`` (opening Zenoh from flags/env) and ``runtime`` (subscribers,
liveliness, rendezvous hashing, shutdown, router) need Zenoh and are imported by name.
"""

from __future__ import annotations

from services.bus import keys
from services.bus.messages import (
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
    decode,
    encode,
)

__all__ = [
    "CameraFrame",
    "Constraints",
    "ContractError",
    "FrameCounter",
    "JointCommand",
    "JointState",
    "MaskFrame",
    "Message",
    "SegmentReply",
    "SegmentRequest",
    "ServiceInfo",
    "TaskSpec",
    "TaskStatus",
    "decode",
    "encode",
    "keys",
]
