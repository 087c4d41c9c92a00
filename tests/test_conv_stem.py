"""The conv stem: an image tower option for training from scratch that leaves the ViT, the
taps and every decoder as they are, survives checkpoints and ONNX export, and refuses CLIP
weights it cannot hold."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from services.segmenter import Segmenter, build_model
from services.segmenter.checkpoint import load_checkpoint, save_checkpoint
from services.segmenter.model import BackboneConfig, resolve_backbone
from services.segmenter.model.blocks import ConvStem

MICRO_CONV = {**resolve_backbone("tabletop-micro").to_dict(), "name": "micro-conv", "stem": "conv"}


def _model(backbone: object = MICRO_CONV, **kw: object) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model("clipunetr", backbone=backbone, **kw).eval()


@pytest.mark.parametrize("patch", [4, 8, 16, 32])
def test_the_stem_gives_the_patch_grid(patch: int) -> None:
    stem = ConvStem(48, patch)
    out = stem(torch.randn(2, 3, 4 * patch, 3 * patch))
    assert out.shape == (2, 48, 4, 3)
    convs = [m for m in stem if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == patch.bit_length()  # log2(p) strided 3x3 layers, then the 1x1


def test_a_conv_stem_backbone_runs_the_same_vit_and_decoder() -> None:
    conv, patch = _model(), _model("tabletop-micro")
    assert isinstance(conv.backbone.clip.visual.conv1, ConvStem)
    assert isinstance(patch.backbone.clip.visual.conv1, torch.nn.Conv2d)
    # Only the stem differs: the same transformer, taps and decoder parameters.
    a = {k for k in conv.state_dict() if ".visual.conv1." not in k}
    b = {k for k in patch.state_dict() if not k.endswith(".visual.conv1.weight")}
    assert a == b
    x, tokens = torch.randn(2, 3, 64, 96), conv.tokenize(["the red block", "a cup"])
    with torch.no_grad():
        outs = conv(x, tokens)
        grids = conv.backbone.forward_tokens(x, conv.config.model_kwargs["taps"])
    assert all(o.shape[-2:] == (64, 96) for o in outs)
    assert all(g.shape[1] == 1 + (64 // 16) * (96 // 16) for g in grids)
    assert not torch.allclose(outs[-1][0], outs[-1][1])  # the prompt still matters


def test_the_stem_trains() -> None:
    model = build_model("clipunetr", backbone=MICRO_CONV, finetune=True).train()
    stem = model.backbone.clip.visual.conv1
    x, tokens = torch.randn(2, 3, 64, 64), model.tokenize(["a", "b"])
    model(x, tokens)[-1].mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in stem.parameters())


def test_checkpoint_and_onnx_round_trips(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = _model(input_size=(64, 64))
    folder = save_checkpoint(model, tmp_path / "m")
    again = load_checkpoint(folder)
    assert again.config.backbone.stem == "conv" and again.config == model.config
    x, tokens = torch.randn(2, 3, 64, 64), model.tokenize(["a cup", "the banana"])
    with torch.no_grad():
        for a, b in zip(model(x, tokens), again(x, tokens), strict=True):
            assert torch.equal(a, b)
    monkeypatch.setenv("PROMPTSERVO_CACHE", str(tmp_path / "cache"))
    onnx, ref = Segmenter.load(folder), Segmenter.load(folder, backend="torch")
    assert onnx.backend == "onnx"
    rng = np.random.default_rng(0)
    imgs = [rng.integers(0, 256, (64, 64, 3), dtype=np.uint8) for _ in range(2)]
    for a, b in zip(onnx.predict(imgs, "a cup"), ref.predict(imgs, "a cup"), strict=True):
        assert float(np.abs(a - b).max()) <= 1e-3


def test_the_shipped_conv_backbone_matches_tabletop_tiny_but_for_the_stem() -> None:
    tiny, conv = resolve_backbone("tabletop-tiny"), resolve_backbone("tabletop-tiny-conv")
    assert conv.stem == "conv" and tiny.stem == "patch"
    assert (conv.vision_cfg, conv.text_cfg, conv.embed_dim) == (
        tiny.vision_cfg,
        tiny.text_cfg,
        tiny.embed_dim,
    )
    a, b = _model("tabletop-tiny"), _model("tabletop-tiny-conv")
    assert a.config.model_kwargs == b.config.model_kwargs  # the same decoder widths and taps
    n_a, n_b = (sum(p.numel() for p in m.parameters()) for m in (a, b))
    assert abs(n_a - n_b) / n_a < 0.02


def test_bad_stems_and_clip_weights_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="stem must be one of patch, conv"):
        BackboneConfig.from_dict({**MICRO_CONV, "stem": "resnet"})
    bad = {**MICRO_CONV, "vision_cfg": {**MICRO_CONV["vision_cfg"], "patch_size": 12}}
    bad["vision_cfg"]["image_size"] = 48
    with pytest.raises(ValueError, match="power of two"):
        BackboneConfig.from_dict(bad)
    weights = tmp_path / "clip.pt"
    weights.write_bytes(b"not read")
    with pytest.raises(ValueError, match="conv stem, which CLIP weights do not fit"):
        build_model("clipunetr", backbone=MICRO_CONV, pretrained=weights)
    # The plain patch stem is what a config without "stem" means, and it is not written out.
    assert "stem" not in resolve_backbone("tabletop-micro").to_dict()
    assert BackboneConfig.from_dict(MICRO_CONV).to_dict()["stem"] == "conv"
