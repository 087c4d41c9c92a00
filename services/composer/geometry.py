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
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

__all__ = [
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
