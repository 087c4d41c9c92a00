"""The CLIPSeg decoder and the paper's two ablations of it.

CLIPSeg (Lüddecke & Ecker): each tap goes through Linear(D -> reduce_dim) and is added to the
running activation, deepest first; FiLM (from the projected text embedding) at the deepest
tap only; a TransformerEncoderLayer(reduce_dim, 4 heads) after each tap; the class token is
carried through those layers and dropped at the end; ConvTranspose2d(reduce_dim -> 1,
kernel = stride = patch) gives the full-size map.

- ``clipseg``: CLIPSeg's own taps, 0-based blocks [3, 6, 9] of 12 in its code, i.e. 1-based
  blocks 4, 7, 10 (depth/4 + 1, depth/2 + 1, 3 depth/4 + 1 in general).
- ``clipseg-nosides``: the same decoder over CLIPUNetr's four taps (3, 6, 9, 12).
- ``clipseg-sides``: plus one ConvTranspose side output per stage and a 1x1 fusion; outputs
  [stage1 (deepest tap), ..., stage4, fused], where stage4 is the no-sides prediction.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from services.segmenter.model.backbone import ClipBackbone, tokens_to_grid
from services.segmenter.model.base import SegmentationModel
from services.segmenter.model.blocks import SideFusion
from services.segmenter.model.config import BackboneConfig
from services.segmenter.model.registry import register_model

_TINY = {
    "tabletop-tiny": {"ff_dim": 256},
    "tabletop-tiny-conv": {"ff_dim": 256},
    "tabletop-micro": {"reduce_dim": 16, "ff_dim": 32},
}


@dataclass(frozen=True)
class CLIPSegConfig:
    taps: tuple[int, ...] | None = None  # 1-based blocks; None: the variant's default
    tap_rule: str = "clipseg"  # "clipseg": L/4+1, L/2+1, 3L/4+1; "unetr": L/4, L/2, 3L/4, L
    reduce_dim: int = 64
    n_heads: int = 4
    ff_dim: int = 2048  # nn.TransformerEncoderLayer's default, as CLIPSeg uses it
    dropout: float = 0.1
    side_outputs: bool = False

    def resolve(self, backbone: BackboneConfig) -> CLIPSegConfig:
        if self.taps:
            taps = tuple(int(t) for t in self.taps)
        elif self.tap_rule == "clipseg":
            taps = backbone.default_taps((0.25, 0.5, 0.75), offset=1)
        elif self.tap_rule == "unetr":
            taps = backbone.default_taps((0.25, 0.5, 0.75, 1.0))
        else:
            raise ValueError(f"tap_rule must be 'clipseg' or 'unetr', got {self.tap_rule!r}")
        if self.reduce_dim % self.n_heads:
            raise ValueError(f"reduce_dim {self.reduce_dim} not divisible by {self.n_heads} heads")
        return CLIPSegConfig(
            taps=taps,
            tap_rule=self.tap_rule,
            reduce_dim=int(self.reduce_dim),
            n_heads=int(self.n_heads),
            ff_dim=int(self.ff_dim),
            dropout=float(self.dropout),
            side_outputs=bool(self.side_outputs),
        )


@register_model("clipseg", CLIPSegConfig, backbone_defaults=_TINY)
@register_model(
    "clipseg-nosides", CLIPSegConfig, defaults={"tap_rule": "unetr"}, backbone_defaults=_TINY
)
@register_model(
    "clipseg-sides",
    CLIPSegConfig,
    defaults={"tap_rule": "unetr", "side_outputs": True},
    backbone_defaults=_TINY,
)
class CLIPSegDecoder(SegmentationModel):
    def __init__(self, backbone: ClipBackbone, cfg: CLIPSegConfig) -> None:
        super().__init__(backbone, cfg.taps)
        d, e, p, r = backbone.width, backbone.embed_dim, backbone.patch_size, cfg.reduce_dim
        n = len(cfg.taps)
        self.side_outputs = cfg.side_outputs
        self.num_outputs = n + 1 if cfg.side_outputs else 1
        self.reduces = nn.ModuleList(nn.Linear(d, r) for _ in range(n))  # deepest first
        self.film_mul = nn.Linear(e, r)
        self.film_add = nn.Linear(e, r)
        self.blocks = nn.ModuleList(
            nn.TransformerEncoderLayer(
                r, cfg.n_heads, dim_feedforward=cfg.ff_dim, dropout=cfg.dropout, batch_first=True
            )
            for _ in range(n)
        )
        n_heads = n if cfg.side_outputs else 1
        self.trans_convs = nn.ModuleList(
            nn.ConvTranspose2d(r, 1, kernel_size=p, stride=p) for _ in range(n_heads)
        )
        self.fuse = SideFusion(n) if cfg.side_outputs else None

    def decode(
        self,
        images: torch.Tensor,
        feats: list[torch.Tensor],
        grid: tuple[int, int],
        text: torch.Tensor,
    ) -> list[torch.Tensor]:
        a: torch.Tensor | None = None
        sides: list[torch.Tensor] = []
        for i, (tok, reduce, block) in enumerate(
            zip(reversed(feats), self.reduces, self.blocks, strict=True)
        ):
            a = reduce(tok) if a is None else a + reduce(tok)
            if i == 0:
                a = self.film_mul(text).unsqueeze(1) * a + self.film_add(text).unsqueeze(1)
            a = block(a)
            if self.side_outputs:
                sides.append(self.trans_convs[i](tokens_to_grid(a, grid)))
        if self.fuse is not None:
            return [*sides, self.fuse(sides)]
        assert a is not None
        return [self.trans_convs[0](tokens_to_grid(a, grid))]
