"""The official CLIPUNetr release's checkpoint layout, and its conversion to our checkpoints.

The authors' inference-only release keeps one ``state_dict`` (a ``.pth``; ``{"state_dict":
...}`` / ``{"model": ...}`` wrappers and a ``module.`` prefix are accepted too) in this layout,
with c1..c4 the decoder widths (default 64, 128, 256, 512; the demo checkpoint 64, 64, 64, 64),
D the ViT width, E the CLIP embedding width::

    clip.*                               OpenAI's CLIP (ViT-B/16: QuickGELU, fp16 or fp32)
    film_1.{sigma,beta}.{weight,bias}    Linear(E -> D) x2, on the last tap's tokens
    encoder1.conv{1,2}.weight            residual block on the raw image, 3 -> c1 at H:
    encoder1.conv3.weight                  3x3 convs, the 1x1 projection of the residual,
    encoder1.norm{1,2,3}.*                 and their InstanceNorms
    encoder{2,3,4}.up_init.conv.weight   taps 1, 2, 3 (blocks 3, 6, 9): upsample x2, 3x3 conv,
    encoder{2,3,4}.up_init.norm.*          InstanceNorm, LeakyReLU ...
    encoder{2,3}.blocks.N.{conv,norm}.*  ... then 2, 1 and 0 more such steps (to H/2, /4, /8)
    decoder{5,4,3,2}.up.{conv,norm}.*    upsample to the skip, 3x3 conv (decoder5: D -> c4)
    decoder{5,4,3,2}.conv_block.*        concat the skip, residual block (conv1..3, norm1..3)
    side{1..5}.{weight,bias}             3x3 conv -> 1 on decoder2, 3, 4, 5 and the FiLM grid
    outconv.{weight,bias}                1x1 conv over [side1, ..., side5]

InstanceNorm with or without affine parameters (``norm*.weight``/``.bias``; absent: 1 and 0);
running statistics are refused (they would change the maths). A bias on a conv that an
InstanceNorm follows is dropped: the norm subtracts every per-channel constant, so the output is
exactly the same. Every bilinear resize uses aligned corners.

Our ``clipunetr`` with :func:`release_layout_kwargs` (``image_block="res"``,
``bottleneck=False``, ``align_corners=True``) has exactly these tensors: :func:`convert_release`
maps every one of them and fails, naming the keys, if any is left over or missing. Two
differences are only names and order: the FiLM's ``sigma`` is our ``gamma``, and ``outconv``
reads the sides finest first where our fusion reads them coarsest first (its weight is flipped).
The names inside the blocks (``up_init``, ``blocks.N``, ``up``, ``conv_block``) are this
module's reading of the release's structure; :data:`RELEASE_RULES` is the one table to adapt.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

import torch

from services.segmenter.model.config import OPENAI_MEAN, OPENAI_STD, BackboneConfig, ModelConfig

CLIP_PREFIX = "clip."

#: (our key pattern, release key template), first match wins; ``{k+1}``-style arithmetic is
#: done by :func:`release_key`.
RELEASE_RULES: tuple[tuple[str, str], ...] = (
    (r"backbone\.clip\.(?P<rest>.+)", "clip.{rest}"),
    (r"film\.gamma\.(?P<p>weight|bias)", "film_1.sigma.{p}"),
    (r"film\.beta\.(?P<p>weight|bias)", "film_1.beta.{p}"),
    (r"enc_image\.(?P<m>conv[12]|norm[12])\.(?P<p>weight|bias)", "encoder1.{m}.{p}"),
    (r"enc_image\.skip\.0\.(?P<p>weight|bias)", "encoder1.conv3.{p}"),
    (r"enc_image\.skip\.1\.(?P<p>weight|bias)", "encoder1.norm3.{p}"),
    (r"enc_taps\.(?P<k>\d)\.stages\.0\.0\.(?P<p>weight|bias)", "encoder{enc}.up_init.conv.{p}"),
    (r"enc_taps\.(?P<k>\d)\.stages\.0\.1\.(?P<p>weight|bias)", "encoder{enc}.up_init.norm.{p}"),
    (
        r"enc_taps\.(?P<k>\d)\.stages\.(?P<i>\d+)\.0\.(?P<p>weight|bias)",
        "encoder{enc}.blocks.{block}.conv.{p}",
    ),
    (
        r"enc_taps\.(?P<k>\d)\.stages\.(?P<i>\d+)\.1\.(?P<p>weight|bias)",
        "encoder{enc}.blocks.{block}.norm.{p}",
    ),
    (r"stages\.(?P<j>\d)\.up_conv\.0\.(?P<p>weight|bias)", "decoder{dec}.up.conv.{p}"),
    (r"stages\.(?P<j>\d)\.up_conv\.1\.(?P<p>weight|bias)", "decoder{dec}.up.norm.{p}"),
    (
        r"stages\.(?P<j>\d)\.block\.(?P<m>conv[12]|norm[12])\.(?P<p>weight|bias)",
        "decoder{dec}.conv_block.{m}.{p}",
    ),
    (r"stages\.(?P<j>\d)\.block\.skip\.0\.(?P<p>weight|bias)", "decoder{dec}.conv_block.conv3.{p}"),
    (r"stages\.(?P<j>\d)\.block\.skip\.1\.(?P<p>weight|bias)", "decoder{dec}.conv_block.norm3.{p}"),
    (r"sides\.(?P<m>\d)\.(?P<p>weight|bias)", "side{side}.{p}"),
    (r"fuse\.conv\.(?P<p>weight|bias)", "outconv.{p}"),
)
_RULES = tuple((re.compile(p + r"$"), t) for p, t in RELEASE_RULES)
_NORM_KEY = re.compile(r".*\.norm\d?\.(weight|bias)$")
# A conv's bias that an InstanceNorm follows: exactly cancelled by the norm.
_CONV_BIAS_BEFORE_NORM = re.compile(
    r"^(encoder\d\.(conv[123]|up_init\.conv|blocks\.\d+\.conv)|decoder\d\.(up\.conv|conv_block\.conv[123]))\.bias$"
)
_RUNNING_STATS = re.compile(r"\.(running_mean|running_var|num_batches_tracked)$")


class ReleaseLayoutError(ValueError):
    """A state dict is not in the release's layout (the message names the keys)."""


def release_layout_kwargs() -> dict[str, Any]:
    """The ``clipunetr`` options whose tensors are exactly the release's."""
    return {"image_block": "res", "bottleneck": False, "align_corners": True, "film": "last"}


def release_key(ours: str) -> str | None:
    """The release's name for one of our ``clipunetr`` state-dict keys (None: not mapped)."""
    for rx, template in _RULES:
        m = rx.match(ours)
        if m is None:
            continue
        g = m.groupdict()
        fields = dict(g)
        if "k" in g:
            fields["enc"] = str(int(g["k"]) + 2)  # enc_taps.0 is encoder2
        if "i" in g:
            fields["block"] = str(int(g["i"]) - 1)  # stage 0 is up_init
        if "j" in g:
            fields["dec"] = str(5 - int(g["j"]))  # stages.0 is decoder5
        if "m" in g and template.startswith("side"):
            fields["side"] = str(5 - int(g["m"]))  # sides.0 (coarsest) is side5
        return template.format(**fields)
    return None


def unwrap_state_dict(obj: Any) -> dict[str, torch.Tensor]:
    """A loaded checkpoint's tensors (``state_dict``/``model`` wrappers, ``module.`` dropped)."""
    if isinstance(obj, Mapping):
        for key in ("state_dict", "model"):
            inner = obj.get(key)
            if isinstance(inner, Mapping) and inner:
                obj = inner
                break
    if not isinstance(obj, Mapping):
        raise ReleaseLayoutError(f"expected a state dict, got {type(obj).__name__}")
    sd = {str(k): v for k, v in obj.items() if isinstance(v, torch.Tensor)}
    if sd and all(k.startswith("module.") for k in sd):
        sd = {k[len("module.") :]: v for k, v in sd.items()}
    return sd


def _count(sd: Mapping[str, torch.Tensor], rx: str) -> int:
    pat = re.compile(rx)
    return len({m.group(1) for k in sd if (m := pat.match(k))})


def openai_backbone_config(
    sd: Mapping[str, torch.Tensor], name: str | None = None
) -> BackboneConfig:
    """The open_clip architecture of an OpenAI-layout CLIP ViT state dict (no ``clip.``)."""
    need = ("visual.conv1.weight", "visual.positional_embedding", "visual.proj", "ln_final.weight")
    lacking = [k for k in need if k not in sd]
    if lacking:
        raise ReleaseLayoutError(f"the CLIP weights lack {lacking} (not an OpenAI CLIP ViT)")
    conv1 = sd["visual.conv1.weight"]
    width, patch = int(conv1.shape[0]), int(conv1.shape[-1])
    grid = math.isqrt(int(sd["visual.positional_embedding"].shape[0]) - 1)
    layers = _count(sd, r"visual\.transformer\.resblocks\.(\d+)\.")
    fc = sd.get("visual.transformer.resblocks.0.mlp.c_fc.weight")
    text_width = int(sd["ln_final.weight"].shape[0])
    vision_cfg: dict[str, Any] = {
        "image_size": patch * grid,
        "layers": layers,
        "width": width,
        "head_width": 64,
        "patch_size": patch,
    }
    if fc is not None:
        vision_cfg["mlp_ratio"] = float(fc.shape[0]) / width
    text_cfg = {
        "context_length": int(sd["positional_embedding"].shape[0]),
        "vocab_size": int(sd["token_embedding.weight"].shape[0]),
        "width": text_width,
        "heads": max(1, text_width // 64),
        "layers": _count(sd, r"transformer\.resblocks\.(\d+)\."),
    }
    b16 = (width, layers, patch, text_width) == (768, 12, 16, 512)
    return BackboneConfig(
        name=name or ("ViT-B-16-quickgelu" if b16 else f"openai-vit-w{width}-l{layers}-p{patch}"),
        embed_dim=int(sd["text_projection"].shape[1]),
        vision_cfg=vision_cfg,
        text_cfg=text_cfg,
        quick_gelu=True,  # OpenAI trained its CLIPs with QuickGELU
        mean=OPENAI_MEAN,
        std=OPENAI_STD,
    )


def release_config(
    sd: Mapping[str, torch.Tensor], input_size: int | tuple[int, int] | None = None
) -> ModelConfig:
    """The ``clipunetr`` config whose tensors are exactly those of release state dict ``sd``."""
    from services.segmenter.model.clipunetr import CLIPUNetrConfig

    clip_sd = {k[len(CLIP_PREFIX) :]: v for k, v in sd.items() if k.startswith(CLIP_PREFIX)}
    if not clip_sd:
        raise ReleaseLayoutError("no 'clip.' tensors: not a CLIPUNetr release checkpoint")
    backbone = openai_backbone_config(clip_sd)
    width_keys = (
        "encoder1.conv1.weight",
        "encoder2.up_init.conv.weight",
        "encoder3.up_init.conv.weight",
        "encoder4.up_init.conv.weight",
    )
    lacking = [k for k in width_keys if k not in sd]
    if lacking:
        raise ReleaseLayoutError(f"no {lacking}: not a CLIPUNetr release checkpoint")
    widths = tuple(int(sd[k].shape[0]) for k in width_keys)
    cfg = CLIPUNetrConfig(widths=widths, **release_layout_kwargs()).resolve(backbone)  # type: ignore[arg-type]
    if isinstance(input_size, int):
        input_size = (input_size, input_size)
    import dataclasses

    return ModelConfig(
        model="clipunetr",
        backbone=backbone,
        model_kwargs=dataclasses.asdict(cfg),
        input_size=input_size,
    )


def convert_release(
    sd: Mapping[str, torch.Tensor], own: Mapping[str, torch.Tensor]
) -> dict[str, torch.Tensor]:
    """Release tensors renamed to our model's keys ``own`` (its ``state_dict()``), float32.

    Raises :class:`ReleaseLayoutError` naming every key that is left over, missing or of the
    wrong shape, so nothing is silently dropped or initialised.
    """
    stats = sorted(k for k in sd if _RUNNING_STATS.search(k) and not k.startswith(CLIP_PREFIX))
    if stats:
        raise ReleaseLayoutError(
            f"norms with running statistics ({stats[:3]}): the release's InstanceNorm has "
            "none; this checkpoint is another architecture"
        )
    out: dict[str, torch.Tensor] = {}
    used: set[str] = set()
    missing: list[str] = []
    wrong: list[str] = []
    for ours, target in own.items():
        rel = release_key(ours)
        if rel is None:
            missing.append(f"{ours} (no release name)")
            continue
        if rel in sd:
            value = sd[rel].detach().to(torch.float32 if sd[rel].is_floating_point() else None)
            used.add(rel)
            if ours == "fuse.conv.weight":
                value = value.flip(1)  # outconv reads side1..side5, our fusion side5..side1
        elif _NORM_KEY.match(rel):  # InstanceNorm without affine: the identity
            value = torch.ones_like(target) if rel.endswith("weight") else torch.zeros_like(target)
        elif rel.startswith(CLIP_PREFIX) and rel[len(CLIP_PREFIX) :] == "logit_bias":
            value = torch.zeros_like(target)
        else:
            missing.append(rel)
            continue
        if tuple(value.shape) != tuple(target.shape):
            if ours.endswith("logit_scale") and value.numel() == target.numel():
                value = value.reshape(target.shape)
            else:
                wrong.append(f"{rel}: {tuple(value.shape)}, expected {tuple(target.shape)}")
                continue
        out[ours] = value.contiguous()
    meta = {CLIP_PREFIX + k for k in ("input_resolution", "context_length", "vocab_size")}
    dropped = {k for k in sd if _CONV_BIAS_BEFORE_NORM.match(k)} | (meta & set(sd))
    unexpected = sorted(set(sd) - used - dropped)
    if missing or unexpected or wrong:
        raise ReleaseLayoutError(
            "the checkpoint does not match the release layout "
            f"(missing {len(missing)}: {missing[:6]}; unexpected {len(unexpected)}: "
            f"{unexpected[:6]}; wrong shape: {wrong[:4]}); see services/segmenter/model/"
            "release.py for the layout"
        )
    return out
