"""Training a presence head on a frozen model: is the prompt's referent in view at all?

Why: the decoder answers every prompt with some mask, and for a prompt about a thing that is
not on the table it is non-empty about two times in three (model card, "absent objects"); the
servo would chase it. A :class:`~services.segmenter.model.blocks.PresenceHead` reads the same
FiLM-ed tokens as the decoder and says "absent" where no patch matches. Everything else stays
frozen, so the maps of a prompt the head lets through are exactly the old ones, and training
costs one image forward per view (the tokens are computed once and reused for every prompt
and step): minutes on a CPU.

Labels come from the data spec's own prompt sampler: with ``p_negative`` a prompt is about a
kind that is not in the scene (``grammar=rich`` adds things outside the catalogue). The
threshold is chosen on a separate validation set (``absent=1`` test views): the highest one
that still passes ``keep`` of the present prompts whose ungated map is non-empty, which bounds
what the gate can cost the servo.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

#: A map is non-empty when a pixel reaches this probability (``evaluate.is_empty``).
EMPTY_THRESHOLD = 0.5


@dataclass(frozen=True)
class PresenceScores:
    """How a presence gate at ``threshold`` splits a labelled set of prompts."""

    threshold: float
    n_present: int
    n_absent: int
    absent_rejected: float  # absent prompts the gate empties (the right answer)
    present_kept: float  # present prompts it lets through
    kept_of_nonempty: float  # of the present prompts whose ungated map was non-empty
    absent_empty_ungated: float  # absent prompts whose map was empty without the gate
    absent_empty_gated: float  # with it: gate or map says empty
    present_nonempty_ungated: float
    present_nonempty_gated: float


def choose_threshold(
    probability: np.ndarray, present: np.ndarray, nonempty: np.ndarray, keep: float
) -> float:
    """The highest threshold that passes at least ``keep`` of the present prompts whose ungated
    map is non-empty (the gate only costs those); 0.5 when there are none."""
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep must be in (0, 1], got {keep}")
    cand = np.sort(np.asarray(probability, np.float64)[np.asarray(present) & np.asarray(nonempty)])
    if cand.size == 0:
        return 0.5
    # passing p >= cand[i] keeps cand.size - i of them; take the largest i that keeps enough
    i = int(math.floor(cand.size * (1.0 - keep) + 1e-9))
    return float(min(cand[min(i, cand.size - 1)], 1.0))


def presence_scores(
    probability: np.ndarray, present: np.ndarray, nonempty: np.ndarray, threshold: float
) -> PresenceScores:
    """Rates of the gate at ``threshold`` (``nonempty``: the ungated map reaches 0.5)."""
    p = np.asarray(probability, np.float64)
    pos, ne = np.asarray(present, bool), np.asarray(nonempty, bool)
    if pos.all() or not pos.any():
        raise ValueError("scoring a presence gate needs both present and absent prompts")
    gate = p >= threshold

    def rate(x: np.ndarray) -> float:
        return float(x.mean()) if x.size else math.nan

    return PresenceScores(
        threshold=float(threshold),
        n_present=int(pos.sum()),
        n_absent=int((~pos).sum()),
        absent_rejected=rate(~gate[~pos]),
        present_kept=rate(gate[pos]),
        kept_of_nonempty=rate(gate[pos & ne]),
        absent_empty_ungated=rate(~ne[~pos]),
        absent_empty_gated=rate(~(ne & gate)[~pos]),
        present_nonempty_ungated=rate(ne[pos]),
        present_nonempty_gated=rate((ne & gate)[pos]),
    )


def _images(samples: Sequence[Any], size: tuple[int, int], mean, std) -> torch.Tensor:
    """Normalised (B, 3, H, W) at ``size``; each image resized on its own (real datasets mix
    sizes), as the ``Segmenter`` does."""
    batch = []
    for s in samples:
        x = torch.from_numpy(np.ascontiguousarray(s.image)).permute(2, 0, 1)[None].float() / 255.0
        if tuple(x.shape[2:]) != tuple(size):
            x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
        batch.append(x)
    x = torch.cat(batch)
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - m) / s


@dataclass
class _Features:
    tokens: torch.Tensor  # (V, 1+N, D) float16, last tap, one per view
    view: torch.Tensor  # (S,) view of each sample
    prompt: torch.Tensor  # (S,) index into embeddings
    present: torch.Tensor  # (S,) 1.0 present, 0.0 absent
    embeddings: torch.Tensor  # (P, E) text embeddings of the distinct prompts
    nonempty: torch.Tensor | None = None  # (S,) ungated map reaches 0.5 (validation only)


@torch.no_grad()
def collect_features(
    model: Any,
    data: Any,
    *,
    views: int,
    prompts_per_view: int,
    train: bool,
    batch_size: int = 16,
    progress: bool = True,
    desc: str = "presence features",
) -> _Features:
    """Last-tap tokens of ``views`` views of ``data`` and their prompts' labels.

    ``train``: a training dataset, whose epoch e draws prompt e of each view (the image is the
    same); else a test dataset whose consecutive samples share views (``per_view``), scored
    with the ungated fused map too (for the threshold and the report).
    """
    cfg = model.config
    size = cfg.native_size
    backbone = model.backbone
    tokens, view_of, prompt_of, labels, nonempty = [], [], [], [], []
    cache: dict[str, torch.Tensor] = {}  # prompt -> text embedding, each encoded once

    def embed(prompts: list[str]) -> torch.Tensor:
        new = [p for p in dict.fromkeys(prompts) if p not in cache]
        for i in range(0, len(new), 256):
            chunk = new[i : i + 256]
            emb = model.encode_text(model.tokenize(chunk).to(model.device)).float()
            cache.update(zip(chunk, emb, strict=True))
        return torch.stack([cache[p] for p in prompts])

    prompt_index: dict[str, int] = {}
    per_view = 1 if train else int(getattr(data, "per_view", 1))
    n_views = min(views, len(data) // per_view)
    if n_views < 1:
        raise ValueError("the presence data has no views")
    bar = tqdm(range(0, n_views, batch_size), desc=desc, disable=not progress, leave=False)
    for start in bar:
        ks = list(range(start, min(n_views, start + batch_size)))
        groups: list[list[Any]] = []
        if train:
            for e in range(prompts_per_view):
                data.set_epoch(e)
                groups.append([data[k] for k in ks])
            data.set_epoch(0)
            images = groups[0]
        else:
            groups = [[data[k * per_view + j] for k in ks] for j in range(per_view)]
            images = groups[0]
        x = _images(images, size, cfg.mean, cfg.std)
        feats = backbone.forward_tokens(x, model.taps)
        base = sum(t.shape[0] for t in tokens)
        tokens.append(feats[-1].to(torch.float16).cpu())
        grid = backbone.grid_for(*size)
        for group in groups:
            prompts = [s.prompt for s in group]
            for p in prompts:
                prompt_index.setdefault(p, len(prompt_index))
            view_of += [base + i for i in range(len(group))]
            prompt_of += [prompt_index[p] for p in prompts]
            labels += [0.0 if s.kind == "negative" else 1.0 for s in group]
            if not train:
                fused = model.decode(x, feats, grid, embed(prompts))[-1]
                nonempty += (fused.amax(dim=(1, 2, 3)) >= 0.0).tolist()  # logit 0 = p 0.5
    emb = embed(list(prompt_index)).cpu()  # in index order
    return _Features(
        torch.cat(tokens),
        torch.tensor(view_of),
        torch.tensor(prompt_of),
        torch.tensor(labels),
        emb,
        torch.tensor(nonempty, dtype=torch.bool) if not train else None,
    )


@torch.no_grad()
def predict_presence(model: Any, feats: _Features, batch_size: int = 512) -> np.ndarray:
    """Presence probabilities of every sample of ``feats``."""
    out = []
    for i in range(0, len(feats.view), batch_size):
        v, p = feats.view[i : i + batch_size], feats.prompt[i : i + batch_size]
        tok = feats.tokens[v].float().to(model.device)
        logits = model.presence_logits_from_tokens(tok, feats.embeddings[p].to(model.device))
        out.append(torch.sigmoid(logits).cpu())
    return torch.cat(out).numpy()


@dataclass(frozen=True)
class PresenceResult:
    steps: int
    final_loss: float
    train_samples: int
    train_present_fraction: float
    val: PresenceScores


def train_presence_head(
    model: Any,
    train: _Features,
    val: _Features,
    *,
    steps: int = 1500,
    batch_size: int = 128,
    lr: float = 2e-3,
    keep: float = 0.975,
    seed: int = 0,
    progress: bool = True,
) -> PresenceResult:
    """Fit ``model.presence`` (everything else frozen) and set its threshold from ``val``."""
    if model.presence is None:
        raise ValueError("attach a head first (model.add_presence_head)")
    if steps < 1 or batch_size < 1:
        raise ValueError("steps and batch_size must be >= 1")
    y = train.present
    pos = float(y.mean())
    if pos in (0.0, 1.0):
        raise ValueError(
            "the presence training data needs present and absent prompts: use a spec with "
            "p_negative between 0 and 1 (e.g. p_negative=0.5)"
        )
    frozen = [(p, p.requires_grad) for p in model.parameters()]
    for p, _ in frozen:
        p.requires_grad_(False)
    head = model.presence
    for p in head.parameters():
        p.requires_grad_(True)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-3)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps)
    gen = torch.Generator().manual_seed(seed)
    # each class weighs half, whatever the spec's p_negative
    w_pos, w_neg = 0.5 / pos, 0.5 / (1.0 - pos)
    loss_value = math.nan
    try:
        head.train()
        bar = tqdm(range(steps), desc="presence head", disable=not progress, leave=False)
        for _ in bar:
            idx = torch.randint(len(y), (batch_size,), generator=gen)
            tok = train.tokens[train.view[idx]].float().to(model.device)
            text = train.embeddings[train.prompt[idx]].to(model.device)
            target = y[idx].to(model.device)
            weight = torch.where(target > 0.5, w_pos, w_neg)
            logits = model.presence_logits_from_tokens(tok, text)
            loss = F.binary_cross_entropy_with_logits(logits, target, weight=weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            loss_value = float(loss.detach())
            bar.set_postfix(loss=f"{loss_value:.4f}")
    finally:
        for p, r in frozen:
            p.requires_grad_(r)
        head.eval()
    prob = predict_presence(model, val)
    present = val.present.numpy() > 0.5
    assert val.nonempty is not None
    nonempty = val.nonempty.numpy()
    threshold = choose_threshold(prob, present, nonempty, keep)
    model.set_presence_threshold(threshold)
    scores = presence_scores(prob, present, nonempty, threshold)
    return PresenceResult(steps, loss_value, len(y), pos, scores)


def run_train_presence_command(args: argparse.Namespace) -> int:
    """The handler of ``promptservo train-presence``: a checkpoint in, one with a head out."""
    from services.cli import CliError
    from services.segmenter.data.spec import open_dataset
    from services.segmenter.train.export import save_model_folder
    from services.segmenter.train.stage import open_stage, stage_extra

    torch.manual_seed(args.seed)  # before loading: the recipe's head init depends on it
    src, out, model, extra = open_stage(args)
    model = model.float()
    if not hasattr(model, "add_presence_head"):
        raise CliError(f"{src}: only clipunetr models take a presence head")
    h, _ = model.config.native_size
    data_spec = args.data or f"workspace:seed=0,n={args.views},size={h},grammar=rich,p_negative=0.5"
    val_spec = args.val or f"workspace:split=test,seed=3,n=100,size={h},absent=1"
    progress = not args.quiet
    try:
        data = open_dataset(
            data_spec, train=True, seed=args.seed, cache=args.cache, progress=progress
        )
        val_data = open_dataset(val_spec, train=False, cache=args.cache, progress=progress)
    except (ValueError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from exc
    if getattr(val_data, "kinds", ()) and "negative" not in val_data.kinds:
        raise CliError(f"--val {val_spec} has no absent-object prompts: add absent=1")
    model.add_presence_head(args.hidden)
    model.eval()
    train_feats = collect_features(
        model,
        data,
        views=args.views,
        prompts_per_view=args.prompts_per_view,
        train=True,
        progress=progress,
        desc="presence features (train)",
    )
    val_feats = collect_features(
        model,
        val_data,
        views=10**9,
        prompts_per_view=1,
        train=False,
        progress=progress,
        desc="presence features (val)",
    )
    try:
        result = train_presence_head(
            model,
            train_feats,
            val_feats,
            steps=args.steps,
            batch_size=args.batch_size,
            lr=args.lr,
            keep=args.keep,
            seed=args.seed,
            progress=progress,
        )
    except ValueError as exc:
        raise CliError(str(exc)) from exc
    payload = dataclasses.asdict(result)
    extra = stage_extra(
        extra,
        args,
        src,
        stage="train-presence",
        key="presence",
        report=payload,
        recipe={"data": data_spec, "val": val_spec},
    )
    save_model_folder(model, out, extra=extra, dtype="float32")
    (out / "presence.json").write_text(json.dumps(payload, indent=2) + "\n")
    v = result.val
    print(
        f"presence head: threshold {v.threshold:.3f} (keeps {args.keep:.1%} of present prompts "
        f"with a non-empty map on --val); absent prompts empty {v.absent_empty_ungated:.1%} -> "
        f"{v.absent_empty_gated:.1%}, present non-empty {v.present_nonempty_ungated:.1%} -> "
        f"{v.present_nonempty_gated:.1%} ({v.n_absent} absent, {v.n_present} present); "
        f"wrote {out}"
    )
    return 0
