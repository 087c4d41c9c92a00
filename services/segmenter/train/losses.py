"""A faster HybridLoss for CPU training, equal to :class:`~services.segmenter.loss.HybridLoss`.

The SSIM term blurs five maps per output with an 11x11 Gaussian; as a depthwise convolution
its backward pass dominates a CPU training step (about 3/4 of it for CLIPUNetr's six outputs).
The Gaussian is separable and zero padding is linear, so the same blur is ``G_h @ x @ G_w^T``
with banded (Toeplitz) matrices: two small matmuls, forward and backward, several times
faster. The values equal the convolution's up to float rounding (tested).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F

from services.segmenter.loss import SSIM_C1, SSIM_C2, HybridLoss, soft_iou_loss


def band_matrix(n: int, kernel: torch.Tensor) -> torch.Tensor:
    """(n, n) matrix M with ``(M @ x)[i] = sum_k kernel[k] x[i + k - r]`` (zero padding)."""
    r = kernel.numel() // 2
    i = torch.arange(n)
    offset = i[None, :] - i[:, None] + r
    inside = (offset >= 0) & (offset < kernel.numel())
    m = torch.zeros(n, n, dtype=kernel.dtype)
    m[inside] = kernel[offset[inside]]
    return m


class FastHybridLoss(HybridLoss):
    """:class:`HybridLoss` with the SSIM blur as banded matmuls; same outputs and components."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        w = self.window[0, 0]
        # The window is an outer product g g^T with g summing to 1: its row sums are g.
        self.register_buffer("kernel1d", w.sum(dim=1).contiguous(), persistent=False)
        self._bands: dict[tuple[int, torch.device], torch.Tensor] = {}

    def _band(self, n: int, device: torch.device) -> torch.Tensor:
        key = (n, device)
        m = self._bands.get(key)
        if m is None:
            m = band_matrix(n, self.kernel1d.float().cpu()).to(device)
            self._bands[key] = m
        return m

    def _ssim(self, p: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        h, w = p.shape[-2:]
        gh, gw = self._band(h, p.device), self._band(w, p.device)
        # One batched blur of the five statistics' inputs.
        x = torch.stack([p, t, p * p, t * t, p * t])
        mu_p, mu_t, e_pp, e_tt, e_pt = gh @ x @ gw.T
        mu_pp, mu_tt, mu_pt = mu_p * mu_p, mu_t * mu_t, mu_p * mu_t
        num = (2 * mu_pt + SSIM_C1) * (2 * (e_pt - mu_pt) + SSIM_C2)
        den = (mu_pp + mu_tt + SSIM_C1) * ((e_pp - mu_pp) + (e_tt - mu_tt) + SSIM_C2)
        return (num / den).mean()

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
        with torch.autocast(device_type=outputs[0].device.type, enabled=False):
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
                    terms["ssim"] = 1 - self._ssim(p, t)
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
