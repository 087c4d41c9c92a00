"""Geometric constraints in homogeneous image coordinates (paper §III-C, Eq. 5).

Points are ``(x, y, 1)``, a line through ``f_i`` and ``f_j`` is ``l_ij = f_i x f_j`` and a
point lies on a line when ``f . l = 0``. Each constraint is a task function that is zero
exactly when the alignment holds:

* point-to-point ``T_pp = f2 - f1``;
* point-to-line ``T_pl = f1 . l23``;
* line-to-line ``T_ll = [f1 . l34, f2 . l34]`` (two points of one line on the other line);
* parallel-line ``T_par = (l12 x l34)_3``.

Two families are offered. The ``*_raw`` functions are the unnormalised forms of the paper and
the reference implementations: they scale with pixel magnitudes and with how far apart the
defining points happen to be. The normalised functions take lines with unit ``(a, b)`` so
``f . l`` is a signed distance in pixels and the parallel error is a sine; the composer uses
those, because a controller (and a person reading logs) needs errors whose size means the same
thing whatever points happened to define the lines.

:func:`compose` stacks several constraints into one error vector from a probability map, with
the paper's end-effector heuristics (:class:`Heuristics`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from services.composer.features import Features, TargetNotFound, extract_features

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

CONSTRAINTS: tuple[str, ...] = ("p2p", "p2l", "l2l", "par")
"""Constraint names :func:`compose` accepts, in the paper's order."""

_LINE_CONSTRAINTS = frozenset({"p2l", "l2l", "par"})


# --------------------------------------------------------------------------- homogeneous helpers


def homogeneous(p: Sequence[float] | np.ndarray) -> np.ndarray:
    """``(x, y)`` -> ``(x, y, 1)``; a 3-vector is returned as floats unchanged."""
    a = np.asarray(p, dtype=float)
    if a.shape == (2,):
        return np.array([a[0], a[1], 1.0])
    if a.shape == (3,):
        return a.copy()
    raise ValueError(f"a point must have shape (2,) or (3,), got {a.shape}")


def _euclidean(p: Sequence[float] | np.ndarray) -> np.ndarray:
    h = homogeneous(p)
    if abs(h[2]) < 1e-12:
        raise ValueError(f"point {h} is at infinity; it has no pixel position")
    return h[:2] / h[2]


def line_through(f1: Sequence[float] | np.ndarray, f2: Sequence[float] | np.ndarray) -> np.ndarray:
    """The unnormalised line ``f1 x f2``, oriented along ``f2 - f1`` (:func:`line_direction`)."""
    return np.cross(homogeneous(f1), homogeneous(f2))


def normalize_line(line: Sequence[float] | np.ndarray) -> np.ndarray:
    """Scale ``(a, b, c)`` so ``|(a, b)| = 1``; then ``f . l`` is a signed distance in pixels.

    The sign (the line's orientation) is kept, so signed distances stay consistent.
    """
    l = np.asarray(line, dtype=float)
    if l.shape != (3,):
        raise ValueError(f"a line must have shape (3,), got {l.shape}")
    n = float(np.hypot(l[0], l[1]))
    if n < 1e-12:
        raise ValueError(f"line {l} is degenerate (a = b = 0): its two points coincide")
    return l / n


def line_direction(line: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit direction ``(b, -a)`` of an oriented line; for ``f1 x f2`` it is along ``f2 - f1``."""
    l = normalize_line(line)
    return np.array([l[1], -l[0]])


def foot_of_perpendicular(p: Sequence[float] | np.ndarray, line: np.ndarray) -> np.ndarray:
    """The point of ``line`` nearest to ``p`` (pixel ``(x, y)``); draws the p2l error segment."""
    x = _euclidean(p)
    l = normalize_line(line)
    return x - (l[:2] @ x + l[2]) * l[:2]


# --------------------------------------------------------------------------- unnormalised forms


def point_to_point(
    f1: Sequence[float] | np.ndarray, f2: Sequence[float] | np.ndarray
) -> np.ndarray:
    """``T_pp = f2 - f1`` in pixels ``(dx, dy)``; homogeneous inputs are dehomogenised first.

    With ``w = 1`` points the raw and normalised forms coincide, so there is one function.
    """
    return _euclidean(f2) - _euclidean(f1)


def point_to_line_raw(f1: np.ndarray, f2: np.ndarray, f3: np.ndarray) -> float:
    """``T_pl = f1 . (f2 x f3)`` as in the paper: ``det[f1; f2; f3]``, twice the signed area.

    For ``w = 1`` points it equals :func:`point_to_line` ``(f1, f2 x f3)`` times
    ``|(a, b)| = |f3 - f2|``: the signed distance scaled by how far apart f2 and f3 are.
    """
    return float(homogeneous(f1) @ line_through(f2, f3))


def line_to_line_raw(f1: np.ndarray, f2: np.ndarray, f3: np.ndarray, f4: np.ndarray) -> np.ndarray:
    """``T_ll = [f1 . l34, f2 . l34]`` (the reference's 2-vector, ``l34 = f3 x f4``).

    Each component is :func:`line_to_line`'s signed distance times ``|f4 - f3|``.
    """
    l34 = line_through(f3, f4)
    return np.array([homogeneous(f1) @ l34, homogeneous(f2) @ l34])


def line_to_line_sum_raw(f1: np.ndarray, f2: np.ndarray, f3: np.ndarray, f4: np.ndarray) -> float:
    """The paper's literal ``T_ll = f1 . l34 + f2 . l34``, kept for comparison only.

    The sum is zero whenever f1 and f2 are on opposite sides at equal distance (the lines cross
    at the midpoint of f1 f2), so it cannot tell a crossing line from a coincident one; the
    composer uses the 2-vector :func:`line_to_line` instead.
    """
    return float(line_to_line_raw(f1, f2, f3, f4).sum())


def parallel_raw(f1: np.ndarray, f2: np.ndarray, f3: np.ndarray, f4: np.ndarray) -> float:
    """``T_par = ((f1 x f2) x (f3 x f4))_3 = a12 b34 - b12 a34``.

    For ``w = 1`` points this is ``|f2 - f1| |f4 - f3| sin(theta)`` with ``theta`` the angle from
    direction ``f2 - f1`` to ``f4 - f3``: it scales with both segment lengths and flips sign when
    either pair is swapped, although the lines are the same. :func:`parallel` removes both.
    """
    return float(np.cross(line_through(f1, f2), line_through(f3, f4))[2])


# --------------------------------------------------------------------------- normalised forms


def point_to_line(f: Sequence[float] | np.ndarray, line: np.ndarray) -> float:
    """Signed pixel distance of point ``f`` from ``line`` (normalised internally).

    Positive on the side the normal ``(a, b)`` points to. Relation to the paper:
    ``point_to_line_raw(f1, f2, f3) = point_to_line(f1, f2 x f3) * |(a, b)|``.
    """
    l = normalize_line(line)
    return float(_euclidean(f) @ l[:2] + l[2])


def line_to_line(
    f1: Sequence[float] | np.ndarray, f2: Sequence[float] | np.ndarray, line: np.ndarray
) -> np.ndarray:
    """Signed pixel distances ``[d(f1, l34), d(f2, l34)]`` of two points of line 1 from line 2.

    Zero exactly when both points, hence the whole line ``f1 f2``, lie on ``l34``. A 2-vector,
    not the paper's sum ``f1 . l34 + f2 . l34``, because the sum cancels for a line crossing
    ``l34`` at the midpoint of f1 f2 (see :func:`line_to_line_sum_raw`).
    """
    return np.array([point_to_line(f1, line), point_to_line(f2, line)])


def parallel(l12: np.ndarray, l34: np.ndarray) -> float:
    """Signed ``sin(theta)``, ``theta`` the angle from line 12 to line 34 wrapped to (-90, 90].

    A line has no preferred direction, so ``theta`` and ``theta + 180`` describe the same pair;
    taking ``c = d12 . d34`` and ``s = d12 x d34`` and negating both when ``c < 0`` maps the
    angle into [-90, 90], and exactly -90 is mapped to +90 (so ``s = +1`` at perpendicular). The
    result is continuous except at perpendicular, is zero for parallel and antiparallel lines,
    and its sign tells a controller which way to rotate: positive when line 34 is rotated
    clockwise on screen (image y points down) from line 12. Relation to the paper:
    ``parallel_raw(f1..f4) = |f2 - f1| |f4 - f3| s``, i.e. ``±parallel * |n12| |n34|`` with the
    sign lost to the 180-degree ambiguity.
    """
    d12 = line_direction(l12)
    d34 = line_direction(l34)
    c = float(d12 @ d34)
    s = float(d12[0] * d34[1] - d12[1] * d34[0])
    if c < 0.0:
        s = -s
    elif c == 0.0:
        s = abs(s)
    return s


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


def _check_constraints(constraints: str | Sequence[str]) -> tuple[str, ...]:
    names = (constraints,) if isinstance(constraints, str) else tuple(constraints)
    if not names:
        raise ValueError(f"give at least one constraint; valid: {list(CONSTRAINTS)}")
    unknown = [n for n in names if n not in CONSTRAINTS]
    if unknown:
        raise ValueError(f"unknown constraint(s) {unknown}; valid: {list(CONSTRAINTS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"constraint list has duplicates: {list(names)}")
    return names


def _labels(names: tuple[str, ...]) -> list[tuple[str, bool]]:
    out: list[tuple[str, bool]] = []
    for n in names:
        if n == "p2p":
            out += [("p2p.x", True), ("p2p.y", True)]
        elif n == "p2l":
            out.append(("p2l", True))
        elif n == "l2l":
            out += [("l2l.f1", True), ("l2l.f2", True)]
        else:
            out.append(("par", False))
    return out


def compose_features(
    features: Features | TargetNotFound,
    constraints: str | Sequence[str],
    image_shape: tuple[int, int],
    heuristics: Heuristics | None = None,
) -> Composition:
    """Stack the named constraints for already-extracted features (see :func:`compose`)."""
    names = _check_constraints(constraints)
    heur = heuristics if heuristics is not None else Heuristics()
    if len(image_shape) != 2 or min(image_shape) <= 0:
        raise ValueError(f"image_shape must be (H, W) with positive sizes, got {image_shape}")
    shape = (int(image_shape[0]), int(image_shape[1]))
    labelled = _labels(names)
    labels = tuple(lbl for lbl, _ in labelled)
    pixel = np.array([p for _, p in labelled], dtype=bool)
    weights = np.empty(len(labels))
    i = 0
    for n in names:
        k = {"p2p": 2, "l2l": 2}.get(n, 1)
        w = heur.weights.get(n, 1.0) * (heur.par_scale(shape) if n == "par" else 1.0)
        weights[i : i + k] = w
        i += k

    points: dict[str, np.ndarray] = {}
    lines: dict[str, np.ndarray] = {}
    if {"p2p", "p2l"} & set(names):
        points["ee"] = heur.ee_point_px(shape)
    if {"l2l", "par"} & set(names):
        lines["ee_line"] = heur.ee_line(shape)
    if "l2l" in names:
        points["ee_f1"], points["ee_f2"] = heur.ee_line_points_px(shape)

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
    if _LINE_CONSTRAINTS & set(names) and features.elongation < heur.min_line_elongation:
        return not_found(
            f"principal line ill-defined: axis ratio {features.elongation:.3f} < "
            f"{heur.min_line_elongation:g} (target nearly round)",
            features,
        )

    target_line = features.line
    raw: list[float] = []
    segments: list[tuple[str, np.ndarray, np.ndarray]] = []
    for n in names:
        if n == "p2p":
            raw += list(point_to_point(points["ee"], features.point))
            segments.append(("p2p", points["ee"], features.point.copy()))
        elif n == "p2l":
            raw.append(point_to_line(points["ee"], target_line))
            segments.append(("p2l", points["ee"], foot_of_perpendicular(points["ee"], target_line)))
        elif n == "l2l":
            raw += list(line_to_line(points["ee_f1"], points["ee_f2"], target_line))
            for key in ("ee_f1", "ee_f2"):
                foot = foot_of_perpendicular(points[key], target_line)
                segments.append((f"l2l.{key[3:]}", points[key], foot))
        else:
            raw.append(parallel(lines["ee_line"], target_line))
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
    names = _check_constraints(constraints)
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
