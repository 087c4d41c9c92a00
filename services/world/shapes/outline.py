"""Polygon building blocks in metres: circles, ellipses, radial outlines, ribbons, rounded boxes.

Pure numpy, with no knowledge of kinds or painting: the per-kind builders compose these into
part outlines. They are apart so that a new kind's outline can be read and tested on its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

Poly = np.ndarray


def circle(cx: float, cy: float, r: float, n: int = 96) -> Poly:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)


def ellipse(cx: float, cy: float, a: float, b: float, rot: float = 0.0, n: int = 96) -> Poly:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    p = np.stack([a * np.cos(t), b * np.sin(t)], 1)
    return rotate(p, rot) + (cx, cy)


def radial(fn: Callable[[np.ndarray], np.ndarray], n: int = 180, c=(0.0, 0.0)) -> Poly:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = fn(a)
    return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], 1)


def rotate(p: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return p @ np.array([[c, s], [-s, c]])


def _normals(spine: np.ndarray) -> np.ndarray:
    d = np.gradient(spine, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return np.stack([-d[:, 1], d[:, 0]], 1)


def ribbon(spine: np.ndarray, hw: np.ndarray | float, hw_right: np.ndarray | None = None) -> Poly:
    """A band of half-width ``hw`` (left) / ``hw_right`` around a polyline: a closed polygon."""
    hw = np.broadcast_to(np.asarray(hw, float), (len(spine),))
    hr = hw if hw_right is None else np.broadcast_to(np.asarray(hw_right, float), (len(spine),))
    n = _normals(spine)
    left = spine + n * hw[:, None]
    right = spine - n * hr[:, None]
    return np.concatenate([left, right[::-1]])


def capped_ribbon(spine: np.ndarray, hw: np.ndarray, start_cap: bool, end_cap: bool) -> Poly:
    """A ribbon with round caps (semicircles of the end half-widths) where asked."""
    n = _normals(spine)
    left = spine + n * hw[:, None]
    right = spine - n * hw[:, None]
    out = [left]
    if end_cap:
        d = spine[-1] - spine[-2]
        base = math.atan2(d[1], d[0])
        a = np.linspace(base + np.pi / 2, base - np.pi / 2, 16)[1:-1]
        out.append(spine[-1] + hw[-1] * np.stack([np.cos(a), np.sin(a)], 1))
    out.append(right[::-1])
    if start_cap:
        d = spine[1] - spine[0]
        base = math.atan2(d[1], d[0])
        a = np.linspace(base - np.pi / 2, base - 3 * np.pi / 2, 16)[1:-1]
        out.append(spine[0] + hw[0] * np.stack([np.cos(a), np.sin(a)], 1))
    return np.concatenate(out)


def rounded_box(x0: float, x1: float, y0: float, y1: float, r: float, n: int = 8) -> Poly:
    r = min(r, (x1 - x0) / 2, (y1 - y0) / 2)
    pts = []
    for cx, cy, a0 in (
        (x1 - r, y1 - r, 0.0),
        (x0 + r, y1 - r, np.pi / 2),
        (x0 + r, y0 + r, np.pi),
        (x1 - r, y0 + r, 1.5 * np.pi),
    ):
        a = np.linspace(a0, a0 + np.pi / 2, n)
        pts.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1))
    return np.concatenate(pts)
