"""Training of the CLIPUNetr family: ``promptservo train`` and its pieces.

- :mod:`.config` the recipe (:class:`TrainConfig`), recorded in every checkpoint;
- :mod:`.schedule` AdamW + cosine annealing (the paper's CLIPSeg recipe);
- :mod:`.losses` a faster, numerically equal HybridLoss for CPU training;
- :mod:`.sampling` deterministic, resumable, rank-sharded batches;
- :mod:`.distributed` torchrun / DistributedDataParallel helpers;
- :mod:`.curves` the CSV log and the training-curve PNG;
- :mod:`.loop` the loop itself (:func:`train`) and the command handler.

Importing this package is light; torch is imported by the submodules that need it.
"""

from __future__ import annotations

from services.segmenter.train.config import TrainConfig

__all__ = ["TrainConfig"]
