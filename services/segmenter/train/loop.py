"""The training loop behind ``promptservo train`` (single process or under torchrun).

One optimiser step = ``accum`` micro-batches of ``batch_size`` per process; gradients are
averaged over micro-batches (each loss is divided by ``accum``) and, under DDP, over ranks,
so ``B x K`` on one process and ``B x K / G`` on G processes follow the same trajectory as one
batch of ``B x K``. Everything random is seeded: model init by ``seed``, samples and
augmentation by (seed, epoch, index), dropout by the torch RNG whose state every checkpoint
keeps, per rank. ``--resume`` reloads model, optimiser, scheduler, AMP scaler, RNG states and
the step from ``OUT/state/latest.pt`` and continues as if never stopped.

Output folder::

    OUT/config.json, OUT/model.safetensors   the model (a checkpoint folder: Segmenter.load)
    OUT/state/step_00000500.pt, latest.pt    full training state (resume)
    OUT/log.csv, OUT/curve.png               the CSV log and the training curves
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import random
import shlex
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.utils.data import DataLoader

from services.segmenter.train import distributed as D
from services.segmenter.train.align import TokenTextAlign, alignment_loss, token_targets
from services.segmenter.train.config import TrainConfig
from services.segmenter.train.curves import CSVLog, plot_curves, read_log
from services.segmenter.train.sampling import EpochIndexed, StepBatchSampler

STATE_DIR = "state"
LATEST = "latest.pt"


class Tokenizer:
    """A picklable tokenizer (DataLoader workers may be spawned, not forked)."""

    def __init__(self, context_length: int) -> None:
        self.context_length = context_length

    def __call__(self, prompts: Sequence[str]) -> torch.Tensor:
        from services.segmenter.model.backbone import _tokenizer

        return _tokenizer(self.context_length)(list(prompts))


class LogitsModule(nn.Module):
    """``forward = model.forward_logits``, so DDP's hooks see the call that makes the loss.

    With K times more prompts than images (dense supervision: image i's prompts are rows
    i*K .. i*K+K-1), the image tower runs once per image and its tapped tokens are repeated for
    the K prompts; the decoder then runs B*K times. Equal to K separate forwards (tested).
    With an ``align`` head, ``forward(..., with_align=True)`` also returns its (B, K, N) logits
    on the last tap's tokens (:mod:`services.segmenter.train.align`).
    """

    def __init__(self, model: nn.Module, align: nn.Module | None = None) -> None:
        super().__init__()
        self.model = model
        self.align = align

    def forward(self, images: torch.Tensor, tokens: torch.Tensor, with_align: bool = False) -> Any:
        b, n = images.shape[0], tokens.shape[0]
        if n % b:
            raise ValueError(f"{n} prompts for {b} images: need a whole number per image")
        if with_align and self.align is None:
            raise ValueError("with_align=True needs an align head")
        if n == b and not with_align:
            return self.model.forward_logits(images, tokens)
        k = n // b
        m = self.model
        grid = m.backbone.grid_for(images.shape[2], images.shape[3])
        feats = m.backbone.forward_tokens(images, m.taps)
        text = m.encode_text(tokens)
        aligned = self.align(feats[-1][:, 1:], text.view(b, k, -1)) if with_align else None
        if k > 1:
            feats = [f.repeat_interleave(k, 0) for f in feats]
            images = images.repeat_interleave(k, 0)
        logits = m.decode(images, feats, grid, text)
        return (logits, aligned) if with_align else logits


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _worker_init(worker_id: int) -> None:
    # torch seeds each worker with base_seed + worker_id; derive numpy/random from it too.
    s = torch.initial_seed() % 2**32
    random.seed(s)
    np.random.seed(s)


def amp_dtype(mode: str, device: torch.device) -> torch.dtype | None:
    """The autocast dtype for ``--amp`` on ``device`` (None: full precision)."""
    if mode == "off":
        return None
    if device.type != "cuda":
        if mode == "auto":
            return None  # CPU autocast is slower than float32 for these small models
        if mode == "fp16":
            raise ValueError("--amp fp16 needs CUDA; use bf16 or off on the CPU")
        return torch.bfloat16
    if mode == "auto":
        return torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
    return torch.bfloat16 if mode == "bf16" else torch.float16


def rng_state() -> dict[str, Any]:
    state = {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
    }
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict[str, Any]) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def latest_state(out: str | Path) -> Path | None:
    path = Path(out) / STATE_DIR / LATEST
    return path if path.is_file() else None


def build_datasets(cfg: TrainConfig, info: D.DistInfo) -> tuple[Any, Any | None]:
    """The train (and validation) ``Sample`` datasets a config names; rank 0 renders first, in
    as many processes as the config has DataLoader workers (the cores a user set aside for data;
    one process renders about 20 views/s at 160 px here, so a 100,000-view GPU set would take
    over an hour in one)."""
    from services.segmenter.data.spec import open_dataset

    def open_one(spec: str, train: bool) -> Any:
        ds = open_dataset(spec, train=train, seed=cfg.seed, cache=cfg.cache, progress=info.is_main)
        prerender = getattr(ds, "prerender", None)
        if prerender is not None:
            if info.is_main:
                prerender(processes=max(1, cfg.workers))
            D.barrier(info)
            if not info.is_main:
                prerender(progress=False)
        return ds

    train = open_one(cfg.data, True)
    val = open_one(cfg.val, False) if cfg.val else None
    return train, val


def aligned_grid(net: nn.Module, images: torch.Tensor) -> tuple[int, int]:
    """The token grid of ``images`` for a (possibly DDP-wrapped) :class:`LogitsModule`."""
    inner = getattr(net, "module", net)
    return tuple(inner.model.backbone.grid_for(images.shape[2], images.shape[3]))


def accumulate_gradients(
    net: nn.Module,
    criterion: nn.Module,
    micro_batches: Sequence[Any],
    device: torch.device,
    dtype: torch.dtype | None = None,
    scaler: torch.amp.GradScaler | None = None,
    distributed: bool = False,
    align_weight: float = 0.0,
) -> dict[str, float]:
    """Forward/backward ``K`` micro-batches into ``.grad`` as the gradient of their mean loss.

    Each loss is divided by K, so the accumulated gradient equals that of one batch made of
    all K (the losses are batch means and the models have no batch statistics). Under DDP the
    all-reduce runs only on the last micro-batch (``no_sync`` before). Returns the mean of
    the loss components over the micro-batches. ``align_weight > 0`` adds that times the
    token-text alignment loss (``net`` needs an align head); it is logged as ``align``.
    """
    k = len(micro_batches)
    sums: dict[str, float] = {}
    for i, batch in enumerate(micro_batches):
        images = batch.images.to(device, non_blocking=True)
        tokens = batch.tokens.to(device, non_blocking=True)
        masks = batch.masks.to(device, non_blocking=True)
        last = i == k - 1
        ctx = net.no_sync() if distributed and not last else contextlib.nullcontext()
        with ctx:
            with torch.autocast(device.type, dtype=dtype, enabled=dtype is not None):
                if align_weight:
                    logits, aligned = net(images, tokens, with_align=True)
                else:
                    logits, aligned = net(images, tokens), None
            loss, parts = criterion(logits, masks)
            if aligned is not None:
                targets = token_targets(masks, aligned_grid(net, images), batch.per_view)
                aux = alignment_loss(aligned, targets)
                loss = loss + align_weight * aux
                parts = {**parts, "loss": loss.detach(), "align": aux.detach()}
            scaled = loss / k
            (scaler.scale(scaled) if scaler is not None else scaled).backward()
        for name, v in parts.items():
            sums[name] = sums.get(name, 0.0) + float(v) / k
    return sums


def _batches(loader: DataLoader) -> Iterator[Any]:
    yield from loader


def train(
    cfg: TrainConfig,
    *,
    train_data: Any | None = None,
    val_data: Any | None = None,
    command: str | None = None,
) -> dict[str, Any]:
    """Train as ``cfg`` says; returns a summary (steps, last losses, output folder, the model).

    ``train_data`` / ``val_data`` (sequences of ``Sample``) replace ``cfg.data`` / ``cfg.val``
    (tests, notebooks); ``cfg.data`` is still recorded in the checkpoint.
    """
    from services.segmenter.data.torch_dataset import Augment, SegmentationDataset, collate
    from services.segmenter.loss import HybridLoss
    from services.segmenter.model import build_model
    from services.segmenter.train.export import save_model_folder
    from services.segmenter.train.schedule import cosine_lr, make_optimizer, make_scheduler

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    info = D.env_info()
    device = D.resolve_device(cfg.device, info)
    info = D.init_distributed(device, info)
    out = Path(cfg.out)
    state_dir = out / STATE_DIR
    if info.is_main:
        state_dir.mkdir(parents=True, exist_ok=True)
    dtype = amp_dtype(cfg.amp, device)

    seed_everything(cfg.seed)
    model = build_model(
        cfg.model,
        cfg.backbone,
        pretrained=cfg.pretrained,
        finetune=cfg.finetune,
        input_size=cfg.input_size,
        **cfg.model_kwargs,
    ).to(device)
    mcfg = model.config
    assert mcfg is not None
    fresh = not (cfg.resume and latest_state(out) is not None)
    if cfg.init and fresh:
        new = init_from_checkpoint(model, cfg.init)
        if info.is_main:
            print(f"--init {cfg.init}: loaded; new (untrained) tensors: {', '.join(new) or 'none'}")
    if cfg.text_warmup and fresh:
        from services.segmenter.train.text_warmup import warmup_text_tower

        result = warmup_text_tower(
            model,
            steps=cfg.text_warmup,
            lr=cfg.text_warmup_lr,
            seed=cfg.seed,
            progress=cfg.progress and info.is_main,
        )
        if info.is_main:
            (out / "text-warmup.json").write_text(json.dumps(dataclasses.asdict(result), indent=2))
            kind, colour, part = result.accuracy
            print(
                f"text warm-up: {result.steps} steps, held-out accuracy kind {kind:.3f} "
                f"colour {colour:.3f} part {part:.3f}, mean cosine {result.mean_cosine:.3f}"
            )
    if cfg.freeze_text:
        from services.segmenter.train.text_warmup import freeze_text_tower

        freeze_text_tower(model.backbone.clip)
    if cfg.freeze_image:
        from services.segmenter.train.text_warmup import freeze_image_tower

        frozen = freeze_image_tower(model.backbone)
        if info.is_main:
            print(f"--freeze-image: {frozen:,} backbone parameters held fixed")
    if train_data is None:
        train_data, val_data = build_datasets(cfg, info)
    elif cfg.val and val_data is None:
        raise ValueError("cfg.val is set but no val_data was given with train_data")

    dataset = SegmentationDataset(
        train_data,
        size=mcfg.native_size,
        mean=mcfg.mean,
        std=mcfg.std,
        tokenizer=Tokenizer(mcfg.context_length),
        augment=Augment() if cfg.augment else None,
        seed=cfg.seed,
        prompts_per_view=cfg.prompts_per_view,
    )
    criterion = HybridLoss(mode=cfg.loss).to(device)
    align = None
    if cfg.align_weight:
        align = TokenTextAlign(model.backbone.width, model.backbone.embed_dim).to(device)
    params = [*model.parameters(), *(align.parameters() if align is not None else ())]
    optimizer = make_optimizer(params, cfg.lr, cfg.weight_decay)
    scheduler = make_scheduler(optimizer, cfg.steps, cfg.lr, cfg.lr_min, cfg.warmup)
    scaler = torch.amp.GradScaler(device.type, enabled=dtype == torch.float16)
    # The backbone's final LN/projection and the CLIP logit scale never reach the loss.
    net = D.wrap(LogitsModule(model, align), device, info, find_unused=cfg.finetune)

    start = 0
    resumed_from = None
    history: list[dict[str, Any]] = []
    if cfg.resume:
        path = latest_state(out)
        if path is None:
            if info.is_main:
                print(f"--resume: no training state under {state_dir}; starting at step 0")
        else:
            state = torch.load(path, map_location="cpu", weights_only=False)
            saved = TrainConfig.from_dict(state["train_config"])
            fixed = ["model", "backbone", "batch_size", "accum", "lr", "lr_min", "warmup"]
            fixed += ["prompts_per_view", "align_weight"]
            if not cfg.reschedule:
                fixed.append("steps")
            for key in fixed:
                if getattr(saved, key) != getattr(cfg, key):
                    hint = " (or --reschedule to change --steps)" if key == "steps" else ""
                    raise ValueError(
                        f"--resume: {path} was trained with {key}={getattr(saved, key)!r}, "
                        f"not {getattr(cfg, key)!r}; pass the same recipe{hint} or a new --out"
                    )
            if int(state["step"]) > cfg.steps:
                raise ValueError(f"--resume: {path} is at step {state['step']} > --steps")
            if state["world_size"] != info.world_size:
                raise ValueError(
                    f"--resume: {path} ran on {state['world_size']} process(es), this run has "
                    f"{info.world_size}; the sample order would differ"
                )
            model.load_state_dict(state["model"])
            if align is not None:
                align.load_state_dict(state["align"])
            optimizer.load_state_dict(state["optimizer"])
            scheduler.load_state_dict(state["scheduler"])
            scaler.load_state_dict(state["scaler"])
            set_rng_state(state["rng"][info.rank])
            start = int(state["step"])
            resumed_from = str(path)
            history = list(state.get("history", [{"start": 0, "steps": saved.steps}]))
            if cfg.reschedule and saved.steps != cfg.steps:
                # The cosine continues from this step towards the new end.
                for group in optimizer.param_groups:
                    group["lr"] = cosine_lr(start, cfg.steps, cfg.lr, cfg.lr_min, cfg.warmup)

    sampler = StepBatchSampler(
        len(dataset),
        cfg.batch_size,
        seed=cfg.seed,
        rank=info.rank,
        world_size=info.world_size,
        start=start * cfg.accum,
    )
    loader = DataLoader(
        EpochIndexed(dataset),
        batch_sampler=sampler,
        num_workers=cfg.workers,
        collate_fn=collate,
        pin_memory=device.type == "cuda",
        worker_init_fn=_worker_init if cfg.workers else None,
        generator=torch.Generator().manual_seed(cfg.seed * 1000 + info.rank),
        prefetch_factor=2 if cfg.workers else None,
        persistent_workers=bool(cfg.workers),
    )
    batches = _batches(loader)

    log = (
        CSVLog(out / "log.csv", resume_step=start if resumed_from else None)
        if info.is_main
        else None
    )
    recipe = {
        "train": cfg.to_dict(),
        "command": command,
        "world_size": info.world_size,
        "effective_batch": cfg.effective_batch(info.world_size),
        "device": str(device),
        "amp": str(dtype).removeprefix("torch.") if dtype else "off",
    }
    # Each (re)start of this run: where it began, its --steps and its command line.
    history.append({"start": start, "steps": cfg.steps, "command": command})
    recipe["history"] = history
    title = f"{cfg.model} / {cfg.backbone} on {cfg.data}"

    def save(step: int, val: dict[str, float] | None) -> None:
        states = D.gather_objects(rng_state(), info)
        if not info.is_main:
            return
        state = {
            "step": step,
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "scheduler": scheduler.state_dict(),
            "scaler": scaler.state_dict(),
            "rng": states,
            "world_size": info.world_size,
            "train_config": cfg.to_dict(),
            "history": history,
        }
        if align is not None:
            state["align"] = align.state_dict()
        path = state_dir / f"step_{step:08d}.pt"
        torch.save(state, path.with_suffix(".tmp"))
        path.with_suffix(".tmp").replace(path)
        latest = state_dir / LATEST
        tmp = state_dir / (LATEST + ".tmp")
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        os.link(path, tmp)
        tmp.replace(latest)
        save_model_folder(model, out, {**recipe, "step": step, "val": val}, dtype="float32")
        rows = read_log(out / "log.csv")
        if rows:
            plot_curves(rows, out / "curve.png", title)

    def validate() -> dict[str, float] | None:
        if val_data is None or not info.is_main:
            return None
        from services.segmenter.evaluate import evaluate_segmenter
        from services.segmenter.inference import Segmenter

        seg = Segmenter.from_model(model, mcfg, device=device, batch_size=cfg.batch_size)
        ev = evaluate_segmenter(seg, val_data, limit=cfg.val_limit, progress=False)
        model.train()
        o = ev.results["overall"]
        return {f"val_{k}": float(o[k]) for k in ("mae", "sm", "wfm", "maxf")}

    from tqdm import tqdm

    bar = tqdm(
        total=cfg.steps,
        initial=start,
        desc=f"train {cfg.model}",
        unit="step",
        disable=not (info.is_main and cfg.progress),
        dynamic_ncols=True,
    )
    val_every = cfg.val_every or cfg.save_every or cfg.steps
    model.train()
    t0 = time.perf_counter()
    window_t, window_n = t0, 0
    last: dict[str, float] = {}
    val: dict[str, float] | None = None
    sums: dict[str, float] = {}
    n_logged = 0
    with bar:
        for step in range(start, cfg.steps):
            lr = optimizer.param_groups[0]["lr"]
            micro_batches = [next(batches) for _ in range(cfg.accum)]
            step_sums = accumulate_gradients(
                net,
                criterion,
                micro_batches,
                device,
                dtype,
                scaler,
                distributed=info.enabled,
                align_weight=cfg.align_weight,
            )
            window_n += sum(b.images.shape[0] for b in micro_batches) * info.world_size
            if not all(np.isfinite(v) for v in step_sums.values()):
                raise FloatingPointError(
                    f"step {step + 1}: non-finite loss {step_sums}; lower --lr or use --amp bf16"
                )
            scaler.step(optimizer)
            scaler.update()
            optimizer.zero_grad(set_to_none=True)
            scheduler.step()
            done = step + 1
            for k, v in step_sums.items():
                sums[k] = sums.get(k, 0.0) + v
            n_logged += 1
            is_last = done == cfg.steps
            if done % cfg.log_every == 0 or done % val_every == 0 or is_last:
                means = D.mean_across({k: v / n_logged for k, v in sums.items()}, info, device)
                now = time.perf_counter()
                rate = window_n / max(now - window_t, 1e-9)
                window_t, window_n = now, 0
                fresh = validate() if (done % val_every == 0 or is_last) else None
                val = fresh or val  # the checkpoint records the latest validation
                if log is not None:
                    log.write(
                        {
                            "step": done,
                            **means,
                            "lr": lr,
                            "samples_per_s": rate,
                            "elapsed_s": now - t0,
                            **(fresh or {}),
                        }
                    )
                last = means
                sums, n_logged = {}, 0
                bar.set_postfix(loss=f"{means['loss']:.4f}", lr=f"{lr:.2e}", img_s=f"{rate:.1f}")
            bar.update()
            if (cfg.save_every and done % cfg.save_every == 0) or is_last:
                save(done, val)
    D.barrier(info)
    D.shutdown(info)
    return {
        "step": cfg.steps,
        "start": start,
        "resumed_from": resumed_from,
        "last": last,
        "val": val,
        "out": str(out),
        "rank": info.rank,
        "world_size": info.world_size,
        "model": model,
    }


def init_from_checkpoint(model: nn.Module, directory: str | os.PathLike[str]) -> list[str]:
    """Warm-start ``model`` from a checkpoint folder's weights; returns the tensors it lacked.

    For a model that grows new modules (e.g. ``film="all"`` on a ``film="last"`` checkpoint):
    every tensor of the checkpoint must exist in ``model`` with the same shape; tensors the
    checkpoint lacks keep their fresh initialisation.
    """
    from safetensors.torch import load_file

    path = Path(directory) / "model.safetensors"
    if not path.is_file():
        raise FileNotFoundError(f"--init {directory}: no model.safetensors there")
    saved = load_file(str(path))
    own = model.state_dict()
    unknown = sorted(k for k in saved if k not in own)
    if unknown:
        raise ValueError(
            f"--init {directory}: {len(unknown)} tensors are not in this model "
            f"(e.g. {unknown[0]}); pick a checkpoint of the same model family"
        )
    wrong = [k for k, v in saved.items() if tuple(v.shape) != tuple(own[k].shape)]
    if wrong:
        raise ValueError(
            f"--init {directory}: {wrong[0]} has shape {tuple(saved[wrong[0]].shape)}, this "
            f"model wants {tuple(own[wrong[0]].shape)}; use the same backbone and widths"
        )
    model.load_state_dict({k: v.to(own[k].dtype) for k, v in saved.items()}, strict=False)
    return sorted(k for k in own if k not in saved)


def parse_model_args(items: Sequence[str] | None) -> dict[str, Any]:
    """``["film=all", "widths=[8,16,32,64]"]`` -> kwargs; values are JSON, else strings."""
    out: dict[str, Any] = {}
    for item in items or ():
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--model-arg wants KEY=VALUE, got {item!r}")
        try:
            out[key.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[key.strip()] = value
    return out


def config_from_args(args: argparse.Namespace) -> TrainConfig:
    return TrainConfig(
        model=args.model,
        backbone=args.backbone,
        pretrained=args.pretrained,
        finetune=args.finetune,
        data=args.data,
        out=args.out,
        val=args.val,
        steps=args.steps,
        batch_size=args.batch_size,
        accum=args.accum,
        lr=args.lr,
        lr_min=args.lr_min,
        warmup=args.warmup,
        weight_decay=args.weight_decay,
        loss=args.loss,
        input_size=args.input_size,
        workers=args.workers,
        seed=args.seed,
        amp=args.amp,
        resume=args.resume,
        reschedule=args.reschedule,
        device=args.device,
        log_every=args.log_every,
        save_every=args.save_every,
        val_every=args.val_every,
        val_limit=args.val_limit,
        augment=not args.no_augment,
        threads=args.threads,
        cache=args.cache,
        model_kwargs=parse_model_args(getattr(args, "model_arg", None)),
        init=getattr(args, "init", None),
        text_warmup=getattr(args, "text_warmup", 0),
        text_warmup_lr=getattr(args, "text_warmup_lr", 1e-3),
        freeze_text=getattr(args, "freeze_text", False),
        prompts_per_view=getattr(args, "prompts_per_view", 1),
        freeze_image=getattr(args, "freeze_image", False),
        align_weight=getattr(args, "align_weight", 0.0),
    )


def run_train_command(args: argparse.Namespace) -> int:
    """The handler of ``promptservo train``."""
    from services.cli import CliError
    from services.segmenter.data.spec import SpecError

    try:
        cfg = config_from_args(args)
        command = "promptservo " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        summary = train(cfg, command=command)
    except (ValueError, SpecError, FileNotFoundError) as exc:
        raise CliError(str(exc)) from exc
    if summary["rank"] == 0:
        print(f"trained {cfg.model} for {summary['step']} steps -> {summary['out']}")
        if summary["val"]:
            print("validation: " + ", ".join(f"{k}={v:.4f}" for k, v in summary["val"].items()))
    return 0
