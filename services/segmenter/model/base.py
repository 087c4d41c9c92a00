"""The interface every segmentation model of the family shares.

Design choice (logits vs probabilities): decoders produce *logits*. ``forward_logits`` is what
training uses (``HybridLoss`` applies BCE-with-logits, which stays finite under bf16/fp16
autocast, and the sigmoid itself inside the loss, in float32). ``forward`` returns the
probability maps (``sigmoid`` of each logit map), the spec's contract for callers; the
:class:`~services.segmenter.inference.Segmenter` uses ``forward``. Both return a list of
(B, 1, H, W) maps at the input size with the fused map last; single-output models return a
one-element list, so callers never branch on the variant.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import torch
from torch import nn

from services.segmenter.model.backbone import ClipBackbone
from services.segmenter.model.config import ModelConfig


class SegmentationModel(nn.Module):
    """A frozen-by-default CLIP backbone tapped at ``taps`` plus a text-conditioned decoder."""

    #: number of maps returned (sides + fused); set by subclasses
    num_outputs: int = 1

    def __init__(self, backbone: ClipBackbone, taps: Sequence[int]) -> None:
        super().__init__()
        self.backbone = backbone
        self.taps = tuple(int(t) for t in taps)
        if list(self.taps) != sorted(set(self.taps)):
            raise ValueError(f"taps must be strictly increasing 1-based blocks, got {self.taps}")
        if self.taps[0] < 1 or self.taps[-1] > backbone.depth:
            raise ValueError(f"taps {self.taps} must lie in 1..{backbone.depth}")
        # Set by build_model / load_checkpoint: the recipe this model rebuilds from.
        self.config: ModelConfig | None = None

    # --- text ------------------------------------------------------------------------------
    def tokenize(self, prompts: str | Sequence[str]) -> torch.Tensor:
        """(B, context_length) int64 tokens, on the CPU."""
        return self.backbone.tokenize(prompts)

    def encode_text(self, tokens: torch.Tensor) -> torch.Tensor:
        """Projected CLIP text embedding (B, embed_dim); cache it to skip the text tower."""
        return self.backbone.encode_text(tokens.to(self.device))

    # --- forward ---------------------------------------------------------------------------
    def forward_logits(
        self,
        images: torch.Tensor,
        tokens: torch.Tensor | None = None,
        *,
        text_embedding: torch.Tensor | None = None,
    ) -> list[torch.Tensor]:
        """Logit maps, each (B, 1, H, W), fused last.

        ``images`` are CLIP-normalised (B, 3, H, W) with H, W multiples of the patch size;
        pass either ``tokens`` (B, L) or a precomputed ``text_embedding`` (B, embed_dim).
        """
        return self.forward_with_presence(images, tokens, text_embedding=text_embedding)[0]

    def forward_with_presence(
        self,
        images: torch.Tensor,
        tokens: torch.Tensor | None = None,
        *,
        text_embedding: torch.Tensor | None = None,
    ) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """:meth:`forward_logits` plus (B,) presence logits, ``None`` without a presence head."""
        if (tokens is None) == (text_embedding is None):
            raise ValueError("pass exactly one of tokens or text_embedding")
        if text_embedding is None:
            text_embedding = self.encode_text(tokens)
        if text_embedding.shape != (images.shape[0], self.backbone.embed_dim):
            raise ValueError(
                f"text embedding {tuple(text_embedding.shape)} does not match batch "
                f"{images.shape[0]} x embed_dim {self.backbone.embed_dim}"
            )
        grid = self.backbone.grid_for(images.shape[2], images.shape[3])
        feats = self.backbone.forward_tokens(images, self.taps)
        return self.decode_with_presence(images, feats, grid, text_embedding)

    @property
    def has_presence(self) -> bool:
        """Whether the model says if a referent is in view at all (a trained presence head)."""
        return getattr(self, "presence", None) is not None

    def forward(
        self,
        images: torch.Tensor,
        tokens: torch.Tensor | None = None,
        *,
        text_embedding: torch.Tensor | None = None,
    ) -> list[torch.Tensor]:
        """Probability maps (sigmoid of :meth:`forward_logits`), fused last."""
        return self.probs(self.forward_logits(images, tokens, text_embedding=text_embedding))

    @staticmethod
    def probs(logits: Sequence[torch.Tensor]) -> list[torch.Tensor]:
        return [torch.sigmoid(x) for x in logits]

    def decode(
        self,
        images: torch.Tensor,
        feats: list[torch.Tensor],
        grid: tuple[int, int],
        text: torch.Tensor,
    ) -> list[torch.Tensor]:
        """Map the tapped tokens (each (B, 1+N, D), shallow first) to logit maps."""
        raise NotImplementedError

    def decode_with_presence(
        self,
        images: torch.Tensor,
        feats: list[torch.Tensor],
        grid: tuple[int, int],
        text: torch.Tensor,
    ) -> tuple[list[torch.Tensor], torch.Tensor | None]:
        """:meth:`decode` plus presence logits; models without a presence head give ``None``."""
        return self.decode(images, feats, grid, text), None

    # --- parameters ------------------------------------------------------------------------
    def decoder_parameters(self) -> Iterator[nn.Parameter]:
        """Parameters outside the backbone (what a frozen-backbone optimiser trains)."""
        for name, p in self.named_parameters():
            if not name.startswith("backbone."):
                yield p

    def parameter_counts(self) -> dict[str, int]:
        """Parameter counts: backbone, decoder, trainable (requires_grad)."""
        backbone = sum(p.numel() for p in self.backbone.parameters())
        decoder = sum(p.numel() for p in self.decoder_parameters())
        trainable = sum(p.numel() for p in self.parameters() if p.requires_grad)
        return {"backbone": backbone, "decoder": decoder, "trainable": trainable}

    @property
    def device(self) -> torch.device:
        return self.backbone.clip.visual.class_embedding.device  # every stem has it
