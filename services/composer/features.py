"""Image features from a probability map: the principal point and principal line (paper §III-C).

Pixels whose probability exceeds a threshold are the candidate keypoints; PCA of their
coordinates gives the principal point (their mean) and the principal line (the major axis
through the mean). Coordinates are pixel ``(x, y)`` = ``(column, row)`` with pixel centres at
integers, the image convention the constraints and the overlay share.

Failure is a value, not NaNs: :func:`extract_features` returns :class:`TargetNotFound` with a
reason a person can act on, so the controller can count missing frames instead of servoing on
garbage.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Features", "TargetNotFound", "canonical_direction", "extract_features"]


@dataclass(frozen=True)
class Features:
    """PCA of the candidate pixels.

    ``direction`` is the unit major axis, sign made deterministic by :func:`canonical_direction`;
    ``minor_direction`` is ``(-dy, dx)``, i.e. the normal ``(a, b)`` of :attr:`line`, so a point's
    signed distance to the principal line is positive on the minor-direction side.
    ``eigenvalues`` are the coordinate variances along (major, minor), in px², descending.
    """

    point: np.ndarray
    direction: np.ndarray
    minor_direction: np.ndarray
    eigenvalues: np.ndarray
    support: int
    threshold: float

    @property
    def point_h(self) -> np.ndarray:
        """The principal point in homogeneous coordinates ``(x, y, 1)``."""
        return np.array([self.point[0], self.point[1], 1.0])

    @property
    def line(self) -> np.ndarray:
        """The principal line ``(a, b, c)`` with unit ``(a, b)`` = ``minor_direction``.

        Equal to ``p x (p + d)`` for the point ``p`` and direction ``d``, so the line's orientation
        follows ``direction`` and signed distances (``f . line``) are in pixels.
        """
        return _line_through(self.point, self.minor_direction)

    @property
    def minor_line(self) -> np.ndarray:
        """The minor axis through the principal point, normal = ``-direction`` (same convention)."""
        return _line_through(self.point, -self.direction)

    @property
    def elongation(self) -> float:
        """Axis ratio ``sqrt(major / minor)``: 1 for a disc (no direction), inf for a line."""
        major, minor = float(self.eigenvalues[0]), float(self.eigenvalues[1])
        if minor > 0.0:
            return float(np.sqrt(major / minor))
        return float("inf") if major > 0.0 else 1.0


@dataclass(frozen=True)
class TargetNotFound:
    """No usable target in this frame; ``reason`` says why (e.g. too few pixels above threshold)."""

    reason: str
    support: int = 0


def _line_through(point: np.ndarray, normal: np.ndarray) -> np.ndarray:
    return np.array([normal[0], normal[1], -float(normal @ point)])


def canonical_direction(direction: np.ndarray, previous: np.ndarray | None = None) -> np.ndarray:
    """Fix the sign of an axis, which PCA leaves arbitrary, so line errors do not flip per frame.

    With ``previous`` (last frame's direction) the sign that agrees with it is chosen, which stays
    continuous through horizontal. Without it the axis points up the image (``dy < 0``; a
    horizontal axis points to ``+x``), matching the end effector's vertical line, which also
    points up.
    """
    d = np.asarray(direction, dtype=float)
    norm = float(np.hypot(d[0], d[1]))
    if norm == 0.0:
        raise ValueError("direction must be non-zero")
    d = d / norm
    if previous is not None:
        prev = np.asarray(previous, dtype=float)
        if prev.shape != (2,):
            raise ValueError(f"previous direction must have shape (2,), got {prev.shape}")
        if float(d @ prev) < 0.0:
            d = -d
        return d
    if d[1] > 1e-12 or (abs(d[1]) <= 1e-12 and d[0] < 0.0):
        d = -d
    return d


def _largest_component(
    mask: np.ndarray, near: np.ndarray | None = None, min_area: int = 1
) -> np.ndarray:
    """The biggest 8-connected blob; with ``near`` (x, y), the blob of at least ``min_area``
    pixels whose centroid is closest to it (the largest when none is big enough)."""
    import cv2  # lazy: only this option needs opencv

    count, labels, stats, centroids = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8
    )
    if count <= 2:  # background + at most one component
        return mask
    areas = stats[1:, cv2.CC_STAT_AREA]
    if near is not None:
        big = np.nonzero(areas >= min_area)[0]
        if big.size:
            d = np.linalg.norm(centroids[1:][big] - np.asarray(near, float)[:2], axis=1)
            return labels == (1 + int(big[int(np.argmin(d))]))
    return labels == (1 + int(np.argmax(areas)))


def extract_features(
    prob_map: np.ndarray,
    *,
    threshold: float = 0.5,
    min_support: int = 50,
    largest_component: bool = False,
    previous_direction: np.ndarray | None = None,
    previous_point: np.ndarray | None = None,
) -> Features | TargetNotFound:
    """Principal point and line of the pixels with probability ``> threshold``.

    ``min_support`` rejects specks that would give a meaningless PCA. ``largest_component`` keeps
    only the biggest 8-connected blob, so a stray false positive elsewhere does not drag the
    principal point (support then counts that blob only). ``previous_direction`` makes the axis
    sign follow the last frame (see :func:`canonical_direction`). With ``largest_component``,
    ``previous_point`` (the last frame's principal point) tracks the target: the blob nearest it
    is kept instead of the biggest, so a segmenter that also lights up another object for a
    frame does not make the servo jump to it.
    """
    m = np.asarray(prob_map)
    if m.ndim != 2:
        raise ValueError(f"prob_map must be a 2-D (H, W) array, got shape {m.shape}")
    if m.size == 0:
        raise ValueError("prob_map is empty")
    m = m.astype(float, copy=False)
    if not np.all(np.isfinite(m)):
        raise ValueError("prob_map contains NaN or inf; pass probabilities in [0, 1]")
    if min_support < 1:
        raise ValueError(f"min_support must be >= 1, got {min_support}")
    mask = m > threshold
    above = int(mask.sum())
    if above == 0:
        return TargetNotFound(f"no pixels above {threshold:g}", 0)
    if largest_component:
        mask = _largest_component(mask, previous_point, min_support)
    ys, xs = np.nonzero(mask)
    support = int(xs.size)
    if support < min_support:
        where = "in the largest component " if largest_component and support < above else ""
        return TargetNotFound(
            f"only {support} pixels above {threshold:g} {where}(need {min_support})", support
        )
    pts = np.stack([xs, ys], axis=1).astype(float)
    mean = pts.mean(axis=0)
    centred = pts - mean
    cov = centred.T @ centred / support
    values, vectors = np.linalg.eigh(cov)  # ascending
    major = canonical_direction(vectors[:, 1], previous_direction)
    minor = np.array([-major[1], major[0]])
    eig = np.clip(values[::-1], 0.0, None)
    return Features(
        point=mean,
        direction=major,
        minor_direction=minor,
        eigenvalues=eig,
        support=support,
        threshold=float(threshold),
    )
