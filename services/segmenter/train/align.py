"""Token-text alignment: an auxiliary loss that teaches the image tower what each token shows.

Why: in CLIPUNetr the prompt reaches the image only through FiLM and the decoder, so the image
tower learns which token belongs to which referent only through the decoder's gradient, and
the lost grasps are confident wrong groundings (a marker for a knife, a lemon for a banana).
LSeg (Li et al., 2022) trains per-pixel embeddings to match the text embedding of the label
they show. Here every prompt about a view supervises every token of the last tap directly:
``sigmoid(scale * cos(proj(token), text) + bias)`` against the fraction of the token's cell
that the prompt's mask covers. A sigmoid, not LSeg's softmax over labels, because the prompts
about one view overlap (an object and its part) and may be about nothing in view.

The head is training-only: it is saved in the training state for ``--resume`` and never in
the exported model folder, so inference and the model's architecture do not change.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class TokenTextAlign(nn.Module):
    """(B, N, D) image tokens and (B, K, E) text embeddings -> (B, K, N) alignment logits."""

    def __init__(self, width: int, embed_dim: int, init_scale: float = 10.0) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, embed_dim, bias=False)
        # SigLIP's start: a temperature of 10 and a bias of -5, so an unrelated pair (cosine
        # near 0) starts at p = 0.007, since most (token, prompt) pairs are negatives.
        self.logit_scale = nn.Parameter(torch.tensor(math.log(init_scale)))
        self.logit_bias = nn.Parameter(torch.tensor(-init_scale / 2))

    def forward(self, tokens: torch.Tensor, text: torch.Tensor) -> torch.Tensor:
        if tokens.ndim != 3 or text.ndim != 3 or tokens.shape[0] != text.shape[0]:
            raise ValueError(
                f"want tokens (B, N, D) and text (B, K, E) for the same B; got "
                f"{tuple(tokens.shape)} and {tuple(text.shape)}"
            )
        t = F.normalize(self.proj(self.norm(tokens)), dim=-1)
        e = F.normalize(text.to(t.dtype), dim=-1)
        scale = self.logit_scale.exp().clamp(max=100.0)
        return torch.einsum("bkd,bnd->bkn", e, t) * scale + self.logit_bias


def token_targets(masks: torch.Tensor, grid: tuple[int, int], per_view: int) -> torch.Tensor:
    """(B*K, 1, H, W) masks -> (B, K, gh*gw): each token cell's covered fraction, row-major
    like the tokens (the grid need not divide the image: adaptive pooling spreads the rest)."""
    if masks.ndim != 4 or masks.shape[1] != 1 or masks.shape[0] % per_view:
        raise ValueError(f"want masks (B*{per_view}, 1, H, W), got {tuple(masks.shape)}")
    cover = F.adaptive_avg_pool2d(masks.float(), grid).flatten(1)
    return cover.view(masks.shape[0] // per_view, per_view, -1)


def alignment_loss(logits: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Mean BCE over (token, prompt) pairs, the covered fraction as a soft label; float32 with
    autocast off, as the hybrid loss is."""
    if logits.shape != targets.shape:
        raise ValueError(f"logits {tuple(logits.shape)} != targets {tuple(targets.shape)}")
    with torch.autocast(logits.device.type, enabled=False):
        return F.binary_cross_entropy_with_logits(logits.float(), targets.float())
