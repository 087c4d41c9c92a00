"""Paraphrase matching for a trained text tower: new wordings land where the templates are.

Why: the shipped model's decoder learnt the meaning of a prompt from the base templates only
("the yellow banana", "the part of the mug you hold"). Its text tower maps other wordings of
the same referent ("could you hand me the banana, please?") somewhere the decoder has never
been, and the masks get worse (held-out wordings scored 0.10 Sm below the templates). Training
the image side again on new wordings costs CPU-hours; this step only moves the text tower,
in minutes, and leaves the decoder as it is.

The teacher is the text tower as it stands (frozen embeddings, computed once). For a referent
in a scene, its *target* is the centroid of the teacher's embeddings of every template prompt
that refers to it there, rescaled to the members' mean norm (FiLM is linear in the embedding,
so the decoder sees the average modulation of the wordings it knows). The student is the same
tower, trained on rich-grammar wordings (training pool only, :mod:`services.world.grammar`):

- **match**: the wording's embedding regresses onto its referent's target (squared error
  relative to the target's norm);
- **contrast**: InfoNCE between wordings and the targets in the batch: one referent's wordings
  close together, different referents apart (targets of the same kind, colour and part in
  other scenes are not counted as negatives);
- **anchor**: template prompts (and the base negatives) keep the teacher's embedding, so what
  the model did with templates it still does.

With a *null* embedding (:func:`find_null_embedding`: one the decoder answers with an empty map
on every view), prompts about things outside the catalogue ("the laptop") also regress onto it,
so that the servo is not sent after a false mask.

The held-out pool of the grammar is never trained on; :func:`paraphrase_scores` reports it.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from services.segmenter.train.text_warmup import ReferentVocab, text_tower_parameters

Tokenize = Callable[[Sequence[str]], torch.Tensor]
"""A backbone's ``tokenize``: prompts to (B, context_length) tokens."""


@dataclass(frozen=True)
class ParaphraseItem:
    """One wording of a referent, with the template prompts that refer to it in its scene."""

    wording: str
    templates: tuple[str, ...]
    label: tuple[int, int, int]  # kind, colour, part (ReferentVocab indices)


def sample_paraphrases(
    n: int,
    seed: int,
    *,
    wording: str = "train",
    per_scene: int = 6,
    vocab: ReferentVocab | None = None,
) -> list[ParaphraseItem]:
    """``n`` (wording, templates) pairs from random scenes, half object-oriented and half
    affordance-enriched, worded from the rich grammar's ``wording`` pool ("train" or
    "heldout"; held-out items take the test protocol's decoration, without typos)."""
    from services.world import grammar as G
    from services.world.catalogue import get_kind
    from services.world.prompts import affordance_prompts, object_prompts
    from services.world.rich_prompts import rich_object_prompt, rich_part_prompt
    from services.world.scene import sample_scene

    G.check_wording(wording)  # type: ignore[arg-type]
    if n < 1 or per_scene < 1:
        raise ValueError(f"need n >= 1 and per_scene >= 1, got {n}, {per_scene}")
    vocab = vocab or ReferentVocab.from_world()
    deco = G.TRAIN_DECORATION if wording == "train" else G.TEST_DECORATION
    rng = np.random.default_rng([0x9A4A, seed])
    out: list[ParaphraseItem] = []
    while len(out) < n:
        scene = sample_scene(rng)
        for _ in range(per_scene):
            obj = scene.objects[int(rng.integers(len(scene.objects)))]
            if rng.random() < 0.5:
                part = None
                text = rich_object_prompt(obj, scene, rng, wording=wording, deco=deco)  # type: ignore[arg-type]
                templates = object_prompts(obj, scene)
            else:
                parts = list(get_kind(obj.kind).part_names)
                part = parts[int(rng.integers(len(parts)))]
                text = rich_part_prompt(obj, part, scene, rng, wording=wording, deco=deco)  # type: ignore[arg-type]
                templates = affordance_prompts(obj, part, scene)
            if text is None or not templates:
                continue
            label = vocab.encode(obj.kind, obj.colour, part)
            out.append(ParaphraseItem(text, tuple(templates), label))
            if len(out) == n:
                break
    return out


def sample_absent_wordings(n: int, seed: int, *, wording: str = "train") -> list[str]:
    """``n`` prompts for things outside the catalogue (absent from every scene), half in the
    base object templates and half in the rich grammar's ``wording`` pool."""
    from services.world import grammar as G
    from services.world.rich_prompts import outside_catalogue_prompt

    G.check_wording(wording)  # type: ignore[arg-type]
    rng = np.random.default_rng([0xAB5E, seed])
    return [
        outside_catalogue_prompt(rng, wording=wording, templates=i % 2 == 0)  # type: ignore[arg-type]
        for i in range(n)
    ]


@dataclass(frozen=True)
class NullEmbedding:
    """A text embedding for which the decoder draws nothing, on views it was not fitted on."""

    embedding: torch.Tensor  # (E,)
    empty_fraction: float  # held-out views whose map stays below 0.5 everywhere
    max_probability: float  # the highest pixel over those views


def find_null_embedding(
    model: nn.Module,
    images: torch.Tensor,
    init: torch.Tensor,
    *,
    steps: int = 120,
    lr: float = 0.05,
    batch_size: int = 16,
    seed: int = 0,
) -> NullEmbedding:
    """Fit one embedding that makes ``model``'s decoder output an empty map on ``images``
    (CLIP-normalised, (N, 3, H, W)); the last quarter of the views only scores it.

    Why: the decoder was trained to draw empty maps for negatives, but no text embedding
    the tower produces is one it answers with "nothing" everywhere. This finds one, so that
    prompts about things outside the catalogue can be taught to land on it.
    """
    if images.shape[0] < 4:
        raise ValueError(
            f"need at least 4 views to fit and score a null embedding, got {images.shape[0]}"
        )
    device = next(model.parameters()).device
    images = images.to(device)
    n_fit = images.shape[0] - images.shape[0] // 4
    grid = model.backbone.grid_for(images.shape[2], images.shape[3])  # type: ignore[attr-defined]
    with torch.no_grad():
        feats = model.backbone.forward_tokens(images, model.taps)  # type: ignore[attr-defined]
    e = init.detach().clone().float().to(device).reshape(1, -1).requires_grad_(True)
    opt = torch.optim.Adam([e], lr=lr)
    gen = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        idx = torch.randint(n_fit, (min(batch_size, n_fit),), generator=gen).to(device)
        logits = model.decode(images[idx], [f[idx] for f in feats], grid, e.expand(len(idx), -1))  # type: ignore[attr-defined]
        loss = sum(F.softplus(lg).mean() for lg in logits)
        opt.zero_grad(set_to_none=True)
        loss.backward()  # type: ignore[union-attr]
        opt.step()
    with torch.no_grad():
        rest = slice(n_fit, None)
        out = model.decode(
            images[rest], [f[rest] for f in feats], grid, e.expand(images.shape[0] - n_fit, -1)
        )  # type: ignore[attr-defined]
        peak = torch.sigmoid(out[-1]).amax(dim=(1, 2, 3))
    return NullEmbedding(e.detach()[0], float((peak < 0.5).float().mean()), float(peak.max()))


def _embed(
    clip: nn.Module, tokenize: Tokenize, prompts: Sequence[str], batch: int = 1024
) -> torch.Tensor:
    device = next(clip.parameters()).device
    outs = []
    for i in range(0, len(prompts), batch):
        outs.append(clip.encode_text(tokenize(list(prompts[i : i + batch])).to(device)).float())
    return torch.cat(outs) if outs else torch.zeros(0)


@torch.no_grad()
def referent_targets(
    clip: nn.Module, tokenize: Tokenize, items: Sequence[ParaphraseItem]
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """(len(items), E) targets, and the teacher embedding of every template used."""
    texts = sorted({t for it in items for t in it.templates})
    emb = _embed(clip, tokenize, texts)
    table = {t: emb[i] for i, t in enumerate(texts)}
    rows = []
    for it in items:
        members = torch.stack([table[t] for t in it.templates])
        c = members.mean(0)
        rows.append(c * (members.norm(dim=-1).mean() / c.norm().clamp_min(1e-8)))
    return torch.stack(rows), table


def relative_error(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Per-row squared distance relative to the target's squared norm."""
    return (pred - target).pow(2).sum(-1) / target.pow(2).sum(-1).clamp_min(1e-8)


def contrastive_loss(
    pred: torch.Tensor, targets: torch.Tensor, labels: torch.Tensor, temperature: float
) -> torch.Tensor:
    """InfoNCE of each wording against the batch's targets; same-label targets other than its
    own are left out of the negatives (they are the same referent kind in another scene)."""
    z = F.normalize(pred, dim=-1)
    t = F.normalize(targets, dim=-1)
    logits = z @ t.T / temperature
    same = (labels[:, None, :] == labels[None, :, :]).all(-1)
    eye = torch.eye(len(z), dtype=torch.bool, device=z.device)
    logits = logits.masked_fill(same & ~eye, float("-inf"))
    return F.cross_entropy(logits, torch.arange(len(z), device=z.device))


@dataclass(frozen=True)
class ParaphraseScores:
    """How well wordings land on their referents' targets (lower error, higher top-1 better)."""

    n: int
    relative_error: float  # mean over wordings of |e - target|^2 / |target|^2
    top1: float  # nearest target (cosine, among distinct referents of the pool) is its own
    template_drift: float  # mean relative error of templates against the teacher's embedding
    absent_to_null: float | None = None  # held-out absent wordings: relative error to the null


@torch.no_grad()
def paraphrase_scores(
    clip: nn.Module,
    tokenize: Tokenize,
    items: Sequence[ParaphraseItem],
    targets: torch.Tensor,
    table: dict[str, torch.Tensor],
    absent: Sequence[str] = (),
    null: torch.Tensor | None = None,
) -> ParaphraseScores:
    was = clip.training
    clip.eval()
    try:
        e = _embed(clip, tokenize, [it.wording for it in items])
        err = float(relative_error(e, targets).mean())
        labels = torch.tensor([it.label for it in items])
        sim = F.normalize(e, dim=-1) @ F.normalize(targets, dim=-1).T
        same = (labels[:, None, :] == labels[None, :, :]).all(-1)
        same.fill_diagonal_(False)
        sim = sim.masked_fill(same, float("-inf"))
        top1 = float((sim.argmax(-1) == torch.arange(len(items))).float().mean())
        texts = sorted(table)[:: max(1, len(table) // 2048)]
        t_emb = _embed(clip, tokenize, texts)
        drift = float(relative_error(t_emb, torch.stack([table[t] for t in texts])).mean())
        to_null = None
        if null is not None and absent:
            a = _embed(clip, tokenize, absent)
            to_null = float(relative_error(a, null.to(a).expand_as(a)).mean())
    finally:
        clip.train(was)
    return ParaphraseScores(len(items), err, top1, drift, to_null)


@dataclass(frozen=True)
class ParaphraseResult:
    steps: int
    loss: float
    before: ParaphraseScores  # the teacher, on the held-out pool
    after: ParaphraseScores  # the student, on the held-out pool
    train_after: ParaphraseScores  # the student, on its own training pool


def match_paraphrases(
    model: nn.Module,
    *,
    steps: int,
    batch_size: int = 256,
    lr: float = 3e-4,
    pool_size: int = 16384,
    heldout_size: int = 2048,
    temperature: float = 0.1,
    contrast_weight: float = 0.2,
    anchor_weight: float = 1.0,
    null: torch.Tensor | None = None,
    absent_size: int = 4096,
    absent_weight: float = 1.0,
    seed: int = 0,
    progress: bool = True,
) -> ParaphraseResult:
    """Train ``model.backbone``'s text tower for ``steps`` steps as the module docstring says.

    Only text-tower parameters change (whatever their ``requires_grad``, restored afterwards).
    With ``null`` (:func:`find_null_embedding`), prompts about things outside the catalogue
    (training pool) also regress onto it, weighted by ``absent_weight``.
    """
    from tqdm.auto import tqdm

    if steps < 1:
        raise ValueError(f"paraphrase matching needs steps >= 1, got {steps}")
    backbone = model.backbone  # type: ignore[attr-defined]
    clip = backbone.clip
    tokenize = backbone.tokenize
    device = next(clip.parameters()).device
    vocab = ReferentVocab.from_world()
    clip.eval()
    train = sample_paraphrases(pool_size, seed, vocab=vocab)
    held = sample_paraphrases(heldout_size, seed + 1_000_003, wording="heldout", vocab=vocab)
    targets, table = referent_targets(clip, tokenize, train)
    h_targets, h_table = referent_targets(clip, tokenize, held)
    absent_tok = None
    held_absent: list[str] = []
    if null is not None:
        null = null.detach().float().to(device)
        absent_tok = tokenize(sample_absent_wordings(absent_size, seed)).to(device)
        held_absent = sample_absent_wordings(
            max(64, heldout_size // 4), seed + 1, wording="heldout"
        )
    before = paraphrase_scores(clip, tokenize, held, h_targets, h_table, held_absent, null)
    anchors = sorted(table)
    anchor_emb = torch.stack([table[t] for t in anchors]).to(device)
    anchor_tok = tokenize(anchors).to(device)
    tokens = tokenize([it.wording for it in train]).to(device)
    labels = torch.tensor([it.label for it in train], device=device)
    targets = targets.to(device)

    params = list(text_tower_parameters(clip))
    was = [p.requires_grad for p in params]
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=0.1)
    gen = torch.Generator().manual_seed(seed)
    loss_value = math.nan
    try:
        clip.train()
        bar = tqdm(range(steps), desc="paraphrase matching", disable=not progress, leave=False)
        for _ in bar:
            idx = torch.randint(len(train), (batch_size,), generator=gen).to(device)
            a_idx = torch.randint(len(anchors), (batch_size,), generator=gen).to(device)
            e = clip.encode_text(tokens[idx]).float()
            match = relative_error(e, targets[idx]).mean()
            contrast = contrastive_loss(e, targets[idx], labels[idx], temperature)
            anchor = relative_error(clip.encode_text(anchor_tok[a_idx]).float(), anchor_emb[a_idx])
            loss = match + contrast_weight * contrast + anchor_weight * anchor.mean()
            if absent_tok is not None and null is not None:
                n_idx = torch.randint(len(absent_tok), (batch_size // 4,), generator=gen).to(device)
                a_e = clip.encode_text(absent_tok[n_idx]).float()
                loss = loss + absent_weight * relative_error(a_e, null.expand_as(a_e)).mean()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_value = float(loss.detach())
            bar.set_postfix(loss=f"{loss_value:.3f}", match=f"{float(match.detach()):.3f}")
    finally:
        for p, r in zip(params, was, strict=True):
            p.requires_grad_(r)
        clip.eval()
    after = paraphrase_scores(clip, tokenize, held, h_targets, h_table, held_absent, null)
    k = min(heldout_size, len(train))
    train_after = paraphrase_scores(clip, tokenize, train[:k], targets[:k].cpu(), table)
    return ParaphraseResult(steps, loss_value, before, after, train_after)


def _null_for(model: nn.Module, views: int, seed: int, progress: bool) -> NullEmbedding:
    """Render ``views`` training-distribution views and fit the null embedding on them."""
    from services.segmenter.data.spec import open_dataset
    from services.segmenter.data.torch_dataset import normalise

    cfg = model.config  # type: ignore[attr-defined]
    h, w = cfg.native_size
    data = open_dataset(
        f"workspace:seed={10_000 + seed},n={views},size={h}", train=True, progress=progress
    )
    imgs = np.stack([data[i].image for i in range(views)])
    x = torch.from_numpy(imgs).permute(0, 3, 1, 2).float() / 255.0
    if x.shape[2:] != (h, w):
        x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False)
    x = normalise(x, cfg.mean, cfg.std)
    backbone = model.backbone  # type: ignore[attr-defined]
    with torch.no_grad():
        init = backbone.clip.encode_text(backbone.tokenize(sample_absent_wordings(64, seed))).mean(
            0
        )
    return find_null_embedding(model, x, init, seed=seed)


def run_train_text_command(args: argparse.Namespace) -> int:
    """The handler of ``promptservo train-text``: a checkpoint in, a checkpoint out."""
    from services.cli import CliError
    from services.segmenter.train.export import save_model_folder
    from services.segmenter.train.stage import open_stage, stage_extra

    src, out, model, extra = open_stage(args)
    if not hasattr(model, "backbone") or not hasattr(model.backbone, "clip"):
        raise CliError(f"{src} has no CLIP text tower to train")
    null = None
    if args.absent_null:
        null = _null_for(model, args.null_views, args.seed, progress=not args.quiet)
        print(
            f"null embedding: {null.empty_fraction:.0%} of {args.null_views // 4} held-back "
            f"views empty (highest pixel {null.max_probability:.4f})"
        )
    try:
        result = match_paraphrases(
            model,
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            pool_size=args.pool,
            heldout_size=args.heldout,
            temperature=args.temperature,
            contrast_weight=args.contrast_weight,
            anchor_weight=args.anchor_weight,
            null=None if null is None else null.embedding,
            absent_weight=args.absent_weight,
            seed=args.seed,
            progress=not args.quiet,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    extra = stage_extra(
        extra, args, src, stage="train-text", key="paraphrase", report=dataclasses.asdict(result)
    )
    if null is not None:
        extra["paraphrase"]["null"] = {
            "empty_fraction": null.empty_fraction,
            "max_probability": null.max_probability,
        }
    save_model_folder(model, out, extra=extra, dtype="float32")  # type: ignore[arg-type]
    (out / "paraphrase.json").write_text(json.dumps(dataclasses.asdict(result), indent=2) + "\n")
    b, a = result.before, result.after
    if a.absent_to_null is not None:
        print(
            f"held-out absent-object wordings: distance to the null embedding "
            f"{b.absent_to_null:.3f} -> {a.absent_to_null:.3f}"
        )
    print(
        f"held-out wordings ({a.n}): distance to their referent {b.relative_error:.3f} -> "
        f"{a.relative_error:.3f}, nearest referent right {b.top1:.3f} -> {a.top1:.3f}; "
        f"templates moved {a.template_drift:.4f} (relative); wrote {out}"
    )
    return 0
