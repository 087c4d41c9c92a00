"""Stacking constraint errors from a probability map, with the paper's end-effector heuristics.

:func:`compose` extracts the mask's features (principal point and line), places the end
effector in the image (:class:`Heuristics`, after the paper) and stacks the requested
constraints' errors, each computed by its :mod:`~services.composer.registry` entry. The
constraint functions themselves (homogeneous points and lines, paper Eq. 5) are in
:mod:`services.composer.geometry` and re-exported here.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.composer.features import Features, TargetNotFound, extract_features
from services.composer.geometry import (
    foot_of_perpendicular,
    homogeneous,
    line_direction,
    line_through,
    line_to_line,
    line_to_line_raw,
    line_to_line_sum_raw,
    normalize_line,
    parallel,
    parallel_raw,
    point_to_line,
    point_to_line_raw,
    point_to_point,
)
from services.composer.registry import (
    CONSTRAINTS,
    KINDS,
    Geometry,
    Segment,
    check_constraints,
)

__all__ = [
    "CONSTRAINTS",
    "Composition",
    "Heuristics",
    "Keypoints",
    "compose",
    "compose_features",
    "foot_of_perpendicular",
    "homogeneous",
    "line_direction",
    "line_through",
    "line_to_line",
    "line_to_line_raw",
    "line_to_line_sum_raw",
    "normalize_line",
    "parallel",
    "parallel_raw",
    "point_to_line",
    "point_to_line_raw",
    "point_to_point",
]

# --------------------------------------------------------------------------- composition


@dataclass(frozen=True)
class Heuristics:
    """Where the end effector is in the image (eye-in-hand), after the paper, and error weights.

    Fractions are of the image width ``W`` and height ``H``.

    * ``ee_point``: end-effector point ``f1`` for p2p and p2l, default ``(W/2, 4H/5)``.
    * ``ee_line_x``: the end-effector line ``l12`` for l2l and par is vertical at ``x = W/2``.
    * ``ee_line_points``: y-fractions of the two end-effector points on that line used by l2l,
      default ``H/5`` and ``4H/5``.
    * ``par_scale_px``: par is a sine (about 1) while the others are pixels (about 100); the par
      component of :attr:`Composition.error` is multiplied by this length, default ``W/4``, so
      1 rad of misalignment weighs like W/4 px and a controller sees comparable magnitudes.
    * ``weights``: extra multipliers per constraint name (default 1), applied to the controller
      error only; :attr:`Composition.raw` stays in pixels and sines.
    * ``min_line_elongation``: minimum axis ratio ``sqrt(major/minor)`` for line constraints;
      below it the principal line of a near-round blob is noise, reported as not found.
    """

    ee_point: tuple[float, float] = (0.5, 0.8)
    ee_line_x: float = 0.5
    ee_line_points: tuple[float, float] = (0.2, 0.8)
    par_scale_px: float | None = None
    weights: Mapping[str, float] = field(default_factory=dict)
    min_line_elongation: float = 1.05

    def __post_init__(self) -> None:
        unknown = sorted(set(self.weights) - set(CONSTRAINTS))
        if unknown:
            raise ValueError(f"unknown constraint weights {unknown}; valid: {list(CONSTRAINTS)}")
        if any(not np.isfinite(w) or w <= 0 for w in self.weights.values()):
            raise ValueError(f"weights must be positive and finite, got {dict(self.weights)}")
        if self.par_scale_px is not None and not self.par_scale_px > 0:
            raise ValueError(f"par_scale_px must be > 0 (or None for W/4), got {self.par_scale_px}")
        if self.ee_line_points[0] == self.ee_line_points[1]:
            raise ValueError("ee_line_points must be two different heights to define a line")

    def ee_point_px(self, shape: tuple[int, int]) -> np.ndarray:
        h, w = shape
        return np.array([self.ee_point[0] * w, self.ee_point[1] * h])

    def ee_line_points_px(self, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The two l2l end-effector points; the first is ``f1``, the second ``f2``."""
        h, w = shape
        x = self.ee_line_x * w
        return np.array([x, self.ee_line_points[0] * h]), np.array([x, self.ee_line_points[1] * h])

    def ee_line(self, shape: tuple[int, int]) -> np.ndarray:
        """Vertical line through ``x = ee_line_x * W`` oriented up the image: ``(1, 0, -x)``."""
        return np.array([1.0, 0.0, -self.ee_line_x * shape[1]])

    def par_scale(self, shape: tuple[int, int]) -> float:
        return float(self.par_scale_px) if self.par_scale_px is not None else shape[1] / 4.0


@dataclass(frozen=True)
class Keypoints:
    """Named geometry for drawing: pixel points, normalised lines, and error segments."""

    points: Mapping[str, np.ndarray]
    lines: Mapping[str, np.ndarray]
    segments: tuple[tuple[str, np.ndarray, np.ndarray], ...] = ()


@dataclass(frozen=True)
class Composition:
    """Stacked constraint errors for one frame.

    ``raw`` holds pixels (p2p, p2l, l2l) and sines (par); ``error`` = ``raw * weights`` is what a
    controller consumes. Both are ``None`` when the target was not found (``found`` False,
    ``reason`` says why), which a controller reads as a missing frame.
    """

    constraints: tuple[str, ...]
    labels: tuple[str, ...]
    found: bool
    reason: str
    error: np.ndarray | None
    raw: np.ndarray | None
    weights: np.ndarray
    pixel_components: np.ndarray
    features: Features | None
    keypoints: Keypoints
    image_shape: tuple[int, int]

    @property
    def error_px(self) -> float | None:
        """Norm of the pixel components of ``raw`` (unweighted); None without any or no target."""
        if self.raw is None or not self.pixel_components.any():
            return None
        return float(np.linalg.norm(self.raw[self.pixel_components]))

    @property
    def par_deg(self) -> float | None:
        """The par misalignment in degrees, in (-90, 90], or None."""
        if self.raw is None or "par" not in self.constraints:
            return None
        return float(np.degrees(np.arcsin(np.clip(self.raw[self.labels.index("par")], -1, 1))))

    @property
    def values(self) -> dict[str, float]:
        """``label -> raw value`` for logs and the overlay; empty when not found."""
        if self.raw is None:
            return {}
        return {k: float(v) for k, v in zip(self.labels, self.raw, strict=True)}


def compose_features(
    features: Features | TargetNotFound,
    constraints: str | Sequence[str],
    image_shape: tuple[int, int],
    heuristics: Heuristics | None = None,
) -> Composition:
    """Stack the named constraints for already-extracted features (see :func:`compose`)."""
    names = check_constraints(constraints)
    heur = heuristics if heuristics is not None else Heuristics()
    if len(image_shape) != 2 or min(image_shape) <= 0:
        raise ValueError(f"image_shape must be (H, W) with positive sizes, got {image_shape}")
    shape = (int(image_shape[0]), int(image_shape[1]))
    kinds = [KINDS[n] for n in names]
    labels = tuple(lbl for k in kinds for lbl in k.labels)
    pixel = np.array([p for k in kinds for p in k.pixel], dtype=bool)
    weights = np.array(
        [
            heur.weights.get(k.name, 1.0) * (1.0 if all(k.pixel) else heur.par_scale(shape))
            for k in kinds
            for _ in k.labels
        ],
        dtype=float,
    )

    ee_f1, ee_f2 = heur.ee_line_points_px(shape)
    ee_all = {"ee": heur.ee_point_px(shape), "ee_f1": ee_f1, "ee_f2": ee_f2}
    points: dict[str, np.ndarray] = {}
    lines: dict[str, np.ndarray] = {}
    for k in kinds:
        points.update({p: ee_all[p] for p in k.ee_points})
        if k.uses_ee_line:
            lines["ee_line"] = heur.ee_line(shape)

    def not_found(reason: str, feats: Features | None) -> Composition:
        return Composition(
            constraints=names,
            labels=labels,
            found=False,
            reason=reason,
            error=None,
            raw=None,
            weights=weights,
            pixel_components=pixel,
            features=feats,
            keypoints=Keypoints(points, lines),
            image_shape=shape,
        )

    if isinstance(features, TargetNotFound):
        return not_found(features.reason, None)
    points["target"] = features.point.copy()
    lines["target_line"] = features.line
    lines["target_minor"] = features.minor_line
    if any(k.is_line for k in kinds) and features.elongation < heur.min_line_elongation:
        return not_found(
            f"principal line ill-defined: axis ratio {features.elongation:.3f} < "
            f"{heur.min_line_elongation:g} (target nearly round)",
            features,
        )

    geometry = Geometry(ee_all["ee"], ee_f1, ee_f2, heur.ee_line(shape), features)
    raw: list[float] = []
    segments: list[Segment] = []
    for k in kinds:
        values, segs = k.compute(geometry)
        raw += values
        segments += segs
    raw_arr = np.asarray(raw, dtype=float)
    return Composition(
        constraints=names,
        labels=labels,
        found=True,
        reason="",
        error=raw_arr * weights,
        raw=raw_arr,
        weights=weights,
        pixel_components=pixel,
        features=features,
        keypoints=Keypoints(points, lines, tuple(segments)),
        image_shape=shape,
    )


def compose(
    prob_map: np.ndarray,
    constraints: str | Sequence[str],
    heuristics: Heuristics | None = None,
    *,
    threshold: float = 0.5,
    min_support: int = 50,
    largest_component: bool = False,
    previous_direction: np.ndarray | None = None,
    previous_point: np.ndarray | None = None,
) -> Composition:
    """Probability map -> stacked constraint errors, e.g. ``compose(m, ["p2p", "par"])``.

    Labels are ``p2p.x, p2p.y`` (target minus end effector), ``p2l`` and ``l2l.f1, l2l.f2``
    (signed distances from the principal line, positive on its ``minor_direction`` side) and
    ``par`` (signed sine from the vertical end-effector line to the principal line). Feature
    options are those of :func:`~services.composer.features.extract_features`; pass the last
    frame's ``features.direction`` as ``previous_direction`` to keep line signs continuous.
    """
    names = check_constraints(constraints)
    feats = extract_features(
        prob_map,
        threshold=threshold,
        min_support=min_support,
        largest_component=largest_component,
        previous_direction=previous_direction,
        previous_point=previous_point,
    )
    m = np.asarray(prob_map)
    return compose_features(feats, names, (m.shape[0], m.shape[1]), heuristics)
