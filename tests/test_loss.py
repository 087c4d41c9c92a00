"""BASNet hybrid loss: constants, zero at a perfect prediction, monotone, stable."""

from __future__ import annotations

import math

import pytest
import torch
import torch.nn.functional as F

from services.segmenter import HybridLoss, build_model
from services.segmenter.loss import (
    SSIM_C1,
    SSIM_C2,
    band_matrix,
    gaussian_window,
    soft_iou_loss,
    ssim,
    ssim_separable,
)


def disc_mask(b: int = 2, h: int = 48, w: int = 64) -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(h), torch.arange(w), indexing="ij")
    masks = [
        ((yy - h / 2 + 5 * i) ** 2 + (xx - w / 3 - 7 * i) ** 2 < (9 + 3 * i) ** 2) for i in range(b)
    ]
    return torch.stack(masks).unsqueeze(1).float()


def logits_for(prob: torch.Tensor) -> torch.Tensor:
    p = prob.clamp(1e-6, 1 - 1e-6)
    return torch.log(p) - torch.log1p(-p)


def test_constants_and_window() -> None:
    assert pytest.approx((1e-4, 9e-4)) == (SSIM_C1, SSIM_C2)
    w = gaussian_window()
    assert w.shape == (1, 1, 11, 11)
    assert w.sum().item() == pytest.approx(1.0, abs=1e-6)
    g = torch.exp(-(torch.tensor([0.0, 1.0]) ** 2) / (2 * 1.5**2))
    assert (w[0, 0, 5, 6] / w[0, 0, 5, 5]).item() == pytest.approx((g[1] / g[0]).item(), rel=1e-5)


def test_ssim_of_identical_maps_is_one_with_zero_padding() -> None:
    t = disc_mask()
    assert ssim(t, t, gaussian_window()).item() == pytest.approx(1.0, abs=1e-6)
    assert ssim(1 - t, t, gaussian_window()).item() < 0


def test_near_perfect_prediction_has_near_zero_loss() -> None:
    t = disc_mask()
    total, parts = HybridLoss()([12.0 * (2 * t - 1)] * 6, t)
    assert total.item() < 1e-3 * 6
    assert set(parts) == {"loss", "fused", "bce", "ssim", "iou"}
    assert all(abs(v.item()) < 1e-3 * 6 for v in parts.values())  # 1 - SSIM may be -1e-6


def test_loss_grows_monotonically_as_the_prediction_worsens() -> None:
    t = disc_mask()
    loss = HybridLoss()
    # Blend the target towards its complement: 0 = perfect, 1 = fully inverted.
    values = [
        loss(logits_for((1 - a) * t + a * (1 - t)), t)[0].item() for a in torch.linspace(0, 1, 11)
    ]
    assert values[0] < 1e-3
    assert all(b > a for a, b in zip(values, values[1:], strict=False)), values
    # Same for shrinking confidence on a correct prediction and for a growing wrong region.
    conf = [loss(s * (2 * t - 1), t)[0].item() for s in (12.0, 6.0, 3.0, 1.0, 0.25)]
    assert all(b > a for a, b in zip(conf, conf[1:], strict=False)), conf
    flips = []
    for k in (0, 4, 8, 16, 32):
        wrong = t.clone()
        wrong[..., :k] = 1 - wrong[..., :k]
        flips.append(loss(12.0 * (2 * wrong - 1), t)[0].item())
    assert all(b > a for a, b in zip(flips, flips[1:], strict=False)), flips


def test_each_component_matches_its_definition() -> None:
    torch.manual_seed(0)
    t = disc_mask()
    x = torch.randn_like(t) * 3
    p = torch.sigmoid(x)
    _, parts = HybridLoss()(x, t)
    assert parts["bce"].item() == pytest.approx(F.binary_cross_entropy(p, t).item(), rel=1e-5)
    inter, union = (p * t).sum((1, 2, 3)), (p + t - p * t).sum((1, 2, 3))
    iou = (1 - (inter + 1) / (union + 1)).mean()
    assert parts["iou"].item() == pytest.approx(iou.item(), rel=1e-5)
    assert parts["ssim"].item() == pytest.approx(1 - ssim(p, t, gaussian_window()).item(), rel=1e-5)


def test_weights_and_bce_mode() -> None:
    torch.manual_seed(0)
    t = disc_mask()
    outs = [torch.randn_like(t) for _ in range(3)]
    single = [HybridLoss()(o, t)[0] for o in outs]
    total, parts = HybridLoss(weights=(0.5, 1.0, 2.0))(outs, t)
    expected = 0.5 * single[0] + single[1] + 2.0 * single[2]
    assert total.item() == pytest.approx(expected.item(), rel=1e-5)
    assert parts["fused"].item() == pytest.approx(single[2].item(), rel=1e-5)
    bce, bparts = HybridLoss(mode="bce")(outs, t)
    ref = sum(F.binary_cross_entropy_with_logits(o, t) for o in outs)
    assert bce.item() == pytest.approx(ref.item(), rel=1e-5)
    assert set(bparts) == {"loss", "fused", "bce"}
    with pytest.raises(ValueError, match="3 loss weights for 2 outputs"):
        HybridLoss(weights=(1, 1, 1))(outs[:2], t)
    with pytest.raises(ValueError, match="mode"):
        HybridLoss(mode="dice")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="shape"):
        HybridLoss()(outs[0][..., :10], t)


def test_empty_masks_are_finite_and_zero_for_an_empty_prediction() -> None:
    t = torch.zeros(2, 1, 32, 32)
    total, _ = HybridLoss()(torch.full_like(t, -12.0), t)
    assert math.isfinite(total.item()) and total.item() < 0.05
    x = torch.zeros_like(t, requires_grad=True)
    bad, _ = HybridLoss()(x, t)
    bad.backward()
    assert math.isfinite(bad.item()) and bad.item() > total.item() + 0.5
    assert torch.isfinite(x.grad).all()
    assert soft_iou_loss(torch.zeros_like(t), t).item() == 0.0


@pytest.mark.parametrize("dtype", [torch.bfloat16, torch.float16])
def test_low_precision_logits_and_autocast_are_stable(dtype: torch.dtype) -> None:
    torch.manual_seed(0)
    t = disc_mask()
    x32 = torch.randn_like(t) * 30  # saturated logits
    ref, _ = HybridLoss()(x32, t)
    x = x32.to(dtype).requires_grad_(True)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, parts = HybridLoss()([x, x], t)
    assert total.dtype == torch.float32 and torch.isfinite(total)
    assert total.item() == pytest.approx(2 * ref.item(), rel=1e-2)
    total.backward()
    assert torch.isfinite(x.grad.float()).all()
    assert all(torch.isfinite(v) for v in parts.values())


def test_trains_a_model_end_to_end_under_bf16_autocast() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", backbone="tabletop-micro").train()
    x = torch.randn(2, 3, 64, 64)
    t = (torch.rand(2, 1, 64, 64) > 0.7).float()
    t[1] = 0  # a negative prompt: empty mask
    with torch.autocast("cpu", dtype=torch.bfloat16):
        total, _ = HybridLoss()(model.forward_logits(x, model.tokenize(["a", "b"])), t)
    total.backward()
    assert torch.isfinite(total)
    grads = [p.grad for p in model.decoder_parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_separable_ssim_equals_the_depthwise_convolution_and_its_gradient() -> None:
    """HybridLoss blurs with banded matmuls; they must equal the 11x11 convolution."""
    torch.manual_seed(0)
    pred = torch.rand(3, 1, 40, 28, requires_grad=True)
    target = (torch.rand(3, 1, 40, 28) > 0.6).float()
    window = gaussian_window(11, 1.5)
    kernel = window[0, 0].double().sum(dim=1)
    bands = band_matrix(40, kernel).float(), band_matrix(28, kernel).float()
    ref = ssim(pred, target, window)
    fast = ssim_separable(pred, target, *bands)
    assert fast.item() == pytest.approx(ref.item(), rel=1e-5)
    (g_ref,) = torch.autograd.grad(ref, pred)
    (g_fast,) = torch.autograd.grad(fast, pred)
    torch.testing.assert_close(g_fast, g_ref, rtol=1e-4, atol=1e-8)
    m = band_matrix(5, torch.tensor([1.0, 2.0, 3.0]))
    assert m[0].tolist() == [2.0, 3.0, 0.0, 0.0, 0.0] and m[2].tolist() == [0.0, 1.0, 2.0, 3.0, 0.0]
