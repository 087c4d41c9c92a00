"""Small building blocks shared by the decoders (UNETR/BASNet/CLIPSeg style)."""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import nn


class InstanceNorm(nn.GroupNorm):
    """Affine instance norm (the release's norm), as ``GroupNorm(C, C)`` on centred input.

    One group per channel normalises each sample's channel over H x W, exactly InstanceNorm2d
    with ``affine=True``; PyTorch's CPU GroupNorm kernel is ~4x faster than InstanceNorm2d
    (which runs batch_norm on a reshaped copy) and keeps channels-last tensors channels-last.
    That kernel takes the variance in one pass (E[x^2] - E[x]^2) in float32, which loses the
    digits of a channel whose mean is far larger than its spread: on version 5 of the shipped
    model eager float32 maps were up to 1.15 logits from float64 while ONNX Runtime's were
    within 4e-3. Subtracting the channel mean first (the norm does not change, it is shift
    invariant) brings eager to 1.6e-3 for ~5 % more time. ONNX Runtime's own norm is exact
    enough, so an ONNX export traces the plain norm and the graph stays as it was.
    """

    def __init__(self, channels: int) -> None:
        super().__init__(channels, channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not torch.onnx.is_in_onnx_export():
            x = x - x.mean(dim=(2, 3), keepdim=True)
        return super().forward(x)


def instance_norm(channels: int) -> InstanceNorm:
    """The decoders' norm: :class:`InstanceNorm` (state dict keys ``weight``, ``bias``)."""
    return InstanceNorm(channels)


class ConvNormAct(nn.Sequential):
    """3x3 conv -> InstanceNorm -> LeakyReLU, the UNETR unit (norm as in the release)."""

    def __init__(
        self, cin: int, cout: int, kernel_size: int = 3, negative_slope: float = 0.01
    ) -> None:
        super().__init__(
            nn.Conv2d(cin, cout, kernel_size, padding=kernel_size // 2, bias=False),
            instance_norm(cout),
            nn.LeakyReLU(negative_slope, inplace=True),
        )


class ResConvBlock(nn.Module):
    """UNETR's residual unit: two 3x3 conv+norm, a 1x1 projection when widths differ."""

    def __init__(self, cin: int, cout: int, negative_slope: float = 0.01) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1, bias=False)
        self.norm1 = instance_norm(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=False)
        self.norm2 = instance_norm(cout)
        self.act = nn.LeakyReLU(negative_slope, inplace=True)
        self.skip: nn.Module = nn.Identity()
        if cin != cout:
            self.skip = nn.Sequential(nn.Conv2d(cin, cout, 1, bias=False), instance_norm(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.act(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return self.act(y + self.skip(x))


class ConvStem(nn.Sequential):
    """Pixels to ViT tokens by 3x3 stride-2 convolutions instead of one patchify convolution.

    ``log2(patch_size)`` layers halve the image each (channels ``width / 2**k`` up to ``width /
    2``, BatchNorm, ReLU), then a 1x1 convolution to ``width``: the same ``(B, width, H / p,
    W / p)`` grid as CLIP's ``conv1``, so the transformer after it is unchanged. Xiao et al.
    (2021) found such a stem makes a ViT trained from scratch converge faster and less
    sensitively to its optimiser settings; on a CPU budget that is the point.
    """

    def __init__(self, width: int, patch_size: int, in_channels: int = 3) -> None:
        n = patch_size.bit_length() - 1
        if patch_size < 4 or 1 << n != patch_size:
            raise ValueError(f"ConvStem needs a power-of-two patch_size >= 4, got {patch_size}")
        layers: list[nn.Module] = []
        cin = in_channels
        for k in range(n):
            cout = max(8, width >> (n - k))
            layers += [
                nn.Conv2d(cin, cout, 3, stride=2, padding=1, bias=False),
                nn.BatchNorm2d(cout),
                nn.ReLU(inplace=True),
            ]
            cin = cout
        layers.append(nn.Conv2d(cin, width, 1))
        super().__init__(*layers)


def upsample_to(x: torch.Tensor, size: Sequence[int], align_corners: bool = False) -> torch.Tensor:
    """Bilinear resize to ``size`` (a no-op when already there); ``align_corners=True`` is the
    official release's upsampling."""
    size = (int(size[0]), int(size[1]))
    if tuple(x.shape[-2:]) == size:
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=align_corners)


class UpEncoder(nn.Module):
    """UNETR's extra encoder on a token grid: ``steps`` x (upsample x2, ConvNormAct).

    The last step lands exactly on the requested size, so patch sizes that are not powers of
    two (ViT-*-14) still produce skips that match the decoder.
    """

    def __init__(
        self,
        cin: int,
        cout: int,
        steps: int,
        negative_slope: float = 0.01,
        align_corners: bool = False,
    ) -> None:
        super().__init__()
        if steps < 1:
            raise ValueError("UpEncoder needs at least one step")
        self.align_corners = align_corners
        self.stages = nn.ModuleList(
            ConvNormAct(cin if i == 0 else cout, cout, negative_slope=negative_slope)
            for i in range(steps)
        )

    def forward(self, x: torch.Tensor, size: Sequence[int]) -> torch.Tensor:
        n = len(self.stages)
        for i, stage in enumerate(self.stages):
            target = size if i == n - 1 else (x.shape[-2] * 2, x.shape[-1] * 2)
            x = stage(upsample_to(x, target, self.align_corners))
        return x


class UpStage(nn.Module):
    """Decoder stage: upsample to the skip's size, ConvNormAct, concat skip, ResConvBlock."""

    def __init__(
        self,
        cin: int,
        cskip: int,
        cout: int,
        negative_slope: float = 0.01,
        align_corners: bool = False,
    ) -> None:
        super().__init__()
        self.align_corners = align_corners
        self.up_conv = ConvNormAct(cin, cout, negative_slope=negative_slope)
        self.block = ResConvBlock(cout + cskip, cout, negative_slope=negative_slope)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = self.up_conv(upsample_to(x, skip.shape[-2:], self.align_corners))
        return self.block(torch.cat([x, skip], dim=1))


class FiLM(nn.Module):
    """Feature-wise linear modulation: ``gamma(c) * x + beta(c)`` over the last dim of x.

    ``x`` is (B, N, D) tokens; ``c`` is (B, E) conditioning (the projected text embedding).
    """

    def __init__(self, cond_dim: int, dim: int, identity: bool = False) -> None:
        super().__init__()
        self.gamma = nn.Linear(cond_dim, dim)
        self.beta = nn.Linear(cond_dim, dim)
        if identity:
            # Starts as x -> x whatever the text, so adding FiLM to a trained model (or to a
            # tap whose features the decoder already uses) changes nothing until it learns.
            for lin, bias in ((self.gamma, 1.0), (self.beta, 0.0)):
                nn.init.zeros_(lin.weight)
                nn.init.constant_(lin.bias, bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.gamma(cond).unsqueeze(1) * x + self.beta(cond).unsqueeze(1)


class SideFusion(nn.Module):
    """BASNet fusion: 1x1 conv over the stacked side logits.

    Initialised to the mean of the sides, so an untrained fused map is a plain average and the
    fused branch starts from a sensible point.
    """

    def __init__(self, n_sides: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(n_sides, 1, 1)
        nn.init.constant_(self.conv.weight, 1.0 / n_sides)
        nn.init.zeros_(self.conv.bias)

    def forward(self, sides: Sequence[torch.Tensor]) -> torch.Tensor:
        # The 1x1 conv written as a weighted sum: same maths, ~20x faster on CPU than a
        # oneDNN convolution with one output channel.
        x = torch.cat(list(sides), dim=1)
        w = self.conv.weight.view(1, -1, 1, 1).to(x.dtype)
        return (x * w).sum(dim=1, keepdim=True) + self.conv.bias.view(1, 1, 1, 1).to(x.dtype)


class TokenMLP(nn.Sequential):
    """Linear -> ReLU -> Linear on tokens (CLIP-Deconv's small MLP)."""

    def __init__(self, dim: int, hidden: int) -> None:
        super().__init__(nn.Linear(dim, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, dim))


class PresenceHead(nn.Module):
    """Is the prompt's referent in view at all? One logit per image, from text-conditioned tokens.

    Why: a segmentation decoder answers every prompt with *some* mask, so a prompt about a
    thing that is not there ("the stapler") sends the servo after a false one. The head scores
    each FiLM-ed token (LayerNorm, a two-layer MLP) and takes the maximum: present means "some
    patch is the referent", the multiple-instance view of detection. It reads the tokens the
    decoder reads and adds ~13k parameters on the tiny backbone; it is trained after the rest,
    on frozen features (``promptservo train-presence``), so adding it never changes a map.
    """

    def __init__(self, width: int, hidden: int = 64) -> None:
        super().__init__()
        if hidden < 1:
            raise ValueError(f"presence head hidden width must be >= 1, got {hidden}")
        self.norm = nn.LayerNorm(width)
        self.mlp = nn.Sequential(nn.Linear(width, hidden), nn.GELU(), nn.Linear(hidden, 1))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """(B, N, D) tokens without the class token -> (B,) presence logits."""
        return self.mlp(self.norm(tokens)).squeeze(-1).amax(dim=1)
