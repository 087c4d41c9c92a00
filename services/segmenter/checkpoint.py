"""Checkpoint folders: ``config.json`` (the full recipe) + ``model.safetensors`` (all weights).

The folder is self-contained: the backbone's CLIP weights are saved too, so loading never needs
the original CLIP file nor a download. ``config.json`` holds :meth:`ModelConfig.to_dict`
(model name, backbone architecture, decoder kwargs, input size, mean/std, context length)
and, under ``"extra"``, whatever the trainer passes (data, steps, metrics, ...).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_model, save_model

from services.segmenter.model.base import SegmentationModel
from services.segmenter.model.config import ModelConfig
from services.segmenter.model.registry import build_from_config

CONFIG_NAME = "config.json"
WEIGHTS_NAME = "model.safetensors"


class CheckpointError(FileNotFoundError):
    """A checkpoint folder is missing or incomplete."""


def save_checkpoint(
    model: SegmentationModel, directory: str | Path, extra: Mapping[str, Any] | None = None
) -> Path:
    """Write ``model`` to ``directory`` (created if needed); returns the folder."""
    if model.config is None:
        raise ValueError("model has no config: build it with build_model() or load_checkpoint()")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    data = model.config.to_dict()
    data["extra"] = json.loads(json.dumps(dict(extra or {}), default=str))
    # Weights first, config last: a folder with a config.json is complete.
    save_model(
        model,
        str(directory / WEIGHTS_NAME),
        metadata={"format": data["format"]},
        force_contiguous=True,
    )
    tmp = directory / (CONFIG_NAME + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    tmp.replace(directory / CONFIG_NAME)
    return directory


def read_checkpoint_config(directory: str | Path) -> tuple[ModelConfig, dict[str, Any]]:
    """The model config and the ``extra`` dict of a checkpoint folder."""
    directory = _check_folder(directory)
    try:
        data = json.loads((directory / CONFIG_NAME).read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{directory / CONFIG_NAME} is not valid JSON: {exc}") from exc
    try:
        config = ModelConfig.from_dict(data)
    except (ValueError, TypeError, KeyError) as exc:
        raise CheckpointError(f"{directory / CONFIG_NAME}: {exc}") from exc
    return config, dict(data.get("extra", {}))


def load_checkpoint(directory: str | Path, device: str | torch.device = "cpu") -> SegmentationModel:
    """Rebuild the model of a checkpoint folder, load its weights strictly, put it in eval mode."""
    directory = _check_folder(directory)
    config, _ = read_checkpoint_config(directory)
    model = build_from_config(config)
    missing, unexpected = load_model(model, str(directory / WEIGHTS_NAME), strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{directory / WEIGHTS_NAME} does not match its config.json "
            f"(missing: {sorted(missing)[:5]}, unexpected: {sorted(unexpected)[:5]})"
        )
    return model.to(device).eval()


def _check_folder(directory: str | Path) -> Path:
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(
            f"checkpoint folder {directory} does not exist (expected {CONFIG_NAME} and "
            f"{WEIGHTS_NAME} inside; train one or pass --checkpoint)"
        )
    missing = [n for n in (CONFIG_NAME, WEIGHTS_NAME) if not (directory / n).is_file()]
    if missing:
        raise CheckpointError(f"checkpoint folder {directory} lacks {', '.join(missing)}")
    return directory
