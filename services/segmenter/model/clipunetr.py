"""CLIPUNetr (paper §III-B): CLIP ViT taps + FiLM + UNETR extra encoders + BASNet side outputs.

Shapes for ViT-B/16 at 224 (grid g = 14) with widths [c1, c2, c3, c4]:

- FiLM on the last-tap tokens (``film="all"``: on every tap's tokens, a departure that lets
  the decoder's skips read the prompt too; see docs/model.md), then ``bottleneck``
  (residual conv block D -> c4) at g: d5.
- extra encoders: raw image -> ConvNormAct(3 -> c1) at H (e0); taps 1..3 -> repeated
  (upsample x2, 3x3 conv, InstanceNorm, LeakyReLU) to H/2 (c2), H/4 (c3), H/8 (c4), i.e.
  x8, x4, x2 of the grid for patch 16 (the step counts follow log2(patch size)).
- decoder: d5 -> d4 (H/8) -> d3 (H/4) -> d2 (H/2) -> d1 (H); each stage upsamples to its
  skip's size, 3x3 conv, concatenates the skip, then a residual conv block.
- sides: a 3x3 conv to one channel on d5..d1, bilinear to H x W; fused by a 1x1 conv.
  Output order: [side5, side4, side3, side2, side1, fused].

Three options reproduce the official release's layout exactly (``release_layout_kwargs``; the
converter ``promptservo convert`` maps its checkpoints onto them, services/segmenter/model/
release.py): ``image_block="res"`` (a residual block on the raw image instead of one conv),
``bottleneck=False`` (the first decoder stage takes the FiLM-ed ViT grid at the ViT width, and
side 5 reads that grid) and ``align_corners=True`` (every bilinear resize). The defaults are the
shipped model's.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch
from torch import nn

from services.segmenter.model.backbone import ClipBackbone, tokens_to_grid
from services.segmenter.model.base import SegmentationModel
from services.segmenter.model.blocks import (
    ConvNormAct,
    FiLM,
    PresenceHead,
    ResConvBlock,
    SideFusion,
    UpEncoder,
    UpStage,
    upsample_to,
)
from services.segmenter.model.config import BackboneConfig
from services.segmenter.model.registry import register_model


@dataclass(frozen=True)
class CLIPUNetrConfig:
    """Decoder hyper-parameters. ``widths`` = [c1, c2, c3, c4], finest first."""

    widths: tuple[int, int, int, int] = (64, 128, 256, 512)
    taps: tuple[int, int, int, int] | None = None  # 1-based blocks; None: 1/4, 1/2, 3/4, end
    negative_slope: float = 0.01
    film: str = "last"  # "last": the paper (last tap only); "all": every tap
    image_block: str = "conv"  # "conv": ConvNormAct on the raw image; "res": ResConvBlock
    bottleneck: bool = True  # False: no D -> c4 block; the first stage takes the D-wide grid
    align_corners: bool = False  # of every bilinear resize (True in the official release)
    presence: int = 0  # hidden width of a PresenceHead on the FiLM-ed last tap; 0: none
    presence_threshold: float = 0.5  # presence probability below which a map is emptied

    def resolve(self, backbone: BackboneConfig) -> CLIPUNetrConfig:
        taps = self.taps or backbone.default_taps((0.25, 0.5, 0.75, 1.0))
        widths = tuple(int(w) for w in self.widths)
        if len(widths) != 4 or min(widths) < 1:
            raise ValueError(f"clipunetr widths must be 4 positive ints, got {self.widths}")
        if len(taps) != 4:
            raise ValueError(f"clipunetr needs 4 taps, got {taps}")
        if self.film not in ("last", "all"):
            raise ValueError(f"clipunetr film must be 'last' or 'all', got {self.film!r}")
        if self.image_block not in ("conv", "res"):
            raise ValueError(
                f"clipunetr image_block must be 'conv' or 'res', got {self.image_block!r}"
            )
        if self.presence < 0:
            raise ValueError(f"clipunetr presence must be >= 0 (0: no head), got {self.presence}")
        if not 0.0 <= self.presence_threshold <= 1.0:
            raise ValueError(
                f"clipunetr presence_threshold must be in [0, 1], got {self.presence_threshold}"
            )
        return CLIPUNetrConfig(
            widths=widths,
            taps=tuple(int(t) for t in taps),
            negative_slope=float(self.negative_slope),
            film=self.film,
            image_block=self.image_block,
            bottleneck=bool(self.bottleneck),
            align_corners=bool(self.align_corners),
            presence=int(self.presence),
            presence_threshold=float(self.presence_threshold),
        )


@register_model(
    "clipunetr",
    CLIPUNetrConfig,
    backbone_defaults={
        "tabletop-tiny": {"widths": (8, 16, 32, 64)},
        "tabletop-tiny-conv": {"widths": (8, 16, 32, 64)},
        "tabletop-micro": {"widths": (4, 8, 8, 16)},
    },
)
class CLIPUNetr(SegmentationModel):
    num_outputs = 6

    def __init__(self, backbone: ClipBackbone, cfg: CLIPUNetrConfig) -> None:
        super().__init__(backbone, cfg.taps)
        d, e, p, a = backbone.width, backbone.embed_dim, backbone.patch_size, cfg.negative_slope
        c1, c2, c3, c4 = cfg.widths
        levels = max(1, round(math.log2(p)))  # x2 steps from the grid to the full size
        self.film = FiLM(e, d)
        self.film_taps = nn.ModuleList(
            FiLM(e, d, identity=True) for _ in range(3 if cfg.film == "all" else 0)
        )
        ac = self.align_corners = cfg.align_corners
        if cfg.image_block == "res":
            self.enc_image: nn.Module = ResConvBlock(3, c1, negative_slope=a)
        else:
            self.enc_image = ConvNormAct(3, c1, negative_slope=a)
        self.enc_taps = nn.ModuleList(
            UpEncoder(d, c, max(1, levels - k), negative_slope=a, align_corners=ac)
            for k, c in ((1, c2), (2, c3), (3, c4))
        )
        c5 = c4 if cfg.bottleneck else d  # width of the grid the decoder starts from
        self.bottleneck: nn.Module = (
            ResConvBlock(d, c4, negative_slope=a) if cfg.bottleneck else nn.Identity()
        )
        self.stages = nn.ModuleList(
            UpStage(cin, cskip, cout, negative_slope=a, align_corners=ac)
            for cin, cskip, cout in ((c5, c4, c4), (c4, c3, c3), (c3, c2, c2), (c2, c1, c1))
        )
        self.sides = nn.ModuleList(nn.Conv2d(c, 1, 3, padding=1) for c in (c5, c4, c3, c2, c1))
        self.fuse = SideFusion(5)
        self.presence: PresenceHead | None = PresenceHead(d, cfg.presence) if cfg.presence else None
        self.presence_threshold = cfg.presence_threshold

    def add_presence_head(self, hidden: int = 64, threshold: float = 0.5) -> PresenceHead:
        """Attach a fresh presence head (``promptservo train-presence`` trains it) and record it
        in the config, so the checkpoint rebuilds with it."""
        self.presence = PresenceHead(self.backbone.width, hidden).to(self.device)
        self.set_presence_threshold(threshold)
        if self.config is not None:
            kwargs = {**self.config.model_kwargs, "presence": int(hidden)}
            self.config = dataclasses.replace(self.config, model_kwargs=kwargs)
        return self.presence

    def set_presence_threshold(self, threshold: float) -> None:
        if not 0.0 <= threshold <= 1.0:
            raise ValueError(f"presence threshold must be in [0, 1], got {threshold}")
        self.presence_threshold = float(threshold)
        if self.config is not None:
            kwargs = {**self.config.model_kwargs, "presence_threshold": float(threshold)}
            self.config = dataclasses.replace(self.config, model_kwargs=kwargs)

    def presence_logits_from_tokens(self, last: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        """(B,) presence logits from the last tap's tokens (B, 1+N, D): what training reuses
        when one image forward serves several prompts."""
        if self.presence is None:
            raise ValueError("this model has no presence head (train one: train-presence)")
        return self.presence(self.film(last[:, 1:], text))

    def decode(
        self,
        images: torch.Tensor,
        feats: list[torch.Tensor],
        grid: tuple[int, int],
        text: torch.Tensor,
    ) -> list[torch.Tensor]:
        return self.decode_with_presence(images, feats, grid, text)[0]

    def decode_with_presence(
        self,
        images: torch.Tensor,
        feats: list[torch.Tensor],
        grid: tuple[int, int],
        text: torch.Tensor,
    ) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        h, w = images.shape[-2:]
        *early, last = feats
        # Skips finest first: image at H, tap1 at H/2, tap2 at H/4, tap3 at H/8.
        skips = [self.enc_image(images.contiguous(memory_format=torch.channels_last))]
        for k, (enc, tok) in enumerate(zip(self.enc_taps, early, strict=True), start=1):
            if self.film_taps:
                g = tokens_to_grid(self.film_taps[k - 1](tok[:, 1:], text), grid, has_cls=False)
            else:
                g = tokens_to_grid(tok, grid)
            skips.append(enc(g, (max(1, h >> k), max(1, w >> k))))
        filmed = self.film(last[:, 1:], text)
        presence = self.presence(filmed) if self.presence is not None else None
        x = self.bottleneck(tokens_to_grid(filmed, grid, has_cls=False))
        features = [x]
        for stage, skip in zip(self.stages, reversed(skips), strict=True):
            x = stage(x, skip)
            features.append(x)
        sides = [
            upsample_to(conv(f), (h, w), self.align_corners)
            for conv, f in zip(self.sides, features, strict=True)
        ]
        return [*sides, self.fuse(sides)], presence
