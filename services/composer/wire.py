"""A composition and its bus message, both ways: the one place that knows how a
:class:`~services.composer.constraints.Composition` travels as
:class:`~services.bus.messages.Constraints`.

The composer service sends :func:`to_message`; the dashboard and the sim's recording draw what
the servo received with :func:`from_message` (so a video shows the constraints that drove the
arm, not a re-composition of the mask).
"""

from __future__ import annotations

import time

import numpy as np

from services.bus.messages import Constraints, MaskFrame
from services.composer.constraints import Composition, Keypoints
from services.composer.registry import KINDS

__all__ = ["blank_composition", "from_message", "to_message"]


def to_message(
    mask: MaskFrame, comp: Composition, frame_id: int, stamp_ns: int | None = None
) -> Constraints:
    """The wire form of a composition for the frame that ``mask`` segmented; ``stamp_ns`` is
    when it was composed (default: now), ``source_stamp_ns`` the camera frame's."""
    kp = comp.keypoints
    found = comp.found and comp.error is not None
    return Constraints(
        robot=mask.robot,
        frame_id=frame_id,
        stamp_ns=time.time_ns() if stamp_ns is None else stamp_ns,
        source_frame_id=mask.source_frame_id,
        source_stamp_ns=mask.source_stamp_ns,
        task_id=mask.task_id,
        found=found,
        error=comp.error if found else np.zeros(0),
        raw=comp.raw if found else None,
        reason="" if found else f"target lost: {comp.reason}",
        constraints=comp.constraints,
        labels=comp.labels,
        points={k: tuple(float(x) for x in v[:2]) for k, v in kp.points.items()},
        lines={k: tuple(float(x) for x in v) for k, v in kp.lines.items()},
        segments=tuple(
            (name, tuple(float(x) for x in a[:2]), tuple(float(x) for x in b[:2]))
            for name, a, b in kp.segments
        ),
        error_px=comp.error_px if found else None,
        image_shape=comp.image_shape,
    )


def _pixel_flags(constraints: tuple[str, ...], labels: tuple[str, ...]) -> np.ndarray:
    """Which components are pixels, from the registry (a message from an unknown producer whose
    labels do not match its constraints counts every component but ``par*`` as pixels)."""
    kinds = [KINDS[n] for n in constraints if n in KINDS]
    if len(kinds) == len(constraints) and sum(len(k.labels) for k in kinds) == len(labels):
        return np.array([p for k in kinds for p in k.pixel], dtype=bool)
    return np.array([not lbl.startswith("par") for lbl in labels], dtype=bool)


def from_message(
    msg: Constraints, shape: tuple[int, int] | None = None, scale: int = 1
) -> Composition:
    """A :class:`Composition` for drawing from a :class:`Constraints` message, with its geometry
    scaled by ``scale`` (``shape``, default the message's image shape times ``scale``, is the
    image it is drawn on).

    Only what :func:`~services.composer.overlay.draw_overlay` reads is filled in: the weights
    are not on the wire (the drawing uses ``raw`` and ``error_px``), and ``features`` stays None.
    """
    s = float(scale)
    if shape is None:
        if msg.image_shape is None:
            raise ValueError("the message has no image_shape: pass the shape to draw on")
        shape = (int(msg.image_shape[0] * scale), int(msg.image_shape[1] * scale))
    labels = tuple(msg.labels)
    raw = None
    if msg.found:
        raw = np.asarray(msg.raw if msg.raw is not None else msg.error, dtype=float)
        if raw.size != len(labels):
            labels = tuple(f"e{i}" for i in range(raw.size))
    points = {k: np.asarray(v[:2], float) * s for k, v in msg.points.items()}
    lines = {
        k: np.array([v[0], v[1], v[2] * s], float) for k, v in msg.lines.items() if len(v) == 3
    }
    segments = tuple(
        (n, np.asarray(a, float) * s, np.asarray(b, float) * s) for n, a, b in msg.segments
    )
    return Composition(
        constraints=tuple(msg.constraints),
        labels=labels,
        found=bool(msg.found),
        reason=msg.reason,
        error=np.asarray(msg.error, float) if msg.found else None,
        raw=raw,
        weights=np.ones(len(labels)),
        pixel_components=_pixel_flags(tuple(msg.constraints), labels),
        features=None,
        keypoints=Keypoints(points, lines, segments),
        image_shape=(int(shape[0]), int(shape[1])),
    )


def blank_composition(shape: tuple[int, int]) -> Composition:
    """Nothing to draw but the title: no constraints known (or none current)."""
    return Composition(
        constraints=(),
        labels=(),
        found=True,
        reason="",
        error=None,
        raw=None,
        weights=np.ones(0),
        pixel_components=np.zeros(0, dtype=bool),
        features=None,
        keypoints=Keypoints({}, {}),
        image_shape=shape,
    )
