"""What the stage commands share (``train-text``, ``train-presence``): a trained checkpoint
folder in, a new folder out, and the stage appended to the recipe the folder carries, so that
a shipped model's ``config.json`` says every step that made it."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path
from typing import Any

import torch


def open_stage(args: argparse.Namespace) -> tuple[Path, Path, Any, dict[str, Any]]:
    """``(src, out, model, extra)`` from ``--checkpoint`` (default: the shipped model),
    ``--out`` and ``--threads``; a clear :class:`~services.cli.CliError` otherwise."""
    from services.cli import CliError
    from services.segmenter.checkpoint import (
        CheckpointError,
        load_checkpoint,
        read_checkpoint_config,
    )
    from services.segmenter.inference import default_model_dir

    src = Path(args.checkpoint) if args.checkpoint else default_model_dir()
    out = Path(args.out)
    if out.resolve() == src.resolve():
        raise CliError(f"--out {out} is the checkpoint itself; write the new model elsewhere")
    if args.threads:
        torch.set_num_threads(args.threads)
    try:
        model = load_checkpoint(src)
        _, extra = read_checkpoint_config(src)
    except CheckpointError as exc:
        raise CliError(str(exc)) from exc
    return src, out, model, extra


def stage_extra(
    extra: dict[str, Any],
    args: argparse.Namespace,
    src: Path,
    *,
    stage: str,
    key: str,
    report: dict[str, Any],
    recipe: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """``extra`` with this stage appended to ``history`` (its exact command line) and
    ``extra[key]`` = the stage's recipe (its arguments, plus ``recipe``) and ``report``."""
    command = "promptservo " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    full = {k: v for k, v in vars(args).items() if k not in ("func", "quiet")}
    full.update(recipe or {})
    history = list(extra.get("history", []))
    origin = args.checkpoint or f"{src.parent.name}/{src.name} (the default model)"
    history.append({"stage": stage, "from": origin, "command": command})
    return {
        **{k: v for k, v in extra.items() if k not in ("dtype", "exported_from")},
        "history": history,
        key: {"recipe": full, **report},
    }
