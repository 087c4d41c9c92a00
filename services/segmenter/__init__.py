"""The segmenter room: the CLIPUNetr model family, its hybrid loss, the salient-object metrics,
inference, training and evaluation.

Exports are lazy so that ``services.segmenter.metrics`` (numpy only) never imports torch.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "build_model": "services.segmenter.model",
    "list_models": "services.segmenter.model",
    "list_backbones": "services.segmenter.model",
    "Segmenter": "services.segmenter.inference",
    "HybridLoss": "services.segmenter.loss",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'services.segmenter' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
