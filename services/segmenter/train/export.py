"""Model folders in a chosen dtype (float16 halves the shipped model; loading upcasts).

:func:`services.segmenter.checkpoint.save_checkpoint` always writes the parameters' dtype;
this writes the same folder layout (``config.json`` + ``model.safetensors``) with floating
tensors cast to ``dtype``. ``load_checkpoint`` copies them into the float32 model it
rebuilds, so a float16 folder loads as float32 (with float16's rounding).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import save_file

from services.segmenter.checkpoint import CONFIG_NAME, WEIGHTS_NAME
from services.segmenter.model.base import SegmentationModel

DTYPES: dict[str, torch.dtype] = {
    "float32": torch.float32,
    "float16": torch.float16,
    "bfloat16": torch.bfloat16,
}


def save_model_folder(
    model: SegmentationModel,
    directory: str | Path,
    extra: Mapping[str, Any] | None = None,
    dtype: str = "float32",
) -> Path:
    """Write ``model`` as a checkpoint folder with floating weights stored as ``dtype``."""
    if dtype not in DTYPES:
        raise ValueError(f"dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if model.config is None:
        raise ValueError("model has no config: build it with build_model() or load_checkpoint()")
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    target = DTYPES[dtype]
    tensors = {}
    for name, t in model.state_dict().items():
        t = t.detach().cpu()
        if t.is_floating_point():
            t = t.to(target)
        tensors[name] = t.contiguous().clone()
    data = model.config.to_dict()
    data["extra"] = json.loads(json.dumps({**dict(extra or {}), "dtype": dtype}, default=str))
    # Weights first, config last: a folder with a config.json is complete.
    tmp_w = directory / (WEIGHTS_NAME + ".tmp")
    save_file(tensors, str(tmp_w), metadata={"format": data["format"], "dtype": dtype})
    tmp_w.replace(directory / WEIGHTS_NAME)
    # safetensors creates the file owner-only; a shipped model must be readable by all.
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(directory / WEIGHTS_NAME, 0o666 & ~umask)
    tmp = directory / (CONFIG_NAME + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    tmp.replace(directory / CONFIG_NAME)
    return directory


def export(src: str | Path, dst: str | Path, dtype: str = "float16") -> Path:
    """Copy checkpoint folder ``src`` to ``dst`` with its weights stored as ``dtype``."""
    from services.segmenter.checkpoint import load_checkpoint, read_checkpoint_config

    _, extra = read_checkpoint_config(src)
    model = load_checkpoint(src)
    return save_model_folder(model, dst, {**extra, "exported_from": str(src)}, dtype=dtype)


def main(argv: list[str] | None = None) -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m services.segmenter.train.export",
        description="Copy a checkpoint folder with its weights in another dtype (float16 for "
        "shipping; loading upcasts to float32).",
    )
    ap.add_argument("src", help="checkpoint folder (e.g. a training OUT)")
    ap.add_argument("dst", help="new checkpoint folder")
    ap.add_argument("--dtype", default="float16", choices=sorted(DTYPES))
    args = ap.parse_args(argv)
    out = export(args.src, args.dst, args.dtype)
    size = (out / WEIGHTS_NAME).stat().st_size
    print(f"wrote {out} ({size / 1e6:.1f} MB of {args.dtype} weights)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
