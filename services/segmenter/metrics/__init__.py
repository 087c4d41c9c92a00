"""Salient-object metrics (MAE, S, weighted F, F and E curves) matching PySODMetrics 1.6.2.

numpy, OpenCV and numba (compiled loops, cached on disk) only: importing this package never
imports torch.
"""

from services.segmenter.metrics.accumulator import RESULT_KEYS, SODMetrics
from services.segmenter.metrics.report import COLUMNS, format_table
from services.segmenter.metrics.sod import (
    EPS,
    N_THRESHOLDS,
    EMeasure,
    FMeasure,
    ImageMetrics,
    e_measure,
    f_measure,
    image_metrics,
    mae,
    normalize,
    s_measure,
    to_uint8,
    weighted_f_measure,
)

__all__ = [
    "COLUMNS",
    "EPS",
    "N_THRESHOLDS",
    "RESULT_KEYS",
    "EMeasure",
    "FMeasure",
    "ImageMetrics",
    "SODMetrics",
    "e_measure",
    "f_measure",
    "format_table",
    "image_metrics",
    "mae",
    "normalize",
    "s_measure",
    "to_uint8",
    "weighted_f_measure",
]
