"""BASNet's hybrid loss (paper Eqs. 3-4): per output BCE + (1 - SSIM) + IoU, summed with weights.

Departures from BASNet, on purpose:

- It takes *logits*: BCE is ``binary_cross_entropy_with_logits`` (the same value as BCE on
  ``sigmoid(logits)``, but finite for saturated logits) and SSIM/IoU use ``sigmoid(logits)``.
- Everything is computed in float32 with autocast disabled, so bf16/fp16 training is stable.
- SSIM's Gaussian blur runs as two banded (Toeplitz) matrix products, ``G_h @ x @ G_w^T``:
  the window is separable and zero padding is linear, so the values equal the depthwise 11x11
  convolution of :func:`ssim` up to float rounding, while the backward pass on CPU is several
  times faster (the convolution's backward took about 3/4 of a CLIPUNetr training step).
- IoU is smoothed, ``1 - (I + s) / (U + s)`` with ``s = iou_smooth`` (1 pixel by default), so
  an empty mask (common with negative prompts) scores 0 for an empty prediction instead of
  0/0, and the loss stays finite.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2


def gaussian_window(size: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """(1, 1, size, size) Gaussian kernel normalised to sum 1."""
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :]).float().view(1, 1, size, size)


def ssim(pred: torch.Tensor, target: torch.Tensor, window: torch.Tensor) -> torch.Tensor:
    """Mean SSIM of (B, C, H, W) maps in [0, 1]: depthwise Gaussian window, zero padding."""
    c = pred.shape[1]
    w = window.to(pred).expand(c, 1, -1, -1)
    pad = window.shape[-1] // 2

    def blur(x: torch.Tensor) -> torch.Tensor:
        return F.conv2d(x, w, padding=pad, groups=c)

    mu_p, mu_t = blur(pred), blur(target)
    mu_pp, mu_tt, mu_pt = mu_p * mu_p, mu_t * mu_t, mu_p * mu_t
    var_p = blur(pred * pred) - mu_pp
    var_t = blur(target * target) - mu_tt
    cov = blur(pred * target) - mu_pt
    num = (2 * mu_pt + SSIM_C1) * (2 * cov + SSIM_C2)
    den = (mu_pp + mu_tt + SSIM_C1) * (var_p + var_t + SSIM_C2)
    return (num / den).mean()


def band_matrix(n: int, kernel: torch.Tensor) -> torch.Tensor:
    """(n, n) matrix M with ``(M @ x)[i] = sum_k kernel[k] x[i + k - r]`` (zero padding)."""
    r = kernel.numel() // 2
    i = torch.arange(n)
    offset = i[None, :] - i[:, None] + r
    inside = (offset >= 0) & (offset < kernel.numel())
    m = torch.zeros(n, n, dtype=kernel.dtype)
    m[inside] = kernel[offset[inside]]
    return m


def ssim_separable(
    pred: torch.Tensor, target: torch.Tensor, band_h: torch.Tensor, band_w: torch.Tensor
) -> torch.Tensor:
    """:func:`ssim` with the blur as ``band_h @ x @ band_w^T`` (see :func:`band_matrix`)."""
    x = torch.stack([pred, target, pred * pred, target * target, pred * target])
    mu_p, mu_t, e_pp, e_tt, e_pt = band_h @ x @ band_w.T
    mu_pp, mu_tt, mu_pt = mu_p * mu_p, mu_t * mu_t, mu_p * mu_t
    num = (2 * mu_pt + SSIM_C1) * (2 * (e_pt - mu_pt) + SSIM_C2)
    den = (mu_pp + mu_tt + SSIM_C1) * ((e_pp - mu_pp) + (e_tt - mu_tt) + SSIM_C2)
    return (num / den).mean()


def soft_iou_loss(pred: torch.Tensor, target: torch.Tensor, smooth: float = 1.0) -> torch.Tensor:
    """Per-image ``1 - (I + s) / (U + s)`` on probabilities, averaged over the batch."""
    dims = tuple(range(1, pred.ndim))
    inter = (pred * target).sum(dims)
    union = pred.sum(dims) + target.sum(dims) - inter
    return (1 - (inter + smooth) / (union + smooth)).mean()


class HybridLoss(nn.Module):
    """Weighted sum over a model's outputs of BCE + (1 - SSIM) + IoU (``mode="hybrid"``) or BCE
    alone (``mode="bce"``, the paper's CLIP-Deconv-BCE ablation).

    Call with the list returned by ``model.forward_logits`` (fused last) and a target mask
    (B, 1, H, W) or (B, H, W) in [0, 1]. Returns ``(total, components)``; components are
    detached float32 scalars for logging: the weighted sums ``bce``/``ssim``/``iou`` over all
    outputs and ``fused`` (the last output's own hybrid or BCE term).
    """

    def __init__(
        self,
        mode: Literal["hybrid", "bce"] = "hybrid",
        weights: Sequence[float] | None = None,
        window_size: int = 11,
        sigma: float = 1.5,
        iou_smooth: float = 1.0,
    ) -> None:
        super().__init__()
        if mode not in ("hybrid", "bce"):
            raise ValueError(f"mode must be 'hybrid' or 'bce', got {mode!r}")
        self.mode = mode
        self.weights = tuple(float(w) for w in weights) if weights is not None else None
        self.iou_smooth = float(iou_smooth)
        self.register_buffer("window", gaussian_window(window_size, sigma), persistent=False)
        # The window is an outer product g g^T with g summing to 1: its row sums are g.
        self._kernel1d = self.window[0, 0].double().sum(dim=1)
        self._bands: dict[tuple[int, str], torch.Tensor] = {}

    def _band(self, n: int, device: torch.device) -> torch.Tensor:
        key = (n, str(device))
        m = self._bands.get(key)
        if m is None:
            m = band_matrix(n, self._kernel1d).float().to(device)
            self._bands[key] = m
        return m

    def forward(
        self, logits: torch.Tensor | Sequence[torch.Tensor], target: torch.Tensor
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        outputs = [logits] if isinstance(logits, torch.Tensor) else list(logits)
        if not outputs:
            raise ValueError("no outputs to score")
        weights = self.weights if self.weights is not None else (1.0,) * len(outputs)
        if len(weights) != len(outputs):
            raise ValueError(f"{len(weights)} loss weights for {len(outputs)} outputs")
        if target.ndim == 3:
            target = target.unsqueeze(1)
        device_type = outputs[0].device.type
        with torch.autocast(device_type=device_type, enabled=False):
            t = target.float()
            total = t.new_zeros(())
            sums = {k: t.new_zeros(()) for k in ("bce", "ssim", "iou")}
            fused = t.new_zeros(())
            for i, (x, w) in enumerate(zip(outputs, weights, strict=True)):
                if x.shape != t.shape:
                    raise ValueError(
                        f"output {i} has shape {tuple(x.shape)} but the target {tuple(t.shape)}"
                    )
                x = x.float()
                terms = {"bce": F.binary_cross_entropy_with_logits(x, t)}
                if self.mode == "hybrid":
                    p = torch.sigmoid(x)
                    h, w_ = p.shape[-2:]
                    bands = self._band(h, p.device), self._band(w_, p.device)
                    terms["ssim"] = 1 - ssim_separable(p, t, *bands)
                    terms["iou"] = soft_iou_loss(p, t, self.iou_smooth)
                term = sum(terms.values())
                total = total + w * term
                for k, v in terms.items():
                    sums[k] = sums[k] + w * v.detach()
                if i == len(outputs) - 1:
                    fused = term.detach()
        components = {"loss": total.detach(), "fused": fused, "bce": sums["bce"]}
        if self.mode == "hybrid":
            components.update(ssim=sums["ssim"], iou=sums["iou"])
        return total, components
