"""``promptservo convert``: an official CLIPUNetr release checkpoint -> our checkpoint folder.

The shell around :mod:`services.segmenter.model.release` (which only maps tensors): read the
file, build the exact-layout ``clipunetr``, load the mapped tensors strictly, save
``config.json`` + ``model.safetensors``, and check that the folder loads back.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from services.segmenter.checkpoint import load_checkpoint, save_checkpoint
from services.segmenter.model.registry import build_from_config
from services.segmenter.model.release import (
    ReleaseLayoutError,
    convert_release,
    release_config,
    unwrap_state_dict,
)


def read_release_file(path: str | Path) -> dict[str, torch.Tensor]:
    """A release checkpoint's tensors (a torch pickle read weights-only, or safetensors)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint file")
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        return unwrap_state_dict(load_file(str(path), device="cpu"))
    try:
        obj = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle errors come in many types
        raise ReleaseLayoutError(f"{path}: not a torch checkpoint ({exc})") from exc
    return unwrap_state_dict(obj)


def convert_release_checkpoint(
    src: str | Path, out: str | Path, input_size: int | None = None
) -> Path:
    """Convert ``src`` into the checkpoint folder ``out``; returns ``out``."""
    sd = read_release_file(src)
    config = release_config(sd, input_size=input_size)
    model = build_from_config(config)
    mapped = convert_release(sd, model.state_dict())
    model.load_state_dict(mapped, strict=True)
    folder = save_checkpoint(
        model.eval(),
        out,
        extra={"converted_from": str(src), "source_layout": "clipunetr-release"},
    )
    load_checkpoint(folder)  # strict: the folder must rebuild exactly
    return folder


def run_convert_command(args: argparse.Namespace) -> int:
    try:
        folder = convert_release_checkpoint(args.checkpoint, args.out, args.input_size)
    except (OSError, ValueError) as exc:
        print(f"convert: {exc}", file=sys.stderr)
        return 1
    print(f"convert: wrote {folder} (config.json + model.safetensors)")
    return 0
