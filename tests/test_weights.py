"""Bring your own weights: CLIP files in OpenAI's or open_clip's layout, and the official
CLIPUNetr release's checkpoint layout converted by ``promptservo convert``.

Everything is synthetic and small (random weights, no download): the OpenAI-layout files are
made here the way OpenAI ships them (fp16 tensors plus ``input_resolution``/``context_length``/
``vocab_size``, or a TorchScript archive), and open_clip's own loaders are the reference. The
release layout is written here as its own small module (InstanceNorm2d, aligned-corner
resizes), independent of the project's blocks, so the converted model must reproduce its
outputs, not merely load.
"""

from __future__ import annotations

import copy
from pathlib import Path

import open_clip
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file
from torch import nn

from services.cli import main as cli_main
from services.segmenter.checkpoint import load_checkpoint
from services.segmenter.model import BackboneConfig, ClipBackbone
from services.segmenter.model.release import ReleaseLayoutError, release_key
from services.segmenter.model.weights import WeightsError, read_state_dict

pytestmark = pytest.mark.timeout(300)

# A CLIP ViT small enough for CPU tests, with OpenAI's conventions (64-wide heads, QuickGELU),
# so that open_clip's OpenAI builder infers exactly this architecture from the weights.
TINY = {
    "name": "tiny-openai",
    "embed_dim": 32,
    "quick_gelu": True,
    "vision_cfg": {"image_size": 64, "layers": 4, "width": 64, "head_width": 64, "patch_size": 16},
    "text_cfg": {"context_length": 16, "vocab_size": 49408, "width": 64, "heads": 1, "layers": 1},
}
OPENAI_METADATA = ("input_resolution", "context_length", "vocab_size")


def tiny_config(**over: object) -> BackboneConfig:
    return BackboneConfig.from_dict({**copy.deepcopy(TINY), **over})


def random_clip(seed: int = 0) -> open_clip.CLIP:
    """A tiny CLIP with every parameter random (open_clip zero-inits some; not here)."""
    torch.manual_seed(seed)
    clip = open_clip.CLIP(**tiny_config().open_clip_kwargs())
    with torch.no_grad():
        for name, p in clip.named_parameters():
            if name == "logit_scale":
                continue
            p.copy_(torch.randn_like(p) * (0.5 if p.ndim == 1 else 0.08))
    return clip.eval()


def openai_state_dict(clip: nn.Module) -> dict[str, torch.Tensor]:
    """``clip``'s weights as OpenAI ships them: fp16, with its three metadata entries."""
    sd = {k: v.detach().clone().half() for k, v in clip.state_dict().items()}
    sd["input_resolution"] = torch.tensor(TINY["vision_cfg"]["image_size"])
    sd["context_length"] = torch.tensor(TINY["text_cfg"]["context_length"])
    sd["vocab_size"] = torch.tensor(TINY["text_cfg"]["vocab_size"])
    return sd


def inputs(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(2, 3, 64, 64, generator=g)
    tokens = open_clip.SimpleTokenizer(context_length=16)(["a yellow banana", "the red marker"])
    return images, tokens


def block_outputs(clip: nn.Module, images: torch.Tensor) -> list[torch.Tensor]:
    """Every ViT block's raw output (B, 1 + N, D), through forward hooks on open_clip's model."""
    out: list[torch.Tensor] = []
    transformer = clip.visual.transformer
    hooks = [
        b.register_forward_hook(
            lambda _m, _i, o: out.append(o if transformer.batch_first else o.transpose(0, 1))
        )
        for b in transformer.resblocks
    ]
    try:
        with torch.no_grad():
            clip.encode_image(images)
    finally:
        for h in hooks:
            h.remove()
    return out


def assert_backbone_matches(backbone: ClipBackbone, reference: nn.Module) -> None:
    images, tokens = inputs()
    with torch.no_grad():
        ours_text = backbone.encode_text(tokens)
        ref_text = reference.encode_text(tokens)
        ours_taps = backbone.forward_tokens(images, [1, 2, 3, 4])
        ours_image = backbone.clip.encode_image(images)
        ref_image = reference.encode_image(images)
    torch.testing.assert_close(ours_text, ref_text, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(ours_image, ref_image, rtol=1e-5, atol=1e-5)
    for ours, ref in zip(ours_taps, block_outputs(reference, images), strict=True):
        torch.testing.assert_close(ours, ref, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(ours_taps[0], ours_taps[1])  # the taps are not all one tensor


# ------------------------------------------------------------------------------ CLIP weights


def test_openai_state_dict_loads_like_open_clips_openai_loader(tmp_path: Path) -> None:
    path = tmp_path / "ViT-tiny.pt"
    torch.save(openai_state_dict(random_clip()), path)
    reference = open_clip.load_openai_model(str(path), device="cpu", precision="fp32")
    backbone = ClipBackbone(tiny_config(), pretrained=path).eval()
    assert_backbone_matches(backbone, reference)
    assert read_state_dict(path)[1] == "openai"


def test_openai_torchscript_archive_loads_like_open_clips_openai_loader(tmp_path: Path) -> None:
    clip = random_clip(seed=3)
    sd = openai_state_dict(clip)
    torch.save(sd, tmp_path / "plain.pt")  # the same weights for open_clip's loader
    clip.load_state_dict({k: v.float() for k, v in sd.items() if k not in OPENAI_METADATA})
    traced = torch.jit.trace_module(
        clip,
        {
            "encode_image": torch.ones(1, 3, 64, 64),
            "encode_text": torch.zeros(1, 16, dtype=torch.int64),
        },
    )
    path = tmp_path / "ViT-tiny-jit.pt"
    torch.jit.save(traced, str(path))
    read, layout = read_state_dict(path)
    assert layout == "openai" and "attn_mask" not in read  # a buffer, rebuilt by the model
    reference = open_clip.load_openai_model(str(tmp_path / "plain.pt"), device="cpu")
    backbone = ClipBackbone(tiny_config(), pretrained=path).eval()
    assert_backbone_matches(backbone, reference.float())


@pytest.mark.parametrize("suffix", [".safetensors", ".bin"])
def test_open_clip_checkpoint_loads_like_open_clips_own_loader(tmp_path: Path, suffix: str) -> None:
    cfg = tiny_config(quick_gelu=False)
    torch.manual_seed(5)
    source = open_clip.CLIP(**cfg.open_clip_kwargs())
    with torch.no_grad():
        for p in source.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    path = tmp_path / f"open_clip_pytorch_model{suffix}"
    sd = {k: v.contiguous() for k, v in source.state_dict().items()}
    if suffix == ".safetensors":
        save_file(sd, str(path))
    else:  # a training checkpoint: wrapped, with DDP's prefix
        torch.save({"epoch": 3, "state_dict": {f"module.{k}": v for k, v in sd.items()}}, path)
    reference = open_clip.CLIP(**cfg.open_clip_kwargs())
    open_clip.load_checkpoint(reference, str(path))
    backbone = ClipBackbone(cfg, pretrained=path).eval()
    assert_backbone_matches(backbone, reference.eval())


def test_openai_weights_refuse_an_architecture_without_quickgelu(tmp_path: Path) -> None:
    path = tmp_path / "ViT-tiny.pt"
    torch.save(openai_state_dict(random_clip()), path)
    with pytest.raises(WeightsError, match="QuickGELU.*ViT-B-16-quickgelu"):
        ClipBackbone(tiny_config(quick_gelu=False), pretrained=path)


def test_weights_of_another_architecture_are_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "ViT-tiny.pt"
    torch.save(openai_state_dict(random_clip()), path)
    deeper = copy.deepcopy(TINY["vision_cfg"]) | {"layers": 5}
    with pytest.raises(WeightsError, match=r"missing .*resblocks\.4"):
        ClipBackbone(tiny_config(vision_cfg=deeper), pretrained=path)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint at all")
    with pytest.raises(WeightsError, match="not a torch"):
        ClipBackbone(tiny_config(), pretrained=tmp_path / "junk.pt")
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        ClipBackbone(tiny_config(), pretrained=tmp_path / "ViT-B-16.pt")


# ------------------------------------------------------------------------------ the release


class ConvNorm(nn.Module):
    """3x3 conv -> InstanceNorm -> LeakyReLU (the release's up-step)."""

    def __init__(self, cin: int, cout: int, affine: bool, bias: bool) -> None:
        super().__init__()
        self.conv = nn.Conv2d(cin, cout, 3, padding=1, bias=bias)
        self.norm = nn.InstanceNorm2d(cout, affine=affine)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.leaky_relu(self.norm(self.conv(x)), 0.01)


class ResBlock(nn.Module):
    """Two 3x3 conv + InstanceNorm, a 1x1 projected residual, LeakyReLU (UNETR's unit)."""

    def __init__(self, cin: int, cout: int, affine: bool, bias: bool) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, padding=1, bias=bias)
        self.conv2 = nn.Conv2d(cout, cout, 3, padding=1, bias=bias)
        self.conv3 = nn.Conv2d(cin, cout, 1, bias=bias)
        self.norm1, self.norm2, self.norm3 = (
            nn.InstanceNorm2d(cout, affine=affine) for _ in range(3)
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.leaky_relu(self.norm1(self.conv1(x)), 0.01)
        y = self.norm2(self.conv2(y))
        return F.leaky_relu(y + self.norm3(self.conv3(x)), 0.01)


def up(x: torch.Tensor, size: tuple[int, ...]) -> torch.Tensor:
    return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=True)


class PrUp(nn.Module):
    """Upsampling projection: up_init then ``extra`` more (x2, ConvNorm) steps."""

    def __init__(self, cin: int, cout: int, extra: int, affine: bool, bias: bool) -> None:
        super().__init__()
        self.up_init = ConvNorm(cin, cout, affine, bias)
        self.blocks = nn.ModuleList(ConvNorm(cout, cout, affine, bias) for _ in range(extra))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for step in [self.up_init, *self.blocks]:
            x = step(up(x, (x.shape[-2] * 2, x.shape[-1] * 2)))
        return x


class UpBlock(nn.Module):
    def __init__(self, cin: int, cskip: int, cout: int, affine: bool, bias: bool) -> None:
        super().__init__()
        self.up = ConvNorm(cin, cout, affine, bias)
        self.conv_block = ResBlock(cout + cskip, cout, affine, bias)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        return self.conv_block(torch.cat([self.up(up(x, skip.shape[-2:])), skip], dim=1))


class Film(nn.Module):
    def __init__(self, e: int, d: int) -> None:
        super().__init__()
        self.sigma = nn.Linear(e, d)
        self.beta = nn.Linear(e, d)


class Release(nn.Module):
    """The release's architecture in its own layout, on the tiny CLIP (taps 1..4 of 4)."""

    def __init__(self, widths: tuple[int, int, int, int], affine: bool, bias: bool) -> None:
        super().__init__()
        c1, c2, c3, c4 = widths
        self.clip = random_clip(seed=7)
        d, e = 64, 32
        self.film_1 = Film(e, d)
        self.encoder1 = ResBlock(3, c1, affine, bias)
        self.encoder2 = PrUp(d, c2, 2, affine, bias)
        self.encoder3 = PrUp(d, c3, 1, affine, bias)
        self.encoder4 = PrUp(d, c4, 0, affine, bias)
        self.decoder5 = UpBlock(d, c4, c4, affine, bias)
        self.decoder4 = UpBlock(c4, c3, c3, affine, bias)
        self.decoder3 = UpBlock(c3, c2, c2, affine, bias)
        self.decoder2 = UpBlock(c2, c1, c1, affine, bias)
        for i, c in enumerate((c1, c2, c3, c4, d), start=1):
            setattr(self, f"side{i}", nn.Conv2d(c, 1, 3, padding=1))
        self.outconv = nn.Conv2d(5, 1, 1)
        with torch.no_grad():  # every decoder tensor random, norms' affine ones included
            for name, p in self.named_parameters():
                if not name.startswith("clip."):
                    p.copy_(torch.randn_like(p) * (0.3 if p.ndim == 1 else 0.15))

    def forward(self, images: torch.Tensor, tokens: torch.Tensor) -> list[torch.Tensor]:
        b, _, h, w = images.shape
        g = h // 16
        text = self.clip.encode_text(tokens)
        taps = block_outputs(self.clip, images)

        def grid(t: torch.Tensor) -> torch.Tensor:
            return t[:, 1:].reshape(b, g, g, -1).permute(0, 3, 1, 2)

        last = taps[3][:, 1:]
        film = self.film_1.sigma(text)[:, None] * last + self.film_1.beta(text)[:, None]
        f = film.reshape(b, g, g, -1).permute(0, 3, 1, 2)
        e1 = self.encoder1(images)
        e2, e3, e4 = (
            enc(grid(t))
            for enc, t in zip((self.encoder2, self.encoder3, self.encoder4), taps[:3], strict=True)
        )
        d5 = self.decoder5(f, e4)
        d4 = self.decoder4(d5, e3)
        d3 = self.decoder3(d4, e2)
        d2 = self.decoder2(d3, e1)
        sides = [
            up(conv(x), (h, w))
            for conv, x in zip(
                (self.side1, self.side2, self.side3, self.side4, self.side5),
                (d2, d3, d4, d5, f),
                strict=True,
            )
        ]
        return [*sides, self.outconv(torch.cat(sides, dim=1))]


def release_checkpoint(
    tmp_path: Path,
    widths: tuple[int, int, int, int] = (8, 12, 16, 24),
    *,
    affine: bool = True,
    bias: bool = False,
) -> tuple[Path, Release]:
    ref = Release(widths, affine, bias).eval()
    with torch.no_grad():  # OpenAI ships fp16 CLIP weights: compute with the rounded values
        for p in ref.clip.parameters():
            p.copy_(p.half().float())
    sd = ref.state_dict()
    sd = {k: (v.half() if k.startswith("clip.") else v) for k, v in sd.items()}
    path = tmp_path / "clipunetr_release.pth"
    torch.save({"model": sd}, path)
    return path, ref


def convert(src: Path, out: Path) -> None:
    assert cli_main(["convert", str(src), "--out", str(out)]) == 0


@pytest.mark.parametrize(("affine", "bias"), [(True, False), (False, True)])
def test_convert_release_checkpoint_loads_strictly_and_reproduces_it(
    tmp_path: Path, affine: bool, bias: bool
) -> None:
    src, ref = release_checkpoint(tmp_path, affine=affine, bias=bias)
    out = tmp_path / "converted"
    convert(src, out)
    model = load_checkpoint(out)  # strict: raises on any missing or unexpected tensor
    cfg = model.config
    assert cfg is not None and cfg.model == "clipunetr"
    kw = cfg.model_kwargs
    assert tuple(kw["widths"]) == (8, 12, 16, 24) and tuple(kw["taps"]) == (1, 2, 3, 4)
    assert (kw["image_block"], kw["bottleneck"], kw["align_corners"]) == ("res", False, True)
    assert cfg.backbone.quick_gelu and cfg.native_size == (64, 64)
    # every release tensor has exactly one home and every model tensor came from the release
    saved = load_file(str(out / "model.safetensors"))
    mapped = {release_key(k) for k in saved}
    norms = {k for k in mapped if ".norm" in k}
    conv_biases = {
        k for k in ref.state_dict() if k.endswith(".bias") and k.split(".")[-2].startswith("conv")
    }
    assert set(ref.state_dict()) - conv_biases == mapped - (set() if affine else norms)
    images, tokens = inputs(seed=4)
    with torch.no_grad():
        ours = model.forward_logits(images, tokens)
        theirs = ref(images, tokens)
    assert len(ours) == len(theirs) == 6
    # ours: [side5, ..., side1, fused]; the release's: [side1, ..., side5, fused]
    for got, want in zip(ours, [*theirs[4::-1], theirs[5]], strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-4)
    assert theirs[5].std() > 1e-3  # a real map, not a constant


def test_convert_refuses_a_checkpoint_with_a_tensor_too_many_or_too_few(tmp_path: Path) -> None:
    src, ref = release_checkpoint(tmp_path)
    sd = torch.load(src, weights_only=True)["model"]
    extra = dict(sd) | {"decoder1.up.conv.weight": torch.zeros(8, 8, 3, 3)}
    torch.save(extra, tmp_path / "extra.pth")
    assert cli_main(["convert", str(tmp_path / "extra.pth"), "--out", str(tmp_path / "a")]) == 1
    missing = {k: v for k, v in sd.items() if k != "side3.weight"}
    torch.save(missing, tmp_path / "missing.pth")
    with pytest.raises(ReleaseLayoutError, match=r"missing 1: \['side3.weight'\]"):
        from services.segmenter.convert import convert_release_checkpoint

        convert_release_checkpoint(tmp_path / "missing.pth", tmp_path / "b")
    stats = dict(sd) | {"encoder1.norm1.running_mean": torch.zeros(8)}
    torch.save(stats, tmp_path / "stats.pth")
    with pytest.raises(ReleaseLayoutError, match="running statistics"):
        convert_release_checkpoint(tmp_path / "stats.pth", tmp_path / "c")
    torch.save({"clip.visual.conv1.weight": torch.zeros(1)}, tmp_path / "other.pth")
    with pytest.raises(ReleaseLayoutError):
        convert_release_checkpoint(tmp_path / "other.pth", tmp_path / "d")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b" / "config.json").exists()
