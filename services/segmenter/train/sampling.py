"""Deterministic, resumable, rank-sharded micro-batches for step-based training.

Training is counted in optimiser steps, not epochs. Micro-batch ``m`` of a rank is a pure
function of (seed, m, rank, world size): epoch ``m // batches_per_epoch`` is shuffled by a
``DistributedSampler`` seeded with ``seed`` and ``set_epoch(epoch)``, and the rank takes its
shard. A resumed run therefore starts at micro-batch ``step * accum`` and sees exactly the
samples an uninterrupted run would have, without touching the data it skips.

Each index carries its epoch, ``(epoch, i)``, and :class:`EpochIndexed` sets the wrapped
dataset's epoch before fetching, so prompt sampling and augmentation are reseeded per epoch
even inside DataLoader worker processes (which hold their own copies of the dataset).
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

from torch.utils.data import Dataset, DistributedSampler, Sampler


class EpochIndexed(Dataset):
    """``dataset[(epoch, i)]``: calls ``set_epoch(epoch)`` when it changes, then ``dataset[i]``."""

    def __init__(self, dataset: Any) -> None:
        self.dataset = dataset
        self._epoch: int | None = None

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]) -> Any:
        epoch, index = key
        if epoch != self._epoch:
            set_epoch = getattr(self.dataset, "set_epoch", None)
            if set_epoch is not None:
                set_epoch(epoch)
            self._epoch = epoch
        return self.dataset[index]


class _Sized:
    def __init__(self, n: int) -> None:
        self.n = n

    def __len__(self) -> int:
        return self.n


class StepBatchSampler(Sampler[list[tuple[int, int]]]):
    """An endless stream of micro-batches of ``(epoch, index)``, from micro-batch ``start``."""

    def __init__(
        self,
        n: int,
        batch_size: int,
        *,
        seed: int,
        rank: int = 0,
        world_size: int = 1,
        start: int = 0,
        shuffle: bool = True,
    ) -> None:
        per_rank = n // world_size
        if per_rank < batch_size:
            raise ValueError(
                f"the dataset has {n} samples: too few for {world_size} process(es) x batch "
                f"{batch_size}; use a larger dataset (n=) or a smaller --batch-size"
            )
        self.batch_size = batch_size
        self.start = start
        self.batches_per_epoch = per_rank // batch_size
        self._sampler = DistributedSampler(
            _Sized(n),  # type: ignore[arg-type]
            num_replicas=world_size,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=True,
        )
        self._cached: tuple[int, list[int]] | None = None

    def epoch_indices(self, epoch: int) -> list[int]:
        """This rank's sample order for ``epoch``."""
        if self._cached is None or self._cached[0] != epoch:
            self._sampler.set_epoch(epoch)
            self._cached = (epoch, list(iter(self._sampler)))
        return self._cached[1]

    def batch(self, micro: int) -> list[tuple[int, int]]:
        """Micro-batch number ``micro`` (0-based, counted from the start of training)."""
        epoch, b = divmod(micro, self.batches_per_epoch)
        idx = self.epoch_indices(epoch)[b * self.batch_size : (b + 1) * self.batch_size]
        return [(epoch, i) for i in idx]

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        micro = self.start
        while True:
            yield self.batch(micro)
            micro += 1

    def __len__(self) -> int:
        # Endless; DataLoader only asks for len() when one calls len(loader).
        return 2**62
