"""CLIP weights from a local file, in OpenAI's or open_clip's layout, into an open_clip CLIP.

Why not ``open_clip.load_checkpoint`` alone: it reads OpenAI's release (a TorchScript archive
with fp16 weights and ``input_resolution``/``context_length``/``vocab_size`` entries) only
through ``load_openai_model``, which builds its own model instead of filling ours, and it
cannot tell that OpenAI's weights need QuickGELU, which only the architecture config says:
without it the model loads strictly and silently computes something else. Here one reader takes

* OpenAI's TorchScript archive (``ViT-B-16.pt`` as ``clip`` downloads it), or its state dict
  saved with ``torch.save``;
* an open_clip checkpoint (``open_clip_pytorch_model.bin`` / ``.safetensors``, or a training
  checkpoint with ``state_dict``, with or without ``module.``);

and hands the result to open_clip's own state-dict fix-ups (``convert_state_dict``, the
positional-embedding resize) before a strict load, so the outputs equal open_clip's loaders'.
Nothing is downloaded.
"""

from __future__ import annotations

import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

#: Entries of OpenAI's TorchScript state dict that are not weights.
OPENAI_METADATA = ("input_resolution", "context_length", "vocab_size")
#: Buffers a model rebuilds itself (open_clip's causal mask); a traced archive may hold them.
REBUILT_BUFFERS = ("attn_mask",)


class WeightsError(ValueError):
    """A weights file cannot be read or does not fit the architecture."""


def _is_torchscript(path: Path) -> bool:
    """TorchScript archives are zip files holding ``<name>/code/`` (torch.save's hold none)."""
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as zf:
        return any("/code/" in n for n in zf.namelist()[:200])


def read_state_dict(path: str | Path) -> tuple[dict[str, torch.Tensor], str]:
    """The tensors of a weights file and its layout: ``"openai"`` or ``"open_clip"``.

    OpenAI's layout is recognised by its TorchScript container or metadata entries; the keys of
    the weights themselves are the same in both (open_clip kept OpenAI's names).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"weights file {path} not found: pass a local file (OpenAI .pt, open_clip "
            ".bin/.pt/.safetensors); nothing is downloaded"
        )
    layout = "open_clip"
    obj: Any
    if path.suffix == ".safetensors":
        from safetensors.torch import load_file

        obj = load_file(str(path), device="cpu")
    elif _is_torchscript(path):
        jit = torch.jit.load(str(path), map_location="cpu").state_dict()
        obj = {k: v for k, v in jit.items() if k.rpartition(".")[2] not in REBUILT_BUFFERS}
        layout = "openai"
    else:
        try:
            obj = torch.load(str(path), map_location="cpu", weights_only=True)
        except Exception as exc:  # pickle errors come in many types
            msg = f"{path} is not a torch, TorchScript or safetensors file: {exc}"
            raise WeightsError(msg) from exc
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            inner = obj.get(key)
            if isinstance(inner, Mapping) and inner and all(isinstance(k, str) for k in inner):
                obj = inner
                break
    if not isinstance(obj, Mapping) or not obj:
        raise WeightsError(f"{path} holds no state dict")
    sd = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    if any(k in sd for k in OPENAI_METADATA):
        layout = "openai"
        sd = {k: v for k, v in sd.items() if k not in OPENAI_METADATA}
    return sd, layout


def load_clip_state_dict(
    clip: nn.Module,
    state_dict: Mapping[str, torch.Tensor],
    *,
    layout: str = "open_clip",
    quick_gelu: bool | None = None,
    source: str = "state dict",
) -> None:
    """Load CLIP weights strictly into ``clip`` (an ``open_clip.CLIP``), in float32.

    ``quick_gelu`` is the architecture's activation; OpenAI's weights refuse ``False``.
    """
    from open_clip.factory import convert_state_dict, resize_pos_embed, resize_text_pos_embed
    from open_clip.model import convert_to_custom_text_state_dict

    if layout == "openai" and quick_gelu is False:
        raise WeightsError(
            f"{source} holds OpenAI CLIP weights, which were trained with QuickGELU, but the "
            "backbone config has quick_gelu false: use an open_clip '-quickgelu' architecture "
            "(e.g. --backbone ViT-B-16-quickgelu) or set quick_gelu in the backbone JSON"
        )
    sd = {k: v.float() if v.is_floating_point() else v for k, v in state_dict.items()}
    sd = convert_state_dict(clip, sd)
    if "positional_embedding" in sd and not hasattr(clip, "positional_embedding"):
        sd = convert_to_custom_text_state_dict(sd)  # a CustomTextCLIP: text tower under text.
    scale = getattr(clip, "logit_scale", None)
    if "logit_scale" in sd and scale is not None and scale.ndim != sd["logit_scale"].ndim:
        sd["logit_scale"] = sd["logit_scale"].reshape(scale.shape)
    if "logit_bias" not in sd and getattr(clip, "logit_bias", None) is not None:
        sd["logit_bias"] = torch.zeros_like(clip.logit_bias)
    resize_pos_embed(sd, clip)
    resize_text_pos_embed(sd, clip)
    own = clip.state_dict()
    missing = sorted(set(own) - set(sd))
    unexpected = sorted(set(sd) - set(own))
    wrong = sorted(k for k in set(own) & set(sd) if tuple(own[k].shape) != tuple(sd[k].shape))
    if missing or unexpected or wrong:
        shapes = [f"{k}: {tuple(sd[k].shape)} vs {tuple(own[k].shape)}" for k in wrong[:4]]
        raise WeightsError(
            f"{source} does not fit the backbone architecture (missing {len(missing)}: "
            f"{missing[:4]}; unexpected {len(unexpected)}: {unexpected[:4]}; shapes: {shapes}); "
            "pick the backbone config these weights were trained with (e.g. ViT-B-16)"
        )
    clip.load_state_dict(sd, strict=True)


def load_clip_weights(clip: nn.Module, path: str | Path, quick_gelu: bool | None = None) -> str:
    """Read ``path`` (:func:`read_state_dict`) and load it strictly; returns the layout."""
    sd, layout = read_state_dict(path)
    load_clip_state_dict(clip, sd, layout=layout, quick_gelu=quick_gelu, source=str(path))
    return layout
