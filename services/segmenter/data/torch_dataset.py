"""Samples -> model tensors: resize, CLIP normalisation, tokens, light train-time augmentation.

The only module of the data package that imports torch. It wraps any dataset of ``Sample`` s
(PhraseCut, UMD, workspace), so the loaders stay numpy-only and testable without torch.

Augmentation is deterministic per (seed, epoch, index), like the loaders' prompt sampling.
A horizontal flip mirrors "left" and "right": by default the prompt's left/right words are
swapped so the mask stays correct (``flip_lr_prompts="swap"``); ``"skip"`` leaves such
samples unflipped instead.

Dense supervision: with ``prompts_per_view=K`` each item holds one image and K prompts about it
(tokens (K, L), masks (K, 1, H, W)), drawn by the wrapped dataset's ``prompt_group``; the batch
then carries B images and B*K prompts, and the training loop runs the image tower once per
image for all K (:class:`~services.segmenter.train.loop.LogitsModule`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from services.segmenter.data.sample import Sample, SampleDataset, access_rng, check_index
from services.segmenter.data.templates import has_left_right, swap_left_right

Tokenizer = Callable[[Sequence[str]], Any]
"""Maps a list of prompts to (B, L) integer tokens (torch or numpy), e.g. a model's
``tokenize``."""


@dataclass(frozen=True)
class Augment:
    """Train-time augmentation. Colour jitter factors are drawn from [1 - x, 1 + x]."""

    hflip: float = 0.5
    brightness: float = 0.1
    contrast: float = 0.1
    saturation: float = 0.1
    flip_lr_prompts: Literal["swap", "skip"] = "swap"

    def __post_init__(self) -> None:
        if not 0.0 <= self.hflip <= 1.0:
            raise ValueError(f"hflip is a probability in [0, 1], got {self.hflip}")
        for name in ("brightness", "contrast", "saturation"):
            value = getattr(self, name)
            if not 0.0 <= value < 1.0:
                raise ValueError(f"{name} jitter must lie in [0, 1), got {value}")
        if self.flip_lr_prompts not in ("swap", "skip"):
            raise ValueError(
                f"flip_lr_prompts must be 'swap' or 'skip', not {self.flip_lr_prompts}"
            )


class Item(NamedTuple):
    image: torch.Tensor  # (3, H, W) float32, normalised
    tokens: torch.Tensor  # (L,) int64
    mask: torch.Tensor  # (1, H, W) float32 in {0, 1}
    kind: str


class Batch(NamedTuple):
    images: torch.Tensor  # (B, 3, H, W) float32
    tokens: torch.Tensor  # (B*K, L) int64, K = per_view prompts per image
    masks: torch.Tensor  # (B*K, 1, H, W) float32
    kinds: list[str]
    per_view: int = 1


def _size_hw(size: int | tuple[int, int]) -> tuple[int, int]:
    h, w = (size, size) if isinstance(size, int) else size
    if h < 1 or w < 1:
        raise ValueError(f"input size must be positive, got {size}")
    return int(h), int(w)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """uint8 HxWx3 -> float32 (3, h, w) in [0, 1], bilinear (antialiased when shrinking)."""
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)[None].float() / 255.0
    if tuple(x.shape[-2:]) != size:
        shrink = x.shape[-2] > size[0] or x.shape[-1] > size[1]
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=shrink)
    return x[0].clamp_(0.0, 1.0)


def resize_mask(mask: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """bool HxW -> float32 (1, h, w) in {0, 1}: area average (nearest when growing), > 0.5."""
    m = torch.from_numpy(np.ascontiguousarray(mask)).float()[None, None]
    if tuple(m.shape[-2:]) != size:
        shrink = m.shape[-2] > size[0] or m.shape[-1] > size[1]
        m = F.interpolate(m, size=size, mode="area" if shrink else "nearest")
    return (m[0] > 0.5).float()


def normalise(image: torch.Tensor, mean: Sequence[float], std: Sequence[float]) -> torch.Tensor:
    """(3, H, W) in [0, 1] -> CLIP-normalised ``(x - mean) / std`` per channel."""
    if len(mean) != 3 or len(std) != 3:
        raise ValueError(f"mean and std need 3 values each, got {mean} and {std}")
    if min(std) <= 0:
        raise ValueError(f"std must be positive, got {std}")
    m = torch.tensor(mean, dtype=torch.float32).view(3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(3, 1, 1)
    return (image - m) / s


def colour_jitter(image: torch.Tensor, aug: Augment, rng: np.random.Generator) -> torch.Tensor:
    """Brightness, contrast and saturation jitter on a (3, H, W) [0, 1] image."""

    def factor(x: float) -> float:
        return float(rng.uniform(1.0 - x, 1.0 + x)) if x > 0 else 1.0

    b, c, s = factor(aug.brightness), factor(aug.contrast), factor(aug.saturation)
    out = image * b
    out = (out - out.mean()) * c + out.mean()
    grey = (0.299 * out[0] + 0.587 * out[1] + 0.114 * out[2])[None]
    out = (out - grey) * s + grey
    return out.clamp_(0.0, 1.0)


class SegmentationDataset(Dataset[Item]):
    """A torch ``Dataset`` over a dataset of ``Sample`` s, producing model-ready tensors."""

    name = "torch-wrapper"

    def __init__(
        self,
        samples: SampleDataset | Sequence[Sample],
        *,
        size: int | tuple[int, int],
        mean: Sequence[float],
        std: Sequence[float],
        tokenizer: Tokenizer,
        augment: Augment | None = None,
        seed: int = 0,
        prompts_per_view: int = 1,
    ) -> None:
        if prompts_per_view < 1:
            raise ValueError(f"prompts_per_view must be >= 1, got {prompts_per_view}")
        if prompts_per_view > 1 and not hasattr(samples, "prompt_group"):
            raise ValueError(
                f"prompts_per_view={prompts_per_view} needs a dataset with prompt_group(index, "
                f"count) (the workspace); {type(samples).__name__} has none"
            )
        self.prompts_per_view = int(prompts_per_view)
        self.samples = samples
        self.size = _size_hw(size)
        self.mean, self.std = tuple(float(v) for v in mean), tuple(float(v) for v in std)
        normalise(torch.zeros(3, 1, 1), self.mean, self.std)  # validate once, early
        self.tokenizer = tokenizer
        self.augment = augment
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.samples)

    def set_epoch(self, epoch: int) -> None:
        """Reseed augmentation and the wrapped dataset's prompt sampling for a new epoch."""
        self.epoch = int(epoch)
        set_inner = getattr(self.samples, "set_epoch", None)
        if set_inner is not None:
            set_inner(self.epoch)

    def tokenize(self, prompt: str) -> torch.Tensor:
        tokens = self.tokenizer([prompt])
        t = tokens if isinstance(tokens, torch.Tensor) else torch.as_tensor(np.asarray(tokens))
        if t.ndim != 2 or t.shape[0] != 1:
            raise ValueError(
                f"tokenizer must map a list of n prompts to (n, L) tokens; got {tuple(t.shape)}"
            )
        return t[0].long()

    def __getitem__(self, index: int) -> Item:
        i = check_index(index, len(self), "SegmentationDataset")
        if self.prompts_per_view > 1:
            draw = self.samples.prompt_group  # type: ignore[union-attr]
            group = list(draw(i, self.prompts_per_view))
        else:
            group = [self.samples[i]]
        image = group[0].image
        masks = [s.mask for s in group]
        prompts = [s.prompt for s in group]
        x: torch.Tensor
        aug = self.augment
        if aug is None:
            x = resize_image(image, self.size)
        else:
            rng = access_rng(self.name, self.seed, self.epoch, i)
            if rng.random() < aug.hflip:
                lr = [has_left_right(p) for p in prompts]
                if not (any(lr) and aug.flip_lr_prompts == "skip"):
                    image = image[:, ::-1]
                    masks = [m[:, ::-1] for m in masks]
                    prompts = [
                        swap_left_right(p) if f else p for p, f in zip(prompts, lr, strict=True)
                    ]
            x = colour_jitter(resize_image(image, self.size), aug, rng)
        if self.prompts_per_view == 1:
            return Item(
                image=normalise(x, self.mean, self.std),
                tokens=self.tokenize(prompts[0]),
                mask=resize_mask(masks[0], self.size),
                kind=group[0].kind,
            )
        return Item(
            image=normalise(x, self.mean, self.std),
            tokens=torch.stack([self.tokenize(p) for p in prompts]),
            mask=torch.stack([resize_mask(m, self.size) for m in masks]),
            kind=",".join(s.kind for s in group),
        )


def collate(items: Sequence[Item]) -> Batch:
    """Stack items into a batch (use as a ``DataLoader``'s ``collate_fn``); items of K prompts
    per image (2-D tokens) give B images and B*K prompts, image-major."""
    if not items:
        raise ValueError("cannot collate an empty batch")
    lengths = {int(it.tokens.shape[-1]) for it in items}
    if len(lengths) != 1:
        raise ValueError(f"token lengths differ within a batch: {sorted(lengths)}")
    dims = {it.tokens.ndim for it in items}
    if dims == {2}:
        per_view = {int(it.tokens.shape[0]) for it in items}
        if len(per_view) != 1:
            raise ValueError(f"prompts per image differ within a batch: {sorted(per_view)}")
        return Batch(
            images=torch.stack([it.image for it in items]),
            tokens=torch.cat([it.tokens for it in items]).long(),
            masks=torch.cat([it.mask for it in items]),
            kinds=[k for it in items for k in it.kind.split(",")],
            per_view=per_view.pop(),
        )
    if dims != {1}:
        raise ValueError("items mix single prompts and prompt groups")
    return Batch(
        images=torch.stack([it.image for it in items]),
        tokens=torch.stack([it.tokens for it in items]).long(),
        masks=torch.stack([it.mask for it in items]),
        kinds=[it.kind for it in items],
    )
