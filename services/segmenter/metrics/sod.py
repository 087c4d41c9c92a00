"""Per-image salient-object metrics that reproduce PySODMetrics 1.6.2 value for value.

The paper reports MAE, S-measure, weighted F-measure, F-measure and E-measure as computed by
PySODMetrics 1.6.2; these functions give the same numbers (to a few units in the last place;
identical decisions wherever the reference branches on exact zeros, ties or thresholds) at a
fraction of the cost:

- A prediction is a uint8 map, so every pixel value is one of 256 levels. After the
  reference's normalisation (``/255`` then per-image min-max) the value of a level is a lookup
  table, and most statistics follow from one histogram of (level, gt) pairs: MAE, the
  object part of S, both threshold curves and the adaptive scores.
- The region part of S needs four such histograms, one per quadrant around the gt centroid.
- The weighted F-measure needs, for each background pixel, its exact Euclidean distance to
  the object and, where a 7x7 blur centred on an object pixel can see it (a band of Chebyshev
  radius 3), the error of its nearest object pixel under SciPy's tie rule (the smallest
  column, then the smallest row). Both come from one compiled pass
  (:mod:`~services.segmenter.metrics.kernels`: an integer EDT, the band searched directly,
  the blur evaluated on the object only), so no full feature transform is ever built.

Every function takes the prediction as uint8 (or a float probability map, converted with
:func:`to_uint8`) and the ground truth as uint8 (``> 128`` is object) or bool.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import Final, NamedTuple

import cv2
import numpy as np

from services.segmenter.metrics import kernels

EPS: Final[float] = float(np.spacing(1))
"""MATLAB's ``eps``, as used throughout PySODMetrics."""

N_THRESHOLDS: Final[int] = 256
"""Length of the F- and E-measure curves (thresholds 255 down to 0 on the uint8 scale)."""

_LEVELS: Final = np.arange(256, dtype=np.float64) / 255
_LN_HALF_FIFTH: Final[float] = float(np.log(0.5) / 5)  # wF pixel importance, MATLAB's log(1-0.5)/5
_BAND: Final[int] = 3  # half size of the 7x7 wF blur
# 1 - exp(ln(0.5)/5 * sqrt(n)) for squared distances n below this, as one numpy expression
# (8 MiB); farther pixels, only in images over ~1400 px on a side, are computed one by one.
_IMPORTANCE_SIZE: Final[int] = 1 << 20
_MEAN_SLACK: Final[float] = 1e-10  # far above the rounding of two orders of summation


def _gauss_1d(size: int = 7, sigma: float = 5.0) -> np.ndarray:
    """One factor of MATLAB's ``fspecial('gaussian', size, sigma)`` (it is separable)."""
    r = (size - 1) / 2
    x = np.arange(-r, r + 1)
    g = np.exp(-(x * x) / (2 * sigma * sigma))
    return g / g.sum()


_GAUSS: Final = _gauss_1d()


def _search_offsets() -> tuple[np.ndarray, np.ndarray]:
    """Offsets (dy, dx) that can hold the nearest object pixel of a band pixel, in SciPy's order.

    A band pixel lies within Chebyshev distance 3 of an object pixel, so its nearest object
    pixel is at squared distance <= 18. ``scipy.ndimage.distance_transform_edt`` resolves ties
    towards the smaller column, then the smaller row, so the offsets are sorted by
    (squared distance, dx, dy) and the first hit is the answer.
    """
    limit = 2 * _BAND * _BAND
    offs = [
        (dy * dy + dx * dx, dx, dy)
        for dy in range(-_BAND - 1, _BAND + 2)
        for dx in range(-_BAND - 1, _BAND + 2)
        if 0 < dy * dy + dx * dx <= limit
    ]
    offs.sort()
    return np.array([o[2] for o in offs]), np.array([o[1] for o in offs])


_OFF_DY, _OFF_DX = _search_offsets()
_IMPORTANCE: Final = 1.0 - np.exp(
    _LN_HALF_FIFTH * np.sqrt(np.arange(_IMPORTANCE_SIZE, dtype=float))
)


class FMeasure(NamedTuple):
    """F-measure of one image: the 256-point curve and the adaptive-threshold score."""

    curve: np.ndarray
    adaptive: float
    precision: np.ndarray
    recall: np.ndarray


class EMeasure(NamedTuple):
    """E-measure of one image: the 256-point curve and the adaptive-threshold score."""

    curve: np.ndarray
    adaptive: float


@dataclass(frozen=True)
class ImageMetrics:
    """Every metric of one (prediction, ground truth) pair (``em`` is None when not asked for)."""

    mae: float
    sm: float
    wfm: float
    fm: FMeasure
    em: EMeasure | None


def to_uint8(prob: np.ndarray) -> np.ndarray:
    """Convert a float probability map in [0, 1] to the uint8 map a PNG writer would store.

    The metrics are defined on 8-bit maps, so a float map is scored as the PNG it would become:
    ``prob * 255`` rounded to the nearest integer, ties to even (what ``np.rint``, OpenCV's
    ``saturate_cast`` and therefore ``cv2.imwrite`` of ``(prob * 255)`` after ``convertTo`` do).
    Values outside [0, 1] or NaN are rejected rather than clipped: they mean a logit or a
    0..255 map was passed by mistake.
    """
    prob = np.asarray(prob)
    if prob.dtype == np.uint8:
        return prob
    if prob.dtype == bool or not np.issubdtype(prob.dtype, np.floating):
        raise TypeError(
            f"expected a float probability map in [0, 1] or a uint8 map, got dtype {prob.dtype}"
        )
    if prob.size and not (np.min(prob) >= 0.0 and np.max(prob) <= 1.0):  # NaN fails too
        raise ValueError(
            f"probability map values must lie in [0, 1], got min {np.min(prob)} max "
            f"{np.max(prob)}; apply a sigmoid to logits, or pass a 0..255 map as uint8"
        )
    return np.rint(prob * 255.0).astype(np.uint8)


def _as_pred(pred: np.ndarray) -> np.ndarray:
    pred = to_uint8(pred)
    if pred.ndim != 2:
        raise ValueError(f"prediction must be a 2-D grey map, got shape {pred.shape}")
    return pred


def _as_gt(gt: np.ndarray) -> np.ndarray:
    gt = np.asarray(gt)
    if gt.dtype == bool:
        mask = gt
    elif gt.dtype == np.uint8:
        mask = gt > 128
    else:
        raise TypeError(f"ground truth must be uint8 (> 128 is object) or bool, got {gt.dtype}")
    if mask.ndim != 2:
        raise ValueError(f"ground truth must be a 2-D mask, got shape {mask.shape}")
    return mask


def _level_values(u8: np.ndarray) -> np.ndarray:
    """Value of each uint8 level after ``/255`` and per-image min-max, bit for bit as the reference.

    The reference divides the whole image by 255 and, unless it is constant, maps
    ``(p - min) / (max - min)``; doing the same arithmetic on the 256 levels gives identical
    doubles, and gathering from the table replaces two divisions over the image.
    """
    lo, hi = int(u8.min()), int(u8.max())
    if lo == hi:
        return _LEVELS
    return (_LEVELS - _LEVELS[lo]) / (_LEVELS[hi] - _LEVELS[lo])


def normalize(pred: np.ndarray, gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """PySODMetrics' ``prepare_data``: pred as float64 in [0, 1] (min-max stretched), gt as bool."""
    pair = _Pair.build(pred, gt)
    return pair.pred, pair.gt


class _Pair:
    """One image pair with the intermediate results that several metrics share."""

    def __init__(self, u8: np.ndarray, gt: np.ndarray) -> None:
        self.u8 = u8
        self.gt = gt
        self.shape: tuple[int, int] = (int(u8.shape[0]), int(u8.shape[1]))
        self.size = int(u8.size)
        self.table = _level_values(u8)

    @classmethod
    def build(cls, pred: np.ndarray, gt: np.ndarray) -> _Pair:
        u8, mask = _as_pred(pred), _as_gt(gt)
        if u8.shape != mask.shape:
            raise ValueError(
                f"shape mismatch between prediction {u8.shape} and ground truth {mask.shape}"
            )
        return cls(np.ascontiguousarray(u8), np.ascontiguousarray(mask))

    @cached_property
    def pred(self) -> np.ndarray:
        """The normalised prediction, identical to the reference's array."""
        return cv2.LUT(self.u8, self.table)

    @cached_property
    def mean(self) -> float:
        """``np.mean`` of the normalised prediction, summed in the reference's order.

        The adaptive threshold compares pixels with ``2 * mean``, so it must be the very same
        double, not merely a close one.
        """
        return float(np.mean(self.pred))

    @cached_property
    def hist(self) -> np.ndarray:
        """Pixel counts per (gt, level), shape (2, 256): row 0 background, row 1 object."""
        quads = self.__dict__.get("quadrants")
        if quads is not None:
            return quads[1].sum(axis=0)
        h, w = self.shape
        return kernels.joint_histograms(self.u8, self.gt, h, w)[0]

    @cached_property
    def n_fg(self) -> int:
        return int(np.count_nonzero(self.gt))

    @cached_property
    def quadrants(self) -> tuple[tuple[int, int], np.ndarray]:
        """The S-measure split point (MATLAB indexing) and per-quadrant histograms (4, 2, 256)."""
        h, w = self.shape
        n, sum_y, sum_x = kernels.gt_moments(self.gt)
        if n == 0:
            cy, cx = int(np.round(h / 2)), int(np.round(w / 2))
        else:
            # Integer sums then one division: the same double as argwhere(gt).mean(axis=0).
            cy, cx = int(np.round(sum_y / n)), int(np.round(sum_x / n))
        cy, cx = cy + 1, cx + 1
        return (cy, cx), kernels.joint_histograms(self.u8, self.gt, cy, cx)


def _quadrant_regions(h: int, w: int, cy: int, cx: int) -> tuple[tuple[slice, slice], ...]:
    """Top-left, top-right, bottom-left, bottom-right, split before row ``cy`` / column ``cx``."""
    return (
        (slice(0, cy), slice(0, cx)),
        (slice(0, cy), slice(cx, w)),
        (slice(cy, h), slice(0, cx)),
        (slice(cy, h), slice(cx, w)),
    )


# ---------------------------------------------------------------------------------------------
# MAE


_LEVEL_INTS: Final = np.arange(256, dtype=np.int64)


def _mae_from_sums(lo: int, hi: int, n_fg: int, sum_bg: int, sum_fg: int, size: int) -> float:
    """MAE from integer level sums: ``(sum_bg (l - lo) + sum_fg (hi - l)) / (hi - lo) / n``.

    The reference stretches each level to ``(l - lo) / (hi - lo)`` (no stretch for a constant
    map) and averages ``|pred - gt|``; summing exact integers first and dividing last gives that
    mean to the last few units in the last place.
    """
    n_bg = size - n_fg
    if lo == hi:
        return float((sum_bg + (255 * n_fg - sum_fg)) / 255 / size)
    return float(((sum_bg - lo * n_bg) + (hi * n_fg - sum_fg)) / (hi - lo) / size)


def _mae(p: _Pair) -> float:
    bg, fg = p.hist
    present = np.flatnonzero(bg + fg)
    lo, hi = int(present[0]), int(present[-1])
    n_fg = int(fg.sum())
    return _mae_from_sums(lo, hi, n_fg, int(bg @ _LEVEL_INTS), int(fg @ _LEVEL_INTS), p.size)


def mae(pred: np.ndarray, gt: np.ndarray) -> float:
    """Mean absolute error between the normalised prediction and the binary ground truth.

    On its own it needs no histogram: with levels ``l`` stretched from ``[lo, hi]`` it is
    ``(sum_bg (l - lo) + sum_fg (hi - l)) / (hi - lo) / n``, from integer sums of one pass.
    """
    u8, gt = np.asarray(pred), np.asarray(gt)
    plain = u8.dtype == np.uint8 and gt.dtype in (np.uint8, np.bool_)
    if not plain or u8.shape != gt.shape or u8.ndim != 2 or u8.size == 0:
        return _mae(_Pair.build(pred, gt))  # conversions, and the errors that explain a misuse
    above = 128 if gt.dtype == np.uint8 else 0
    return _mae_from_sums(*kernels.abs_error_sums(u8, gt.view(np.uint8), above), u8.size)


# ---------------------------------------------------------------------------------------------
# S-measure


def _s_object(counts: np.ndarray, values: np.ndarray) -> float:
    """``2 m / (m^2 + 1 + std + eps)`` of the pixels described by a histogram (std with ddof 1)."""
    n = int(counts.sum())
    mean = float(counts @ values) / n
    if n > 1:
        d = values - mean
        std = float(np.sqrt((counts @ (d * d)) / (n - 1)))
    else:
        std = 0.0
    return 2 * mean / (mean * mean + 1 + std + EPS)


def _ssim(p: _Pair, hist: np.ndarray, region: tuple[slice, slice]) -> float:
    """The reference's quadrant SSIM from the quadrant's (gt, level) histogram.

    The reference returns exactly 1 or 0 when its numerator is exactly zero, which happens
    whenever the gt is constant in the quadrant; then the outcome hinges on whether its
    ``np.mean`` of a constant prediction reproduces that constant exactly, so that one case is
    decided on the same slice with the same call.
    """
    bg, fg = hist
    counts = bg + fg
    n = int(counts.sum())
    if n == 0:
        return float("nan")  # the reference takes the mean of an empty quadrant
    k = int(fg.sum())
    present = np.flatnonzero(counts)
    pred_constant = present.size == 1
    if k == 0 or k == n:
        # alpha == 0 exactly; beta == 0 iff the prediction has zero variance too.
        if not pred_constant:
            return 0.0
        c = float(p.table[present[0]])
        if c == 0.0:
            return 1.0
        return 1.0 if float(np.mean(p.pred[region])) == c else 0.0
    if pred_constant:
        # Zero (or a rounding residue of order 1e-30 in the reference) over a positive beta.
        return 0.0
    t = p.table
    x = float(counts @ t) / n
    y = k / n
    denom = n - 1 + EPS
    d = t - x
    sigma_x = float(counts @ (d * d)) / denom
    sigma_y = (k * (1 - y) ** 2 + (n - k) * y * y) / denom
    sigma_xy = (float(fg @ d) * (1 - y) + float(bg @ d) * (0 - y)) / denom
    alpha = 4 * x * y * sigma_xy
    beta = (x * x + y * y) * (sigma_x + sigma_y)
    if alpha != 0:
        return alpha / (beta + EPS)
    return 0.0  # beta > 0: the gt varies in this quadrant


def _s_measure(p: _Pair, alpha: float = 0.5) -> float:
    k = p.n_fg
    if k == 0:
        return 1 - p.mean
    if k == p.size:
        return p.mean
    (cy, cx), hists = p.quadrants  # before ``hist``, which then sums these
    bg, fg = p.hist
    ratio = k / p.size
    fg_score = _s_object(fg, p.table) * ratio
    bg_score = _s_object(bg, 1 - p.table) * (1 - ratio)
    object_score = fg_score + bg_score

    h, w = p.shape
    area = h * w
    w_lt = cx * cy / area
    w_rt = cy * (w - cx) / area
    w_lb = (h - cy) * cx / area
    w_rb = 1 - w_lt - w_rt - w_lb
    regions = _quadrant_regions(h, w, cy, cx)
    scores = [_ssim(p, hists[i], regions[i]) for i in range(4)]
    region_score = scores[0] * w_lt + scores[1] * w_rt + scores[2] * w_lb + scores[3] * w_rb
    return float(np.maximum(0, object_score * alpha + region_score * (1 - alpha)))


def s_measure(pred: np.ndarray, gt: np.ndarray, alpha: float = 0.5) -> float:
    """Structure measure (Fan et al., ICCV 2017): object- and region-aware similarity.

    Like the reference it is NaN when the gt centroid rounds onto the last row or column, where
    one quadrant is empty.
    """
    return _s_measure(_Pair.build(pred, gt), alpha)


# ---------------------------------------------------------------------------------------------
# Weighted F-measure


def _weighted_f_measure(p: _Pair, beta2: float = 1.0) -> float:
    k = p.n_fg
    if k == 0:
        return 0.0
    fg_err, bg_err = kernels.weighted_f_errors(
        p.u8, p.gt, p.table, _IMPORTANCE, _LN_HALF_FIFTH, _OFF_DY, _OFF_DX, _GAUSS
    )
    tp = k - fg_err
    recall = 1 - fg_err / k
    precision = tp / (tp + bg_err + EPS)
    return (1 + beta2) * recall * precision / (recall + beta2 * precision + EPS)


def weighted_f_measure(pred: np.ndarray, gt: np.ndarray, beta2: float = 1.0) -> float:
    """Weighted F-measure (Margolin et al., CVPR 2014); 0 for an empty ground truth."""
    return _weighted_f_measure(_Pair.build(pred, gt), beta2)


# ---------------------------------------------------------------------------------------------
# F-measure and E-measure curves


def _threshold_counts(p: _Pair) -> tuple[np.ndarray, np.ndarray]:
    """Object and background pixels at or above each of the 256 thresholds (255 down to 0).

    The reference re-quantises the normalised prediction with ``(pred * 255).astype(uint8)``;
    the same truncation on the level table maps the joint histogram onto those bins.
    """
    quant = (p.table * 255).astype(np.uint8)
    bg, fg = p.hist
    fg_hist = np.bincount(quant, weights=fg, minlength=256).astype(np.int64)
    bg_hist = np.bincount(quant, weights=bg, minlength=256).astype(np.int64)
    return np.cumsum(fg_hist[::-1]), np.cumsum(bg_hist[::-1])


def _adaptive_threshold(p: _Pair) -> float:
    """``min(2 * mean(pred), 1)`` as the reference decides it, mostly without its mean.

    The mean from the histogram differs from the reference's ``np.mean`` by rounding only
    (orders of magnitude below 1e-10), and the threshold only matters through which levels
    reach it; so the exact mean over the image is taken only when a present level lies that
    close to the threshold.
    """
    counts = p.hist.sum(axis=0)
    twice = 2 * float(counts @ p.table) / p.size
    if np.any(np.abs(p.table[counts > 0] - twice) <= _MEAN_SLACK):
        twice = 2 * p.mean
    return min(twice, 1.0)


def _adaptive_counts(p: _Pair) -> tuple[int, int]:
    """Object and background pixels with ``pred >= min(2 * mean(pred), 1)``."""
    selected = p.table >= _adaptive_threshold(p)
    bg, fg = p.hist
    return int(fg[selected].sum()), int(bg[selected].sum())


def _f_measure(p: _Pair, beta2: float = 0.3) -> FMeasure:
    k = p.n_fg
    inter, fp = _adaptive_counts(p)
    if inter == 0:
        adaptive = 0.0
    else:
        pre = inter / (inter + fp)
        rec = inter / k
        adaptive = (1 + beta2) * pre * rec / (beta2 * pre + rec)
    tps, fps = _threshold_counts(p)
    ps = tps + fps
    ps[ps == 0] = 1
    precision = tps / ps
    recall = tps / max(k, 1)
    numerator = (1 + beta2) * precision * recall
    denominator = np.where(numerator == 0, 1, beta2 * precision + recall)
    return FMeasure(numerator / denominator, float(adaptive), precision, recall)


def f_measure(pred: np.ndarray, gt: np.ndarray, beta2: float = 0.3) -> FMeasure:
    """F-measure curve over 256 thresholds and the adaptive F (threshold ``2 * mean``)."""
    return _f_measure(_Pair.build(pred, gt), beta2)


def _enhanced_sum(
    tp: int | np.ndarray, fp: int | np.ndarray, n_fg: int, size: int
) -> float | np.ndarray:
    """Sum of the enhanced alignment matrix of a binarised prediction, from its counts.

    Scalars for one threshold or arrays for all 256, with the reference's operation order.
    """
    pred_fg = tp + fp
    pred_bg = size - pred_fg
    if n_fg == 0:
        return pred_bg
    if n_fg == size:
        return pred_fg
    fn = n_fg - tp
    tn = pred_bg - fn
    mean_pred = pred_fg / size
    mean_gt = n_fg / size
    pred_hi, pred_lo = 1 - mean_pred, 0 - mean_pred
    gt_hi, gt_lo = 1 - mean_gt, 0 - mean_gt
    total = 0
    for count, a, b in ((tp, pred_hi, gt_hi), (fp, pred_hi, gt_lo), (fn, pred_lo, gt_hi)):
        align = 2 * (a * b) / (a**2 + b**2 + EPS)
        total = total + (align + 1) ** 2 / 4 * count
    align = 2 * (pred_lo * gt_lo) / (pred_lo**2 + gt_lo**2 + EPS)
    return total + (align + 1) ** 2 / 4 * tn


def _e_measure(p: _Pair) -> EMeasure:
    k, size = p.n_fg, p.size
    tp, fp = _adaptive_counts(p)
    adaptive = _enhanced_sum(tp, fp, k, size) / (size - 1 + EPS)
    tps, fps = _threshold_counts(p)
    curve = _enhanced_sum(tps, fps, k, size) / (size - 1 + EPS)
    return EMeasure(np.asarray(curve, dtype=np.float64), float(adaptive))


def e_measure(pred: np.ndarray, gt: np.ndarray) -> EMeasure:
    """E-measure curve over 256 thresholds and the adaptive E (Fan et al., IJCAI 2018)."""
    return _e_measure(_Pair.build(pred, gt))


# ---------------------------------------------------------------------------------------------


def _image_metrics(p: _Pair, with_e: bool = True) -> ImageMetrics:
    sm = _s_measure(p)  # first: its quadrant histograms also give the joint histogram
    return ImageMetrics(
        mae=_mae(p),
        sm=sm,
        wfm=_weighted_f_measure(p),
        fm=_f_measure(p),
        em=_e_measure(p) if with_e else None,
    )


def image_metrics(pred: np.ndarray, gt: np.ndarray, *, with_e: bool = True) -> ImageMetrics:
    """All metrics of one pair, sharing the normalisation and histograms between them.

    ``with_e=False`` leaves out the E-measure (``em`` is then None), e.g. to compare like for
    like with a tool that computes only MAE, S, wF and F.
    """
    return _image_metrics(_Pair.build(pred, gt), with_e)
