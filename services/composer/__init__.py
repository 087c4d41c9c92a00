"""The composer room: probability map -> principal point/line (PCA) -> stacked geometric
constraint errors for the servo (paper §III-C), plus an overlay to see them.

Pure numpy; opencv is imported only for the largest-component option and by the overlay, which is
exported lazily.
"""

from __future__ import annotations

import importlib
from typing import Any

from services.composer.constraints import (
    CONSTRAINTS,
    Composition,
    Heuristics,
    Keypoints,
    compose,
    compose_features,
)
from services.composer.features import Features, TargetNotFound, extract_features

__all__ = [
    "CONSTRAINTS",
    "Composition",
    "Features",
    "Heuristics",
    "Keypoints",
    "TargetNotFound",
    "compose",
    "compose_features",
    "draw_overlay",
    "extract_features",
]


def __getattr__(name: str) -> Any:
    if name == "draw_overlay":
        return importlib.import_module("services.composer.overlay").draw_overlay
    raise AttributeError(f"module 'services.composer' has no attribute {name!r}")
