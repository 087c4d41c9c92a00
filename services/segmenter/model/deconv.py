"""CLIP-Deconv (from the CLIPSeg paper; the base of the paper's loss ablation).

One tap, Linear(D -> reduce_dim), FiLM from the text embedding, a small token MLP, class token
dropped, ConvTranspose2d(reduce_dim -> 1, kernel = stride = patch) to full size. The tap
defaults to 3/4 of the depth (block 9 of 12, 1-based); CLIPSeg's code used its 0-based
index 9, i.e. block 10, which ``taps=(10,)`` reproduces.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from services.segmenter.model.backbone import ClipBackbone, tokens_to_grid
from services.segmenter.model.base import SegmentationModel
from services.segmenter.model.blocks import FiLM, TokenMLP
from services.segmenter.model.config import BackboneConfig
from services.segmenter.model.registry import register_model


@dataclass(frozen=True)
class CLIPDeconvConfig:
    taps: tuple[int] | None = None  # one 1-based block; None: 3/4 of the depth
    reduce_dim: int = 64
    mlp_dim: int = 128

    def resolve(self, backbone: BackboneConfig) -> CLIPDeconvConfig:
        taps = tuple(int(t) for t in self.taps) if self.taps else backbone.default_taps((0.75,))
        if len(taps) != 1:
            raise ValueError(f"clip-deconv takes exactly one tap, got {taps}")
        return CLIPDeconvConfig(
            taps=taps, reduce_dim=int(self.reduce_dim), mlp_dim=int(self.mlp_dim)
        )


@register_model(
    "clip-deconv", CLIPDeconvConfig, backbone_defaults={"tabletop-micro": {"reduce_dim": 16}}
)
class CLIPDeconv(SegmentationModel):
    num_outputs = 1

    def __init__(self, backbone: ClipBackbone, cfg: CLIPDeconvConfig) -> None:
        super().__init__(backbone, cfg.taps)
        r, p = cfg.reduce_dim, backbone.patch_size
        self.reduce = nn.Linear(backbone.width, r)
        self.film = FiLM(backbone.embed_dim, r)
        self.mlp = TokenMLP(r, cfg.mlp_dim)
        self.trans_conv = nn.ConvTranspose2d(r, 1, kernel_size=p, stride=p)

    def decode(
        self,
        images: torch.Tensor,
        feats: list[torch.Tensor],
        grid: tuple[int, int],
        text: torch.Tensor,
    ) -> list[torch.Tensor]:
        a = self.mlp(self.film(self.reduce(feats[0]), text))
        return [self.trans_conv(tokens_to_grid(a, grid))]
