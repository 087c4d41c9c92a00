"""The one sample type every loader yields, and the seeding rule they share.

All datasets here are plain indexable sequences of :class:`Sample` (numpy only, no torch), so
the evaluator, the trainer and the tests can use any of them the same way. Randomness is never
kept as mutable state: every access derives its own generator from (seed, epoch, index), which
makes a sample reproducible in isolation and safe under multi-process data loading (workers
would otherwise each copy one shared generator and draw the same "random" prompts).
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol, get_args, runtime_checkable

import numpy as np

SampleKind = Literal["object", "affordance", "negative"]
KINDS: tuple[SampleKind, ...] = get_args(SampleKind)

#: The kinds the paper's test protocol scores for each image/referent, in index order.
TEST_PAIR_KINDS: tuple[SampleKind, SampleKind] = ("object", "affordance")


@dataclass(frozen=True, eq=False)
class Sample:
    """One (image, prompt, mask) triple.

    ``kind`` says which prompt family produced ``prompt``: object-oriented, affordance-enriched,
    or a negative (a prompt that refers to nothing in the image, so the mask is empty).
    ``source_id`` names the image/referent; the two test-protocol samples of one referent share
    it, so an evaluator can pair them.
    """

    image: np.ndarray
    mask: np.ndarray
    prompt: str
    kind: SampleKind
    source_id: str

    def __post_init__(self) -> None:
        img, mask = self.image, self.mask
        if not (isinstance(img, np.ndarray) and img.dtype == np.uint8 and img.ndim == 3):
            raise ValueError(
                f"Sample {self.source_id!r}: image must be a uint8 HxWx3 array, got "
                f"{getattr(img, 'dtype', type(img))} {getattr(img, 'shape', '')}"
            )
        if img.shape[2] != 3:
            raise ValueError(f"Sample {self.source_id!r}: image needs 3 channels, not {img.shape}")
        if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_):
            raise ValueError(
                f"Sample {self.source_id!r}: mask must be a bool array, got "
                f"{getattr(mask, 'dtype', type(mask))}"
            )
        if mask.shape != img.shape[:2]:
            raise ValueError(
                f"Sample {self.source_id!r}: mask shape {mask.shape} != image shape {img.shape[:2]}"
            )
        if self.kind not in KINDS:
            raise ValueError(f"Sample {self.source_id!r}: kind {self.kind!r} not in {KINDS}")
        if not self.prompt.strip():
            raise ValueError(f"Sample {self.source_id!r}: empty prompt")
        if self.kind == "negative" and mask.any():
            raise ValueError(f"Sample {self.source_id!r}: a negative sample's mask must be empty")


@runtime_checkable
class SampleDataset(Protocol):
    """What every loader offers: ``len``, integer indexing, and a training-epoch setter."""

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> Sample: ...

    def set_epoch(self, epoch: int) -> None: ...


def _salt(name: str) -> int:
    """A stable 32-bit number for a dataset name (Python's ``hash`` is randomised per run)."""
    return int.from_bytes(hashlib.blake2b(name.encode(), digest_size=4).digest(), "little")


def access_rng(name: str, seed: int, epoch: int, index: int) -> np.random.Generator:
    """The generator for one access: a pure function of (dataset name, seed, epoch, index)."""
    for label, value in (("seed", seed), ("epoch", epoch), ("index", index)):
        if value < 0:
            raise ValueError(f"{label} must be >= 0 to seed a generator, got {value}")
    return np.random.default_rng([_salt(name), seed, epoch, index])


def check_index(index: int, length: int, what: str) -> int:
    """Normalise a possibly negative index, raising ``IndexError`` like a list would."""
    i = int(index)
    if i < 0:
        i += length
    if not 0 <= i < length:
        raise IndexError(f"{what}: index {index} out of range for length {length}")
    return i


def pick(rng: np.random.Generator, options: Sequence[str]) -> str:
    """One element of a non-empty sequence, uniformly."""
    if not options:
        raise ValueError("cannot pick from an empty sequence")
    return options[int(rng.integers(len(options)))]
