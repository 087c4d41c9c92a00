"""The segmenter's data layer: PhraseCut, UMD and procedural workspace samples, one type.

Every loader yields :class:`Sample` (uint8 RGB image, bool mask, prompt, kind, source id) and
is opened from a spec string (``open_dataset("umd:/data/umd,split=test", train=False)``).
Only :mod:`.torch_dataset` imports torch; the workspace loader imports the simulator's world
package when first used. Exports are lazy so importing this package stays light.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "Sample": "services.segmenter.data.sample",
    "SampleKind": "services.segmenter.data.sample",
    "SampleDataset": "services.segmenter.data.sample",
    "KINDS": "services.segmenter.data.sample",
    "TEST_PAIR_KINDS": "services.segmenter.data.sample",
    "DataSpec": "services.segmenter.data.spec",
    "WorkspaceSpec": "services.segmenter.data.spec",
    "PhraseCutSpec": "services.segmenter.data.spec",
    "UMDSpec": "services.segmenter.data.spec",
    "SpecError": "services.segmenter.data.spec",
    "parse_spec": "services.segmenter.data.spec",
    "format_spec": "services.segmenter.data.spec",
    "open_dataset": "services.segmenter.data.spec",
    "PhraseCutDataset": "services.segmenter.data.phrasecut",
    "UMDDataset": "services.segmenter.data.umd",
    "WorkspaceDataset": "services.segmenter.data.workspace",
    "SegmentationDataset": "services.segmenter.data.torch_dataset",
    "Augment": "services.segmenter.data.torch_dataset",
    "Batch": "services.segmenter.data.torch_dataset",
    "collate": "services.segmenter.data.torch_dataset",
}

__all__ = sorted(_LAZY)


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'services.segmenter.data' has no attribute {name!r}")
    return getattr(importlib.import_module(module), name)
