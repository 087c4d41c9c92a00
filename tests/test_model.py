"""The CLIPUNetr model family: registry, backbone taps, input sizes, gradients, conditioning."""

from __future__ import annotations

import json
from pathlib import Path

import open_clip
import pytest
import torch

from services.segmenter import build_model, list_backbones, list_models
from services.segmenter.model import (
    BackboneConfig,
    ClipBackbone,
    CLIPDeconvConfig,
    CLIPSegConfig,
    CLIPUNetrConfig,
    ModelConfig,
    resolve_backbone,
    tokens_to_grid,
)

VARIANTS = ["clipunetr", "clipseg", "clipseg-nosides", "clipseg-sides", "clip-deconv"]
N_OUTPUTS = {
    "clipunetr": 6,
    "clipseg": 1,
    "clipseg-nosides": 1,
    "clipseg-sides": 5,
    "clip-deconv": 1,
}
# The micro test backbone at 224 px (grid 14): a "224 backbone" that is cheap on CPU.
MICRO_224 = {**resolve_backbone("tabletop-micro").to_dict(), "name": "micro-224"}
MICRO_224["vision_cfg"] = {**MICRO_224["vision_cfg"], "image_size": 224}
SMALL_WIDTHS = {"clipunetr": {"widths": (4, 8, 8, 16)}, "clip-deconv": {"reduce_dim": 16}}
SMALL_WIDTHS |= {k: {"reduce_dim": 16, "ff_dim": 32} for k in VARIANTS if k.startswith("clipseg")}


def micro(name: str, **kw) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(name, backbone="tabletop-micro", **kw).eval()


def images(b: int, h: int, w: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 3, h, w, generator=g)


def test_registry_lists_variants_and_backbones() -> None:
    assert set(VARIANTS) <= set(list_models())
    names = list_backbones()
    assert {"tabletop-tiny", "tabletop-micro", "ViT-B-16", "ViT-L-14"} <= set(names)
    # timm and ResNet towers have no per-block taps; they are not offered.
    assert not any("SigLIP" in n or n.startswith("RN") for n in names)
    assert list_backbones(include_open_clip=False) == [
        "tabletop-micro",
        "tabletop-tiny",
        "tabletop-tiny-conv",
    ]


def test_tabletop_tiny_is_small_and_short_context() -> None:
    cfg = resolve_backbone("tabletop-tiny")
    assert (cfg.width, cfg.layers, cfg.patch_size, cfg.image_size) == (192, 8, 16, (224, 224))
    assert cfg.context_length == 16 and cfg.embed_dim == 128
    assert CLIPUNetrConfig().resolve(cfg).taps == (2, 4, 6, 8)


def test_default_taps_follow_the_paper_on_vit_b16() -> None:
    cfg = resolve_backbone("ViT-B-16")
    assert CLIPUNetrConfig().resolve(cfg).taps == (3, 6, 9, 12)
    assert CLIPSegConfig().resolve(cfg).taps == (4, 7, 10)  # CLIPSeg's 0-based [3, 6, 9]
    assert CLIPSegConfig(tap_rule="unetr").resolve(cfg).taps == (3, 6, 9, 12)
    assert CLIPDeconvConfig().resolve(cfg).taps == (9,)


@pytest.mark.parametrize("name", VARIANTS)
def test_every_variant_shapes_dtypes_and_probabilities(name: str) -> None:
    model = micro(name)
    x, tokens = images(2, 64, 64), model.tokenize(["a red apple", "the blue mug"])
    assert tokens.dtype == torch.int64 and tokens.shape == (2, 16)
    with torch.no_grad():
        logits = model.forward_logits(x, tokens)
        probs = model(x, tokens)
    assert len(logits) == len(probs) == N_OUTPUTS[name] == model.num_outputs
    for lg, pr in zip(logits, probs, strict=True):
        assert lg.shape == pr.shape == (2, 1, 64, 64)
        assert lg.dtype == pr.dtype == torch.float32
        assert torch.isfinite(lg).all()
        assert (pr >= 0).all() and (pr <= 1).all()
        torch.testing.assert_close(pr, torch.sigmoid(lg))


@pytest.mark.parametrize("name", ["clipunetr", "clipseg-sides"])
@pytest.mark.parametrize("size", [(224, 224), (352, 352), (224, 160)])
def test_any_multiple_of_the_patch_size_works(name: str, size: tuple[int, int]) -> None:
    torch.manual_seed(0)
    model = build_model(name, backbone=MICRO_224, **SMALL_WIDTHS[name]).eval()
    with torch.no_grad():
        out = model(images(1, *size), model.tokenize("a cup"))
    assert all(o.shape == (1, 1, *size) for o in out)
    assert all(torch.isfinite(o).all() for o in out)


def test_size_not_a_multiple_of_the_patch_is_a_clear_error() -> None:
    model = micro("clip-deconv")
    with pytest.raises(ValueError, match="multiple of the patch size 16"):
        model(images(1, 70, 64), model.tokenize("x"))


def test_taps_are_raw_block_outputs_like_open_clip() -> None:
    model = micro("clipunetr")
    x = images(2, 64, 64)
    with torch.no_grad():
        ours = [tokens_to_grid(t, (4, 4)) for t in model.backbone.forward_tokens(x, model.taps)]
        ref = model.backbone.clip.visual.forward_intermediates(
            x, indices=[t - 1 for t in model.taps], intermediates_only=True
        )["image_intermediates"]
    assert model.taps == (1, 2, 3, 4)
    for a, b in zip(ours, ref, strict=True):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


def test_only_the_blocks_up_to_the_deepest_tap_run() -> None:
    model = micro("clip-deconv")  # one tap at 3/4 depth: block 3 of 4
    calls: list[int] = []
    for i, block in enumerate(model.backbone.clip.visual.transformer.resblocks, start=1):
        block.register_forward_hook(lambda *_, i=i: calls.append(i))
    with torch.no_grad():
        model(images(1, 64, 64), model.tokenize("x"))
    assert calls == [1, 2, 3]


def test_resized_positions_match_open_clip_force_image_size(tmp_path: Path) -> None:
    """Runtime interpolation == open_clip's own load-time resize of the same weights."""
    backbone = ClipBackbone(resolve_backbone(MICRO_224))
    weights = tmp_path / "clip.pt"
    torch.save(backbone.clip.state_dict(), weights)
    cfg = resolve_backbone(MICRO_224).open_clip_kwargs()
    cfg["vision_cfg"]["image_size"] = 352
    ref = open_clip.CLIP(**cfg)
    open_clip.load_checkpoint(ref, str(weights))
    x = images(1, 352, 352)
    with torch.no_grad():
        ours = tokens_to_grid(backbone.forward_tokens(x, [4])[0], (22, 22))
        theirs = ref.visual.forward_intermediates(x, indices=[3], intermediates_only=True)
    torch.testing.assert_close(ours, theirs["image_intermediates"][0], rtol=1e-5, atol=1e-5)
    # the class position is kept
    pos = backbone.positional_embedding((22, 22))
    torch.testing.assert_close(pos[0], backbone.clip.visual.positional_embedding[0])


def test_positional_embedding_is_cached_per_size_and_refreshed_on_update() -> None:
    backbone = ClipBackbone(resolve_backbone("tabletop-micro"))
    with torch.no_grad():
        a = backbone.positional_embedding((6, 6))
        assert backbone.positional_embedding((6, 6)) is a
        native = backbone.positional_embedding((4, 4))  # the native grid: no resize at all
        assert native.data_ptr() == backbone.clip.visual.positional_embedding.data_ptr()
        backbone.clip.visual.positional_embedding.add_(1.0)
        b = backbone.positional_embedding((6, 6))
    assert b is not a
    torch.testing.assert_close(b, a + 1.0)


def test_frozen_backbone_gets_no_gradient_but_the_decoder_does() -> None:
    model = micro("clipunetr").train()
    assert not model.backbone.training  # a frozen backbone stays in eval mode
    out = model.forward_logits(images(2, 64, 64), model.tokenize(["a", "b"]))
    sum(o.mean() for o in out).backward()
    assert all(p.grad is None and not p.requires_grad for p in model.backbone.parameters())
    decoder = list(model.decoder_parameters())
    assert decoder and all(p.grad is not None for p in decoder)
    assert any(p.grad.abs().sum() > 0 for p in model.film.parameters())
    counts = model.parameter_counts()
    assert counts["trainable"] == counts["decoder"] > 0


def test_finetune_trains_the_backbone() -> None:
    model = micro("clipseg", finetune=True).train()
    assert model.backbone.training
    out = model.forward_logits(images(2, 96, 64), model.tokenize(["a", "b"]))
    out[-1].mean().backward()
    visual = model.backbone.clip.visual
    assert visual.conv1.weight.grad is not None and visual.conv1.weight.grad.abs().sum() > 0
    assert visual.positional_embedding.grad.abs().sum() > 0  # through the resize
    assert model.backbone.clip.token_embedding.weight.grad is not None  # text tower too


@pytest.mark.parametrize("name", VARIANTS)
def test_different_prompts_give_different_outputs(name: str) -> None:
    model = micro(name)
    x = images(1, 64, 64).expand(2, -1, -1, -1)
    with torch.no_grad():
        out = model(x, model.tokenize(["the yellow banana", "a wooden spoon on the left"]))[-1]
    assert (out[0] - out[1]).abs().max() > 1e-4


def test_text_embedding_path_equals_tokens_path() -> None:
    model = micro("clipunetr")
    x, tokens = images(2, 64, 64), model.tokenize(["a", "b"])
    with torch.no_grad():
        a = model(x, tokens)
        b = model(x, text_embedding=model.encode_text(tokens))
    for u, v in zip(a, b, strict=True):
        torch.testing.assert_close(u, v, rtol=0, atol=0)
    with pytest.raises(ValueError, match="exactly one"):
        model(x)


def test_tokenizer_truncates_to_the_context_length() -> None:
    model = micro("clip-deconv")
    tokens = model.tokenize(["word " * 50, "cup"])
    assert tokens.shape == (2, 16)
    sot, eot = tokens[1, 0].item(), tokens[1].max().item()
    assert tokens[0, 0] == sot and tokens[0, -1] == eot  # EOT kept after truncation
    with pytest.raises(ValueError, match=r"\(B, 16\)"):
        model.encode_text(torch.zeros(1, 77, dtype=torch.long))


def test_unknown_names_and_options_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="unknown model"):
        build_model("unet-9000")
    with pytest.raises(ValueError, match="unknown backbone"):
        build_model("clipunetr", backbone="no-such-vit")
    with pytest.raises(TypeError, match="unknown option.*widht"):
        build_model("clipunetr", backbone="tabletop-micro", widht=(1, 2, 3, 4))
    with pytest.raises(ValueError, match="timm"):
        resolve_backbone("ViT-B-16-SigLIP")


def test_backbone_from_json_file_and_local_pretrained_weights(tmp_path: Path) -> None:
    spec = tmp_path / "my-vit.json"
    spec.write_text(json.dumps({k: MICRO_224[k] for k in ("embed_dim", "vision_cfg", "text_cfg")}))
    cfg = resolve_backbone(str(spec))
    assert cfg.name == "my-vit" and cfg.image_size == (224, 224)
    torch.manual_seed(1)
    source = ClipBackbone(cfg)
    weights = tmp_path / "clip.pt"
    torch.save(source.clip.state_dict(), weights)
    torch.manual_seed(2)
    model = build_model("clip-deconv", backbone=spec, pretrained=weights, reduce_dim=16)
    for (k, a), b in zip(
        source.clip.state_dict().items(), model.backbone.clip.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), k
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        build_model("clip-deconv", backbone=spec, pretrained=tmp_path / "missing.pt")


def test_model_config_round_trips_through_json() -> None:
    model = micro("clipseg-sides", input_size=96)
    data = json.loads(json.dumps(model.config.to_dict()))
    again = ModelConfig.from_dict(data)
    assert again.to_dict() == model.config.to_dict()
    assert again.native_size == (96, 96) and again.context_length == 16
    assert data["model_kwargs"]["taps"] == [1, 2, 3, 4] and data["model_kwargs"]["side_outputs"]
    assert BackboneConfig.from_dict(data["backbone"]) == model.config.backbone


def test_an_unsupported_open_clip_major_is_a_clear_error() -> None:
    import open_clip

    from services.segmenter.model.backbone import check_open_clip_version

    check_open_clip_version(open_clip.__version__)  # the installed one is supported
    check_open_clip_version("3.9.1")
    with pytest.raises(ImportError, match=r"open_clip_torch>=3.0,<4"):
        check_open_clip_version("4.3.0")
    with pytest.raises(ImportError, match="needs open_clip_torch 3.x"):
        check_open_clip_version("2.24.0")


def test_instance_norm_keeps_its_digits_when_a_channel_mean_dwarfs_its_spread() -> None:
    from torch import nn

    from services.segmenter.model.blocks import InstanceNorm

    torch.manual_seed(0)
    norm = InstanceNorm(4)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 2.0)
        norm.bias.uniform_(-1.0, 1.0)
    plain = nn.GroupNorm(4, 4)
    plain.load_state_dict(norm.state_dict())  # the same keys: old checkpoints load
    # offsets of 1e3 on a spread of 1e-2, as a near-constant decoder channel has
    x = (1e3 + 1e-2 * torch.randn(2, 4, 10, 10, dtype=torch.float64)).float()
    exact = plain.double()(x.double())  # of the same float32 input
    ours = norm(x).double()
    theirs = plain.float()(x).double()
    assert (ours - exact).abs().max() < 1e-3
    assert (theirs - exact).abs().max() > 10 * (ours - exact).abs().max()
    # on ordinary inputs the two are the same norm
    y = torch.randn(3, 4, 7, 9)
    assert torch.allclose(norm(y), plain(y), atol=1e-5)
    # channels-last stays channels-last
    z = y.contiguous(memory_format=torch.channels_last)
    assert norm(z).is_contiguous(memory_format=torch.channels_last)
