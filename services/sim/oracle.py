"""The simulator's ground-truth segmentation, served over the bus for debugging.

``promptservo segmenter --oracle`` asks the sim for the true mask of the frame it would segment:
a :class:`~services.bus.messages.SegmentRequest` on ``promptservo/oracle/<robot>`` carrying the
camera frame (its ``frame_id`` and ``stamp_ns`` are the camera frame's, so the sim can find the
render it published) and the task's prompt; the sim answers with a
:class:`~services.bus.messages.SegmentReply` whose ``prob`` is the visible mask (0/255) of the
object the prompt resolves to in its scene. It exists to test the pipeline's plumbing and the
controller with perfect perception; it never replaces the model in a grasp test.

Pure string functions and a small frame cache; no Zenoh import.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from typing import Generic, TypeVar

from services.bus.keys import ORACLE, oracle_key

__all__ = ["ORACLE", "FrameCache", "oracle_key"]

T = TypeVar("T")


class FrameCache(Generic[T]):
    """The last ``size`` rendered frames of one robot by frame id (thread-safe: the oracle
    answers from its own thread while the sim loop adds frames)."""

    def __init__(self, size: int = 16) -> None:
        if size < 1:
            raise ValueError(f"FrameCache size must be >= 1, got {size}")
        self.size = size
        self._items: OrderedDict[int, T] = OrderedDict()
        self._lock = threading.Lock()

    def put(self, frame_id: int, item: T) -> None:
        with self._lock:
            self._items[frame_id] = item
            self._items.move_to_end(frame_id)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def get(self, frame_id: int) -> T | None:
        with self._lock:
            return self._items.get(frame_id)

    def ids(self) -> list[int]:
        with self._lock:
            return list(self._items)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)
