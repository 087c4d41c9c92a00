"""The CLIPUNetr model family: CLIP backbone, decoders, configs and registry.

>>> model = build_model("clipunetr", backbone="tabletop-tiny")
>>> tokens = model.tokenize(["the yellow banana"])
>>> probs = model(images, tokens)          # list of (B, 1, H, W), fused last
>>> logits = model.forward_logits(images, tokens)   # what HybridLoss takes

Variants: ``clipunetr`` (the paper), ``clipseg``, ``clipseg-nosides``, ``clipseg-sides`` and
``clip-deconv`` (the baseline and ablations).
"""

from __future__ import annotations

from services.segmenter.model import clipseg, clipunetr, deconv  # noqa: F401  (registration)
from services.segmenter.model.backbone import ClipBackbone, resize_pos_embed, tokens_to_grid
from services.segmenter.model.base import SegmentationModel
from services.segmenter.model.clipseg import CLIPSegConfig, CLIPSegDecoder
from services.segmenter.model.clipunetr import CLIPUNetr, CLIPUNetrConfig
from services.segmenter.model.config import BackboneConfig, ModelConfig
from services.segmenter.model.deconv import CLIPDeconv, CLIPDeconvConfig
from services.segmenter.model.registry import (
    DEFAULT_BACKBONE,
    build_from_config,
    build_model,
    list_backbones,
    list_models,
    register_backbone,
    register_model,
    resolve_backbone,
)

__all__ = [
    "DEFAULT_BACKBONE",
    "BackboneConfig",
    "CLIPDeconv",
    "CLIPDeconvConfig",
    "CLIPSegConfig",
    "CLIPSegDecoder",
    "CLIPUNetr",
    "CLIPUNetrConfig",
    "ClipBackbone",
    "ModelConfig",
    "SegmentationModel",
    "build_from_config",
    "build_model",
    "list_backbones",
    "list_models",
    "register_backbone",
    "register_model",
    "resize_pos_embed",
    "resolve_backbone",
    "tokens_to_grid",
]
