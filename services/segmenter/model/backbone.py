"""The CLIP backbone: an open_clip CLIP whose ViT is tapped at chosen blocks, at any input size.

Why not ``VisionTransformer.forward_intermediates``: it cannot change the input size (the
positional embedding is fixed at build time) and, unless ``stop_early``, runs every block. Our
own loop over ``visual.transformer.resblocks`` reuses open_clip's modules unchanged, stops at
the deepest tap, and adds a bicubic positional-embedding resize cached per grid size.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence
from pathlib import Path

import open_clip
import torch
import torch.nn.functional as F
from open_clip.transformer import VisionTransformer
from torch import nn
from torch.utils.checkpoint import checkpoint

from services.segmenter.model.blocks import ConvStem
from services.segmenter.model.config import BackboneConfig
from services.segmenter.model.weights import load_clip_weights

#: open_clip majors whose ViT internals (``transformer.batch_first``, ``resblocks``, the
#: attention's state-dict keys) this module and the shipped weights were built against.
SUPPORTED_OPEN_CLIP_MAJOR = 3


def check_open_clip_version(version: str) -> None:
    """A clear error instead of a failure deep inside the tapped forward pass.

    open_clip 4 rewrote its transformer blocks (no ``batch_first``, its own attention module),
    which the tapping loop below relies on.
    """
    major = int(version.split(".")[0])
    if major != SUPPORTED_OPEN_CLIP_MAJOR:
        raise ImportError(
            f"open_clip_torch {version} is installed, but promptservo's CLIP backbone needs "
            f"open_clip_torch {SUPPORTED_OPEN_CLIP_MAJOR}.x (its ViT internals changed in 4.0); "
            f"run: pip install 'open_clip_torch>={SUPPORTED_OPEN_CLIP_MAJOR}.0,"
            f"<{SUPPORTED_OPEN_CLIP_MAJOR + 1}'"
        )


check_open_clip_version(open_clip.__version__)


@functools.lru_cache(maxsize=8)
def _tokenizer(context_length: int) -> open_clip.SimpleTokenizer:
    # The BPE vocabulary ships inside the open_clip wheel: no network.
    return open_clip.SimpleTokenizer(context_length=context_length)


def resize_pos_embed(
    pos: torch.Tensor, native_grid: tuple[int, int], grid: tuple[int, int]
) -> torch.Tensor:
    """Bicubic resize of a (1 + gh*gw, D) positional embedding; the class position is kept."""
    if tuple(grid) == tuple(native_grid):
        return pos
    cls_pos, grid_pos = pos[:1], pos[1:]
    d = pos.shape[-1]
    grid_pos = grid_pos.reshape(1, native_grid[0], native_grid[1], d).permute(0, 3, 1, 2)
    # antialias=True like open_clip's load-time resize, so the result equals create_model(...,
    # force_image_size=N) on the same weights.
    grid_pos = F.interpolate(
        grid_pos.float(), size=grid, mode="bicubic", align_corners=False, antialias=True
    ).to(pos.dtype)
    grid_pos = grid_pos.permute(0, 2, 3, 1).reshape(grid[0] * grid[1], d)
    return torch.cat([cls_pos, grid_pos], dim=0)


class ClipBackbone(nn.Module):
    """open_clip CLIP with per-block ViT token taps and a text encoder.

    Frozen by default (``requires_grad=False`` and run without autograd, the paper's setting);
    ``finetune=True`` trains it. Weights come only from a local file (``pretrained=PATH``, any
    format :mod:`services.segmenter.model.weights` reads: OpenAI's or open_clip's), never from a
    download.
    """

    def __init__(
        self,
        config: BackboneConfig,
        pretrained: str | Path | None = None,
        finetune: bool = False,
    ) -> None:
        super().__init__()
        self.config = config
        cls = open_clip.CustomTextCLIP if config.custom_text else open_clip.CLIP
        self.clip = cls(**config.open_clip_kwargs())
        if not isinstance(self.clip.visual, VisionTransformer):
            raise ValueError(f"backbone {config.name!r} has no open_clip VisionTransformer")
        if config.stem == "conv":
            if pretrained is not None:
                raise ValueError(
                    f"backbone {config.name!r} has a conv stem, which CLIP weights do not fit "
                    "(they hold a patchify conv1); train it from scratch, or use a backbone "
                    "with the patch stem to load CLIP weights"
                )
            # Same output grid as conv1, so forward_tokens and every decoder are unchanged.
            self.clip.visual.conv1 = ConvStem(config.width, config.patch_size)
        if pretrained is not None:
            # OpenAI's TorchScript release or an open_clip checkpoint; strict, never downloaded.
            load_clip_weights(self.clip, Path(pretrained), quick_gelu=config.quick_gelu)
        self.finetune = finetune
        self.clip.requires_grad_(finetune)
        self._pos_cache: dict[tuple, torch.Tensor] = {}

    # --- facts -----------------------------------------------------------------------------
    @property
    def width(self) -> int:
        return self.config.width

    @property
    def embed_dim(self) -> int:
        return self.config.embed_dim

    @property
    def patch_size(self) -> int:
        return self.config.patch_size

    @property
    def depth(self) -> int:
        return len(self.clip.visual.transformer.resblocks)

    @property
    def context_length(self) -> int:
        return self.config.context_length

    def grid_for(self, height: int, width: int) -> tuple[int, int]:
        p = self.patch_size
        if height % p or width % p:
            raise ValueError(
                f"input size {height}x{width} is not a multiple of the patch size {p}; "
                f"resize to e.g. {max(p, round(height / p) * p)}x{max(p, round(width / p) * p)}"
            )
        return (height // p, width // p)

    def train(self, mode: bool = True) -> ClipBackbone:
        # A frozen backbone stays in eval mode (no patch dropout) whatever the decoder does.
        super().train(mode and self.finetune)
        return self

    # --- text ------------------------------------------------------------------------------
    def tokenize(self, prompts: str | Sequence[str]) -> torch.Tensor:
        """(B, context_length) int64 tokens; long prompts are truncated (EOT kept)."""
        if isinstance(prompts, str):
            prompts = [prompts]
        return _tokenizer(self.context_length)(list(prompts))

    def encode_text(self, tokens: torch.Tensor) -> torch.Tensor:
        """Projected (not normalised) CLIP text embedding, (B, embed_dim)."""
        if tokens.ndim != 2 or tokens.shape[1] != self.context_length:
            raise ValueError(
                f"tokens must be (B, {self.context_length}) from tokenize(); got "
                f"{tuple(tokens.shape)}"
            )
        with torch.set_grad_enabled(self.finetune and torch.is_grad_enabled()):
            return self.clip.encode_text(tokens)

    # --- vision ----------------------------------------------------------------------------
    def positional_embedding(self, grid: tuple[int, int]) -> torch.Tensor:
        """The positional embedding for a token grid; cached unless it is being trained."""
        pos = self.clip.visual.positional_embedding
        native = self.config.grid_size
        if pos.requires_grad and torch.is_grad_enabled():
            return resize_pos_embed(pos, native, grid)
        # _version changes on in-place updates (optimizer steps, load_state_dict).
        key = (grid, pos.device, pos.dtype, pos.data_ptr(), pos._version)
        cached = self._pos_cache.get(key)
        if cached is None:
            self._pos_cache = {k: v for k, v in self._pos_cache.items() if k[1:] == key[1:]}
            cached = resize_pos_embed(pos.detach(), native, grid)
            self._pos_cache[key] = cached
        return cached

    def forward_tokens(self, images: torch.Tensor, taps: Sequence[int]) -> list[torch.Tensor]:
        """Raw outputs (no final LN) of the 1-based blocks ``taps``, each (B, 1 + gh*gw, D).

        Only blocks up to ``max(taps)`` run. Token 0 is the class token.
        """
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (B, 3, H, W); got {tuple(images.shape)}")
        grid = self.grid_for(images.shape[2], images.shape[3])
        taps = sorted(set(int(t) for t in taps))
        if not taps or taps[0] < 1 or taps[-1] > self.depth:
            raise ValueError(f"taps {taps} must lie in 1..{self.depth}")
        visual = self.clip.visual
        with torch.set_grad_enabled(self.finetune and torch.is_grad_enabled()):
            x = visual.conv1(images)  # (B, D, gh, gw)
            x = x.flatten(2).transpose(1, 2)
            cls = visual.class_embedding.to(x.dtype).view(1, 1, -1).expand(x.shape[0], -1, -1)
            x = torch.cat([cls, x], dim=1)
            x = x + self.positional_embedding(grid).to(x.dtype)
            x = visual.patch_dropout(x)
            x = visual.ln_pre(x)
            transformer = visual.transformer
            if not transformer.batch_first:
                x = x.transpose(0, 1)
            out: list[torch.Tensor] = []
            wanted = set(taps)
            for i, block in enumerate(transformer.resblocks[: taps[-1]], start=1):
                if transformer.grad_checkpointing and torch.is_grad_enabled():
                    x = checkpoint(block, x, None, None, None, use_reentrant=False)
                else:
                    x = block(x)
                if i in wanted:
                    out.append(x if transformer.batch_first else x.transpose(0, 1))
        return out

    def set_grad_checkpointing(self, enable: bool = True) -> None:
        self.clip.set_grad_checkpointing(enable)


def tokens_to_grid(
    tokens: torch.Tensor, grid: tuple[int, int], has_cls: bool = True
) -> torch.Tensor:
    """(B, [1 +] gh*gw, D) tokens -> (B, D, gh, gw) grid, the class token dropped."""
    b, n, d = tokens.shape
    if n != int(has_cls) + grid[0] * grid[1]:
        raise ValueError(f"{n} tokens do not match a {grid} grid (class token: {has_cls})")
    if has_cls:
        tokens = tokens[:, 1:]
    # A channels-last view, no copy: the convolutions downstream prefer that layout on CPU.
    return tokens.reshape(b, grid[0], grid[1], d).permute(0, 3, 1, 2)
