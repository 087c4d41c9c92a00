"""Referent warm-up of the text tower: a stand-in for CLIP's pretraining on a from-scratch model.

Why: without pretrained CLIP weights the segmentation loss barely shapes the text tower. The
first shipped model embedded "the yellow banana", "the tennis ball" and "the lemon" at cosine
similarity 1.0 and so segmented every object in view whatever the prompt said. Before
segmentation training, this step teaches the text tower to tell referents apart from text
alone: linear heads on the projected text embedding predict the referent's kind, colour and
part from prompts that the world's own prompt sampler writes for random scenes. It renders no
images, so it costs a minute on a CPU. The heads are thrown away afterwards; only the text
tower keeps what it learned (and :func:`freeze_text_tower` can hold it fixed during
segmentation training).

Labels the text cannot determine ("the red object" may be a knife or a mug) are kept: the
cross-entropy then learns the posterior over referents, which is exactly the information the
embedding should carry.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

WHOLE = "whole"
"""The part label of an object-oriented prompt (the whole object)."""

TEXT_TOWER = (
    "token_embedding",
    "positional_embedding",
    "transformer",
    "ln_final",
    "text_projection",
)
"""Top-level attribute names of open_clip's ``CLIP`` that make up the text tower."""


@dataclass(frozen=True)
class ReferentVocab:
    """The label sets of the three heads, in a fixed (sorted) order."""

    kinds: tuple[str, ...]
    colours: tuple[str, ...]
    parts: tuple[str, ...]

    @classmethod
    def from_world(cls) -> ReferentVocab:
        from services.world.catalogue import KINDS

        colours = sorted({c for k in KINDS.values() for c in k.colours})
        parts = sorted({p.name for k in KINDS.values() for p in k.parts} | {WHOLE})
        return cls(tuple(sorted(KINDS)), tuple(colours), tuple(parts))

    def encode(self, kind: str, colour: str, part: str | None) -> tuple[int, int, int]:
        return (
            self.kinds.index(kind),
            self.colours.index(colour),
            self.parts.index(part or WHOLE),
        )


@dataclass(frozen=True)
class PromptPool:
    """Prompts with their referents' (kind, colour, part) labels, as index arrays."""

    prompts: tuple[str, ...]
    labels: np.ndarray  # (N, 3) int64: kind, colour, part

    def __len__(self) -> int:
        return len(self.prompts)


def sample_prompt_pool(
    n: int, seed: int, vocab: ReferentVocab, prompts_per_scene: int = 16
) -> PromptPool:
    """``n`` positive training prompts from random scenes, as the workspace data draws them."""
    from services.world.prompts import sample_training_prompt
    from services.world.scene import sample_scene

    if n < 1 or prompts_per_scene < 1:
        raise ValueError(f"need n >= 1 and prompts_per_scene >= 1, got {n}, {prompts_per_scene}")
    rng = np.random.default_rng([0x7E47, seed])
    prompts: list[str] = []
    labels: list[tuple[int, int, int]] = []
    while len(prompts) < n:
        scene = sample_scene(rng)
        by_id = {o.id: o for o in scene.objects}
        for _ in range(prompts_per_scene):
            ps = sample_training_prompt(scene, rng, 0.0)
            if ps.referent is None:
                continue
            obj = by_id[ps.referent.object_id]
            prompts.append(ps.prompt)
            labels.append(vocab.encode(obj.kind, obj.colour, ps.referent.part))
            if len(prompts) == n:
                break
    return PromptPool(tuple(prompts), np.asarray(labels, dtype=np.int64))


class ReferentHeads(nn.Module):
    """Linear kind / colour / part classifiers on the (normalised) text embedding."""

    def __init__(self, embed_dim: int, vocab: ReferentVocab) -> None:
        super().__init__()
        self.kind = nn.Linear(embed_dim, len(vocab.kinds))
        self.colour = nn.Linear(embed_dim, len(vocab.colours))
        self.part = nn.Linear(embed_dim, len(vocab.parts))

    def forward(self, embedding: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        # Normalised like CLIP's similarity, scaled so the heads can reach confident logits.
        z = F.normalize(embedding.float(), dim=-1) * embedding.shape[-1] ** 0.5
        return self.kind(z), self.colour(z), self.part(z)


def referent_loss(
    logits: Sequence[torch.Tensor], labels: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Summed cross-entropy of the three heads, and per-head accuracy (3,)."""
    loss = sum(F.cross_entropy(lg, labels[:, i]) for i, lg in enumerate(logits))
    acc = torch.stack(
        [(lg.argmax(-1) == labels[:, i]).float().mean() for i, lg in enumerate(logits)]
    )
    return loss, acc  # type: ignore[return-value]


def text_tower_parameters(clip: nn.Module) -> Iterator[nn.Parameter]:
    """The parameters of open_clip CLIP's text tower (not the image tower, not logit_scale)."""
    for name, p in clip.named_parameters():
        if name.split(".", 1)[0] in TEXT_TOWER:
            yield p


def freeze_image_tower(backbone: nn.Module) -> int:
    """Stop training everything in the backbone but the text tower (the image tower, its
    positional embedding, the logit scale); returns how many parameters were frozen.

    For a language-side fine-tune on a CPU: the image tower's backward pass is most of a step,
    and new wordings need only the text tower, FiLM and decoder to move."""
    text = {id(p) for p in text_tower_parameters(backbone.clip)}
    n = 0
    for p in backbone.parameters():
        if id(p) not in text:
            p.requires_grad_(False)
            n += p.numel()
    return n


def freeze_text_tower(clip: nn.Module) -> int:
    """Stop training the text tower; returns how many parameters were frozen."""
    n = 0
    for p in text_tower_parameters(clip):
        p.requires_grad_(False)
        n += p.numel()
    return n


@dataclass(frozen=True)
class WarmupResult:
    steps: int
    loss: float
    accuracy: tuple[float, float, float]  # kind, colour, part, on held-out prompts
    mean_cosine: float  # mean off-diagonal cosine of held-out embeddings (lower: more spread)


def warmup_text_tower(
    model: nn.Module,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 1e-3,
    pool_size: int = 8192,
    seed: int = 0,
    progress: bool = True,
) -> WarmupResult:
    """Train ``model.backbone``'s text tower on referent classification for ``steps`` steps.

    ``model`` is a :class:`~services.segmenter.model.base.SegmentationModel`. The text tower's
    parameters are trained whatever their ``requires_grad`` (and restored afterwards).
    """
    from tqdm.auto import tqdm

    if steps < 1:
        raise ValueError(f"text warm-up needs steps >= 1, got {steps}")
    backbone = model.backbone  # type: ignore[attr-defined]
    clip = backbone.clip
    device = next(clip.parameters()).device
    vocab = ReferentVocab.from_world()
    train = sample_prompt_pool(pool_size, seed, vocab)
    held = sample_prompt_pool(max(64, pool_size // 16), seed + 1_000_003, vocab)
    heads = ReferentHeads(backbone.embed_dim, vocab).to(device)
    params = list(text_tower_parameters(clip))
    was = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    tokens = backbone.tokenize(list(train.prompts)).to(device)
    labels = torch.from_numpy(train.labels).to(device)
    opt = torch.optim.AdamW([*params, *heads.parameters()], lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    gen = torch.Generator().manual_seed(seed)

    def embed(tok: torch.Tensor) -> torch.Tensor:
        # encode_text only tracks gradients for a fine-tuned backbone; call the tower directly.
        return clip.encode_text(tok)

    loss_value = float("nan")
    try:
        clip.train()
        bar = tqdm(range(steps), desc="text warm-up", disable=not progress, leave=False)
        for _ in bar:
            idx = torch.randint(len(train), (batch_size,), generator=gen).to(device)
            loss, acc = referent_loss(heads(embed(tokens[idx])), labels[idx])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_value = float(loss.detach())
            bar.set_postfix(loss=f"{loss_value:.3f}", kind=f"{float(acc[0]):.2f}")
        clip.eval()
        with torch.no_grad():
            e = embed(backbone.tokenize(list(held.prompts)).to(device))
            _, acc = referent_loss(heads(e), torch.from_numpy(held.labels).to(device))
            z = F.normalize(e.float(), dim=-1)
            sim = z @ z.T
            k = sim.shape[0]
            mean_cos = float((sim.sum() - sim.diagonal().sum()) / (k * k - k))
    finally:
        for p, r in zip(params, was, strict=True):
            p.requires_grad_(r)
    return WarmupResult(
        steps=steps,
        loss=loss_value,
        accuracy=tuple(float(a) for a in acc.tolist()),  # type: ignore[arg-type]
        mean_cosine=mean_cos,
    )
