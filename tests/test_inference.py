"""Checkpoints, the Segmenter and the `promptservo segment` command, on tiny CPU models."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from services.cli import CliError, main
from services.segmenter import Segmenter, build_model
from services.segmenter.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from services.segmenter.inference import DEFAULT_MODEL_DIR, MODEL_ENV, default_model_dir
from services.segmenter.segment_cli import render_overlay, run_segment_command


def micro(name: str = "clipunetr", **kw) -> torch.nn.Module:
    torch.manual_seed(0)
    return build_model(name, backbone="tabletop-micro", **kw).eval()


def rgb(h: int, w: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (h, w, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_checkpoint(micro(), tmp_path_factory.mktemp("ckpt") / "m", extra={"steps": 3})


@pytest.mark.parametrize("name", ["clipunetr", "clipseg-sides", "clip-deconv"])
def test_save_load_round_trip_gives_identical_outputs(
    tmp_path: Path, name: str, checkpoint: Path
) -> None:
    model = micro(name, input_size=(64, 96))
    folder = save_checkpoint(model, tmp_path / name, extra={"dataset": "umd", "epoch": 2})
    assert sorted(p.name for p in folder.iterdir()) == ["config.json", "model.safetensors"]
    cfg = json.loads((folder / "config.json").read_text())
    assert cfg["model"] == name and cfg["input_size"] == [64, 96] and cfg["context_length"] == 16
    assert cfg["mean"] == pytest.approx([0.48145466, 0.4578275, 0.40821073])
    assert cfg["backbone"]["vision_cfg"]["width"] == 64 and cfg["extra"]["epoch"] == 2
    again = load_checkpoint(folder)
    assert again.config == model.config and not again.training
    assert load_checkpoint(checkpoint).config == micro().config  # default input size
    x, tokens = torch.randn(2, 3, 64, 96), model.tokenize(["a cup", "the red block"])
    with torch.no_grad():
        for a, b in zip(model(x, tokens), again(x, tokens), strict=True):
            assert torch.equal(a, b)


def test_missing_or_incomplete_checkpoints_are_clear_errors(tmp_path: Path) -> None:
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope")
    (tmp_path / "half").mkdir()
    (tmp_path / "half" / "config.json").write_text("{}")
    with pytest.raises(CheckpointError, match="lacks model.safetensors"):
        Segmenter.load(tmp_path / "half")


def test_segmenter_maps_each_image_back_to_its_own_size(checkpoint: Path) -> None:
    seg = Segmenter.load(checkpoint, batch_size=2)
    imgs = [rgb(48, 80), rgb(120, 90, 1), rgb(64, 64, 2)]
    maps = seg.predict(imgs, ["a cup", "the banana", "a cup"])
    assert [m.shape for m in maps] == [(48, 80), (120, 90), (64, 64)]
    for m in maps:
        assert m.dtype == np.float32 and m.min() >= 0.0 and m.max() <= 1.0
    # batched == one at a time (instance norm: no cross-sample coupling)
    prompts = ["a cup", "the banana", "a cup"]
    alone = [seg.predict([img], [p])[0] for img, p in zip(imgs, prompts, strict=True)]
    for a, b in zip(maps, alone, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_segmenter_output_follows_the_fused_model_output() -> None:
    model = micro("clipseg-sides")
    seg = Segmenter.from_model(model)
    img = rgb(64, 64)
    x = (torch.from_numpy(img).permute(2, 0, 1)[None].float() / 255 - seg._mean) / seg._std
    with torch.no_grad():
        ref = model(x, model.tokenize("a mug"))[-1][0, 0].numpy()
    np.testing.assert_allclose(seg.predict([img], "a mug")[0], ref, atol=1e-5)


def test_segmenter_caches_text_per_prompt() -> None:
    model = micro("clip-deconv")
    calls: list[int] = []
    encode = model.encode_text
    model.encode_text = lambda tokens: calls.append(len(tokens)) or encode(tokens)  # type: ignore[method-assign]
    seg = Segmenter.from_model(model, cache_size=2)
    img = rgb(32, 48)
    seg.predict([img, img, img], ["a", "b", "a"])
    seg.predict([img], ["b"])
    assert calls == [2]
    seg.predict([img], ["c"])  # evicts "a" (least recently used)
    seg.predict([img], ["a"])
    assert calls == [2, 1, 1]


def test_segmenter_accepts_gray_rgba_and_rejects_wrong_input() -> None:
    seg = Segmenter.from_model(micro("clip-deconv"))
    gray = rgb(40, 30)[..., 0]
    rgba = np.dstack([rgb(40, 30), np.full((40, 30), 255, np.uint8)])
    a, b = seg.predict([gray, rgba], "a cup")
    assert a.shape == b.shape == (40, 30)
    np.testing.assert_allclose(seg.predict(np.dstack([gray] * 3), "a cup")[0], a, atol=1e-6)
    with pytest.raises(TypeError, match="uint8"):
        seg.predict([rgb(8, 8).astype(np.float32)], "x")
    with pytest.raises(ValueError, match="2 images but 1 prompts"):
        seg.predict([rgb(8, 8), rgb(8, 8)], ["x"])


def test_the_default_cpu_backend_is_onnx_runtime_and_matches_torch(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, checkpoint: Path
) -> None:
    """The segmenter extra brings onnxruntime and onnx (torch's exporter needs it): on a CPU
    ``Segmenter.load`` must pick ONNX Runtime, not fall back to torch with a warning, and agree
    with torch."""
    monkeypatch.setenv("PROMPTSERVO_CACHE", str(tmp_path))
    auto = Segmenter.load(checkpoint)
    assert auto.backend == "onnx"
    ref = Segmenter.load(checkpoint, backend="torch")
    imgs, prompts = [rgb(64, 64), rgb(50, 70, 1), rgb(40, 30, 2)], ["a cup", "the banana", "x"]
    for a, b in zip(auto.predict(imgs, prompts), ref.predict(imgs, prompts), strict=True):
        assert a.shape == b.shape
        assert float(np.abs(a - b).max()) <= 1e-3
    assert len(list((tmp_path / "onnx").glob("*.onnx"))) == 1  # exported once, cached
    again = Segmenter.load(checkpoint)  # reads the cached graph
    np.testing.assert_allclose(again.predict(imgs, prompts)[0], auto.predict(imgs, prompts)[0])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_segmenter_on_cuda_matches_cpu(checkpoint: Path) -> None:
    imgs = [rgb(50, 70), rgb(64, 64, 3)]
    cpu = Segmenter.load(checkpoint).predict(imgs, "a cup")
    gpu = Segmenter.load(checkpoint, device="cuda").predict(imgs, "a cup")
    for a, b in zip(cpu, gpu, strict=True):
        np.testing.assert_allclose(a, b, atol=2e-3)


def test_default_model_dir_and_its_override(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(MODEL_ENV, raising=False)
    assert default_model_dir() == DEFAULT_MODEL_DIR
    assert DEFAULT_MODEL_DIR.parts[-2:] == ("models", "tabletop-tiny")
    assert (DEFAULT_MODEL_DIR.parent.parent / "services" / "segmenter").is_dir()
    monkeypatch.setenv(MODEL_ENV, "/tmp/elsewhere")
    assert default_model_dir() == Path("/tmp/elsewhere")


def test_render_overlay_tints_the_mask_only() -> None:
    img = np.full((120, 160, 3), 100, np.uint8)
    prob = np.zeros((120, 160), np.float32)
    prob[60:100, 80:140] = 1.0
    out = render_overlay(img, prob, "the red block")
    assert out.shape == img.shape and out.dtype == np.uint8
    assert (out[110:, :60] == 100).all()  # away from mask, contour and caption: untouched
    assert out[80, 110, 0] > 150 and out[80, 110, 1] < 100  # tinted red inside
    assert out[:10, :40].mean() != 100  # the caption box


def test_segment_command_end_to_end(checkpoint: Path, tmp_path: Path, capsys) -> None:
    image = tmp_path / "scene.png"
    cv2.imwrite(str(image), rgb(90, 130)[..., ::-1])
    out, overlay = tmp_path / "o" / "mask.png", tmp_path / "o" / "overlay.png"
    argv = [
        "segment",
        "--checkpoint",
        str(checkpoint),
        "--image",
        str(image),
        "--prompt",
        "the yellow banana",
        "--out",
        str(out),
        "--overlay",
        str(overlay),
    ]
    assert main(argv) == 0
    mask = cv2.imread(str(out), cv2.IMREAD_UNCHANGED)
    assert mask.shape == (90, 130) and mask.dtype == np.uint8
    expected = Segmenter.load(checkpoint).predict([rgb(90, 130)], "the yellow banana")[0]
    assert np.abs(mask.astype(float) - expected * 255).max() <= 1.0
    assert cv2.imread(str(overlay)).shape == (90, 130, 3)
    assert "wrote" in capsys.readouterr().out


def test_segment_command_errors(tmp_path: Path, monkeypatch, capsys) -> None:
    image = tmp_path / "scene.png"
    cv2.imwrite(str(image), rgb(32, 32))
    args = argparse.Namespace(
        checkpoint=None,
        image=str(image),
        prompt="a cup",
        out=str(tmp_path / "m.png"),
        overlay=None,
        device="cpu",
    )
    monkeypatch.setenv(MODEL_ENV, str(tmp_path / "not-trained-yet"))
    with pytest.raises(CliError, match="default model is not trained yet"):
        run_segment_command(args)
    argv = [
        "segment",
        "--checkpoint",
        str(tmp_path / "missing"),
        "--image",
        str(image),
        "--prompt",
        "x",
        "--out",
        str(tmp_path / "m.png"),
    ]
    assert main(argv) == 2
    assert "checkpoint folder" in capsys.readouterr().err
    args.checkpoint, args.image = str(tmp_path), str(tmp_path / "no.png")
    with pytest.raises(CliError, match="cannot read image"):
        run_segment_command(args)
    assert not (tmp_path / "m.png").exists()
