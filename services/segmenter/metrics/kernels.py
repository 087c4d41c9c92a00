"""Compiled loops for the weighted F-measure: an exact squared Euclidean distance transform.

The weighted F-measure weights every background pixel by its distance to the nearest object
pixel. An exact EDT is the one step that numpy and OpenCV cannot make cheap (SciPy's takes
~20 ms on a 352 px image and OpenCV's precise mask ~5 ms, single-threaded), so it is two
integer loops here, compiled by numba: a column pass for the vertical distance, then
Meijster et al.'s row pass (lower envelope of parabolas) with integer separators, so every
squared distance is the exact integer SciPy's float64 distance squares to. Importance-weighted
sums are fused into the row pass so no distance image is ever built.

``cache=True`` keeps the compiled code next to this file, so only the first process pays for
compilation (a few seconds).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _column_pass(gt: np.ndarray, inf: int) -> np.ndarray:
    """Squared vertical distance to the nearest object pixel in the same column (``inf``^2: none).

    Row by row (down, then up) with one running index per column, so memory is read in order.
    """
    h, w = gt.shape
    g = np.empty((h, w), np.int64)
    last = np.full(w, -1, np.int64)
    for i in range(h):
        for j in range(w):
            if gt[i, j]:
                last[j] = i
                g[i, j] = 0
            elif last[j] >= 0:
                g[i, j] = i - last[j]
            else:
                g[i, j] = inf
    last[:] = -1
    for i in range(h - 1, -1, -1):
        for j in range(w):
            v = g[i, j]
            if gt[i, j]:
                last[j] = i
            elif last[j] >= 0 and last[j] - i < v:
                v = last[j] - i
            g[i, j] = v * v
    return g


@njit(cache=True, nogil=True)
def _row_envelope(g2: np.ndarray, inf2: int, s: np.ndarray, t: np.ndarray, out: np.ndarray) -> None:
    """Meijster's second phase on one row: ``out[x] = min_i (x - i)^2 + g2[i]``, exactly.

    Columns without an object (``g2 == inf2``) never win while any column has one, so they are
    left out of the envelope; a row with none at all stays ``inf2``. The separator is a floor
    division of integers, so rounding cannot move it; only values are needed (never which
    column wins), so equal parabolas may be kept either way.
    """
    m = g2.shape[0]
    q = -1
    for u in range(m):
        gu = g2[u]
        if gu >= inf2:
            continue
        while q >= 0:
            d_old = t[q] - s[q]
            d_new = t[q] - u
            if d_old * d_old + g2[s[q]] > d_new * d_new + gu:
                q -= 1
            else:
                break
        if q < 0:
            q = 0
            s[0] = u
            t[0] = 0
        else:
            i = s[q]
            # Floor of an exact integer quotient: the float division is correctly rounded and
            # both operands stay far below 2**26, so no quotient rounds across an integer.
            sep = int(math.floor((u * u - i * i + gu - g2[i]) / (2 * (u - i))))
            if sep + 1 < m:
                q += 1
                s[q] = u
                t[q] = sep + 1
    if q < 0:
        out[:] = inf2
        return
    for u in range(m - 1, -1, -1):
        d = u - s[q]
        out[u] = d * d + g2[s[q]]
        if u == t[q]:
            q -= 1


@njit(cache=True, nogil=True)
def squared_edt(gt: np.ndarray) -> np.ndarray:
    """Exact squared distance of every pixel to the nearest ``True`` pixel (0 on them).

    With no ``True`` pixel at all every value is ``(h + w)^2``, larger than any real distance.
    """
    h, w = gt.shape
    inf = h + w
    g = _column_pass(gt, inf)
    out = np.empty((h, w), np.int64)
    s = np.empty(w, np.int64)
    t = np.empty(w, np.int64)
    for i in range(h):
        _row_envelope(g[i], inf * inf, s, t, out[i])
    return out


@njit(cache=True, nogil=True)
def _nearest_object(
    gt: np.ndarray, i: int, j: int, off_dy: np.ndarray, off_dx: np.ndarray
) -> tuple[int, int]:
    """First object pixel at ``(i, j) + offset`` in the offsets' order; ``(-1, -1)`` if none."""
    h, w = gt.shape
    for k in range(off_dy.shape[0]):
        y = i + off_dy[k]
        x = j + off_dx[k]
        if 0 <= y < h and 0 <= x < w and gt[y, x]:
            return y, x
    return -1, -1


@njit(cache=True, nogil=True)
def nearest_objects(
    gt: np.ndarray, band: np.ndarray, off_dy: np.ndarray, off_dx: np.ndarray
) -> np.ndarray:
    """Flat index of the nearest object pixel of each flat index in ``band`` (-1: none near)."""
    w = gt.shape[1]
    out = np.empty(band.shape[0], np.int64)
    for n in range(band.shape[0]):
        y, x = _nearest_object(gt, band[n] // w, band[n] % w, off_dy, off_dx)
        out[n] = y * w + x if y >= 0 else -1
    return out


@njit(cache=True, nogil=True)
def weighted_f_errors(
    u8: np.ndarray,
    gt: np.ndarray,
    values: np.ndarray,
    importance: np.ndarray,
    rate: float,
    off_dy: np.ndarray,
    off_dx: np.ndarray,
    gauss: np.ndarray,
) -> tuple[float, float]:
    """The weighted F-measure's object error ``sum(min(EA, E))`` and background error ``FPw``.

    ``E = |pred - gt|`` with ``pred = values[u8]``. On the object, ``EA`` is the 7x7 Gaussian
    (``gauss`` is one separable factor, zero outside the image) of ``Et``, which is ``E`` on
    the object and, on the background, ``E`` of the nearest object pixel; only background
    pixels within Chebyshev distance 3 of the object are ever seen by that blur, and all of
    them have a squared distance <= 18, so the nearest object pixel is the first hit among the
    offsets ``(off_dy, off_dx)``, which come sorted in SciPy's tie order. On the background the
    error is weighted by ``2 - exp(rate * dist)``: ``importance[n]`` holds ``1 - exp(rate *
    sqrt(n))`` (numpy's exp) for the squared distances it covers, larger ones are computed here.
    """
    h, w = gt.shape
    inf = h + w
    inf2 = inf * inf
    r = gauss.shape[0] // 2
    n_imp = importance.shape[0]
    g = _column_pass(gt, inf)
    # Only ever read on the object and the band, where the loop below writes it.
    et = np.empty((h, w), np.float64)
    row = np.empty(w, np.int64)
    s = np.empty(w, np.int64)
    t = np.empty(w, np.int64)
    bg_err = 0.0
    bg_extra = 0.0
    for i in range(h):
        _row_envelope(g[i], inf2, s, t, row)
        for j in range(w):
            if gt[i, j]:
                et[i, j] = 1.0 - values[u8[i, j]]
                continue
            e = values[u8[i, j]]
            d2 = row[j]
            if e != 0.0:
                bg_err += e
                if d2 < n_imp:
                    bg_extra += e * importance[d2]
                else:
                    bg_extra += e * (1.0 - math.exp(rate * math.sqrt(d2)))
            if d2 <= 2 * r * r:
                y, x = _nearest_object(gt, i, j, off_dy, off_dx)
                et[i, j] = 1.0 - values[u8[y, x]]
    # Horizontal half of the blur wherever a vertical half will read it (<= r rows from the
    # object in the same column), then the vertical half on the object only.
    horiz = np.empty((h, w), np.float64)  # read only where written
    r2 = r * r
    for i in range(h):
        for j in range(w):
            if g[i, j] <= r2:
                acc = 0.0
                for k in range(-r, r + 1):
                    x = j + k
                    if 0 <= x < w:
                        acc += et[i, x] * gauss[k + r]
                horiz[i, j] = acc
    fg_err = 0.0
    for i in range(h):
        for j in range(w):
            if gt[i, j]:
                acc = 0.0
                for k in range(-r, r + 1):
                    y = i + k
                    if 0 <= y < h:
                        acc += horiz[y, j] * gauss[k + r]
                e = et[i, j]
                fg_err += acc if acc < e else e
    return fg_err, bg_err + bg_extra


@njit(cache=True, nogil=True)
def joint_histograms(u8: np.ndarray, gt: np.ndarray, cy: int, cx: int) -> np.ndarray:
    """Pixel counts per (quadrant, gt, level), shape (4, 2, 256), in one pass.

    Quadrants split before row ``cy`` and column ``cx``: top-left, top-right, bottom-left,
    bottom-right (a split at 0 leaves the first ones empty). Four interleaved copies of the
    counters keep neighbouring pixels of the same level from waiting on each other's store.
    """
    h, w = u8.shape
    g8 = gt.view(np.uint8)
    lanes = np.zeros((4, 4 * 512), np.int64)
    for i in range(h):
        top = 0 if i < cy else 1024
        row = u8[i]
        grow = g8[i]
        for j in range(w):
            base = top + 512 if j >= cx else top
            lanes[j & 3, base + (np.int64(grow[j]) << 8) + row[j]] += 1
    return lanes.sum(axis=0).reshape(4, 2, 256)


@njit(cache=True, nogil=True)
def abs_error_sums(u8: np.ndarray, gt: np.ndarray, above: int) -> tuple[int, int, int, int, int]:
    """One pass for the MAE: min and max level, object pixel count, and the sums of the levels
    over the background and over the object (exact integers). Object is ``gt > above``."""
    h, w = u8.shape
    lo = 255
    hi = 0
    n_fg = 0
    sum_bg = 0
    sum_fg = 0
    for i in range(h):
        for j in range(w):
            v = np.int64(u8[i, j])
            lo = min(lo, v)
            hi = max(hi, v)
            if gt[i, j] > above:
                n_fg += 1
                sum_fg += v
            else:
                sum_bg += v
    return lo, hi, n_fg, sum_bg, sum_fg


@njit(cache=True, nogil=True)
def gt_moments(gt: np.ndarray) -> tuple[int, int, int]:
    """Object pixel count and the sums of their row and column indices (exact integers)."""
    h, w = gt.shape
    n = 0
    sy = 0
    sx = 0
    for i in range(h):
        for j in range(w):
            if gt[i, j]:
                n += 1
                sy += i
                sx += j
    return n, sy, sx
