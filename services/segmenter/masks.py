"""A probability map as the bus's :class:`~services.bus.messages.MaskFrame`: the one rule (×255,
rounded, clipped) the segmenter service and the sim's in-process harness share, and the model's
presence judgement that travels with it. Pure numpy."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from services.bus.messages import CameraFrame, MaskFrame

__all__ = ["Presence", "mask_frame", "predict_judged", "presence_fields", "quantise"]


class Presence(NamedTuple):
    """The model's judgement that a prompt's referent is in view: ``probability`` (its presence
    head's sigmoid) and the ``threshold`` below which the segmenter empties the map."""

    probability: float
    threshold: float


def presence_fields(presence: Presence | None) -> dict[str, float | None]:
    """``presence`` and ``presence_threshold`` of a :class:`MaskFrame` or a ``SegmentReply``
    (both None for a model without a presence head)."""
    if presence is None:
        return {"presence": None, "presence_threshold": None}
    return {"presence": presence.probability, "presence_threshold": presence.threshold}


def predict_judged(
    segmenter: Any, images: Sequence[np.ndarray], prompts: Sequence[str]
) -> tuple[list[np.ndarray], list[Presence | None]]:
    """A :class:`~services.segmenter.inference.Segmenter`'s maps and each prompt's
    :class:`Presence` (None for a model without a presence head): what the segmenter service
    and the sim's loop both send on the mask."""
    probs, scores = segmenter.predict_scored(list(images), list(prompts))
    threshold = float(segmenter.presence_threshold)
    return probs, [None if p is None else Presence(float(p), threshold) for p in scores]


def quantise(prob: np.ndarray) -> np.ndarray:
    """A [0, 1] probability map as uint8 ×255 (what travels); NaN counts as 0."""
    p = np.nan_to_num(np.asarray(prob, dtype=np.float32), nan=0.0, posinf=1.0, neginf=0.0)
    return np.clip(np.rint(p * 255.0), 0, 255).astype(np.uint8)


def mask_frame(
    frame: CameraFrame,
    prob: np.ndarray,
    *,
    prompt: str,
    segmenter: str,
    frame_id: int,
    done_ns: int,
    task_id: str | None,
    encoding: str = "png",
    infer_ms: float | None = None,
    batch: int = 1,
    presence: Presence | None = None,
) -> MaskFrame:
    """The mask of ``frame`` for ``prompt``; ``done_ns`` is when the forward pass ended,
    ``infer_ms`` how long it took, ``batch`` how many frames it held and ``presence`` the
    model's judgement (None: it has no presence head)."""
    return MaskFrame(
        robot=frame.robot,
        frame_id=frame_id,
        stamp_ns=done_ns,
        source_frame_id=frame.frame_id,
        source_stamp_ns=frame.stamp_ns,
        prob=quantise(prob),
        prompt=prompt,
        segmenter=segmenter,
        latency_ms=max(0.0, (done_ns - frame.stamp_ns) / 1e6),
        task_id=task_id,
        encoding=encoding,  # type: ignore[arg-type]
        infer_ms=infer_ms,
        batch=batch,
        **presence_fields(presence),
    )
