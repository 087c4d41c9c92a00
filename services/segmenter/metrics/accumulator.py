"""Dataset-level aggregation, exactly as PySODMetrics' ``get_results`` followed by max / mean.

The curve metrics are averaged over images first and the max and mean are then taken of the
averaged curve (so maxF is not the mean of per-image maxima); adaptive scores, MAE, S and wF are
plain means of per-image values.
"""

from __future__ import annotations

import numpy as np

from services.segmenter.metrics.sod import N_THRESHOLDS, ImageMetrics, _image_metrics, _Pair

RESULT_KEYS: tuple[str, ...] = (
    "n",
    "mae",
    "sm",
    "wfm",
    "maxf",
    "meanf",
    "adpf",
    "maxe",
    "meane",
    "adpe",
)
"""Keys of :meth:`SODMetrics.results`, in the paper's column order after ``n``."""


class SODMetrics:
    """Accumulates the salient-object metrics of a dataset, one image pair per :meth:`step`.

    Per-image scalars are kept (their mean is then summed in the same order as the reference's
    ``np.mean``); curves are summed as they come, which is the order ``np.mean(axis=0)`` adds
    them in, so the averaged curves are the reference's doubles.
    """

    def __init__(self) -> None:
        self._mae: list[float] = []
        self._sm: list[float] = []
        self._wfm: list[float] = []
        self._adpf: list[float] = []
        self._adpe: list[float] = []
        self._fm_sum = np.zeros(N_THRESHOLDS)
        self._em_sum = np.zeros(N_THRESHOLDS)
        self._p_sum = np.zeros(N_THRESHOLDS)
        self._r_sum = np.zeros(N_THRESHOLDS)

    def __len__(self) -> int:
        return len(self._mae)

    def step(self, pred: np.ndarray, gt: np.ndarray) -> ImageMetrics:
        """Score one pair and add it to the dataset; returns that image's metrics.

        ``pred``: uint8 map (or float probabilities in [0, 1], converted by
        :func:`~services.segmenter.metrics.to_uint8`); ``gt``: uint8 (> 128 is object) or bool.
        """
        metrics = _image_metrics(_Pair.build(pred, gt))
        self.add(metrics)
        return metrics

    def add(self, m: ImageMetrics) -> None:
        """Add an already computed image (e.g. from a worker process); it needs its E-measure."""
        if m.em is None:
            raise ValueError("image metrics without the E-measure cannot be aggregated")
        self._mae.append(m.mae)
        self._sm.append(m.sm)
        self._wfm.append(m.wfm)
        self._adpf.append(m.fm.adaptive)
        self._adpe.append(m.em.adaptive)
        self._fm_sum += m.fm.curve
        self._em_sum += m.em.curve
        self._p_sum += m.fm.precision
        self._r_sum += m.fm.recall

    def curves(self) -> dict[str, np.ndarray]:
        """Dataset-averaged curves over the 256 thresholds (255 down to 0): fm, em, precision,
        recall."""
        n = self._require_images()
        return {
            "fm": self._fm_sum / n,
            "em": self._em_sum / n,
            "precision": self._p_sum / n,
            "recall": self._r_sum / n,
        }

    def results(self) -> dict[str, float]:
        """n, mae, sm, wfm, maxf, meanf, adpf, maxe, meane, adpe as Python numbers."""
        n = self._require_images()
        curves = self.curves()
        return {
            "n": n,
            "mae": _mean(self._mae),
            "sm": _mean(self._sm),
            "wfm": _mean(self._wfm),
            "maxf": float(curves["fm"].max()),
            "meanf": float(curves["fm"].mean()),
            "adpf": _mean(self._adpf),
            "maxe": float(curves["em"].max()),
            "meane": float(curves["em"].mean()),
            "adpe": _mean(self._adpe),
        }

    def _require_images(self) -> int:
        if not self._mae:
            raise ValueError("no image pairs were scored: call step(pred, gt) at least once")
        return len(self._mae)


def _mean(values: list[float]) -> float:
    return float(np.mean(np.array(values, dtype=np.float64)))
