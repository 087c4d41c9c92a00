"""`promptservo segment` with several images and prompts, its refusals, and wrapped captions."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from services.cli import CliError, main
from services.composer.overlay import wrap_text
from services.segmenter import Segmenter, build_model
from services.segmenter.checkpoint import save_checkpoint
from services.segmenter.segment_cli import output_paths, pair_up, render_overlay


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    torch.manual_seed(0)
    model = build_model("clipunetr", backbone="tabletop-micro").eval()
    return save_checkpoint(model, tmp_path_factory.mktemp("ckpt") / "m")


def write_image(path: Path, h: int, w: int, seed: int) -> Path:
    rng = np.random.default_rng(seed)
    cv2.imwrite(str(path), rng.integers(0, 256, (h, w, 3), dtype=np.uint8))
    return path


def test_several_images_and_prompts_load_the_model_once(
    checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    a = write_image(tmp_path / "a.png", 40, 60, 0)
    b = write_image(tmp_path / "b.jpg", 70, 50, 1)
    loads: list[Path] = []
    real = Segmenter.load

    def counting(*args, **kw):
        loads.append(args[0])
        return real(*args, **kw)

    monkeypatch.setattr(Segmenter, "load", counting)
    out, ov = tmp_path / "masks", tmp_path / "overlays"
    argv = ["segment", "--checkpoint", str(checkpoint), "--image", str(a), "--image", str(b)]
    argv += ["--prompt", "the red cup", "--out", str(out), "--overlay", str(ov)]
    assert main(argv) == 0
    assert len(loads) == 1
    assert sorted(p.name for p in out.iterdir()) == ["a-the-red-cup.png", "b-the-red-cup.png"]
    assert cv2.imread(str(out / "b-the-red-cup.png"), cv2.IMREAD_UNCHANGED).shape == (70, 50)
    assert cv2.imread(str(ov / "a-the-red-cup-overlay.png")).shape == (40, 60, 3)
    # the batched maps are the ones a single call gives
    single = real(checkpoint).predict([cv2.imread(str(b))[..., ::-1].copy()], "the red cup")[0]
    got = cv2.imread(str(out / "b-the-red-cup.png"), cv2.IMREAD_UNCHANGED).astype(float)
    assert np.abs(got - single * 255).max() <= 1.0
    assert capsys.readouterr().out.count("wrote") == 4


def test_pairing_rules() -> None:
    assert pair_up(["a", "b"], ["x"]) == [("a", "x"), ("b", "x")]
    assert pair_up(["a"], ["x", "y"]) == [("a", "x"), ("a", "y")]
    assert pair_up(["a", "b"], ["x", "y"]) == [("a", "x"), ("b", "y")]
    with pytest.raises(CliError, match="2 --image and 3 --prompt"):
        pair_up(["a", "b"], ["x", "y", "z"])
    paths = output_paths([("d/s.png", "a cup"), ("e/s.png", "a cup")], "o", None)
    assert [p.name for p, _ in paths] == ["s-a-cup.png", "s-a-cup-2.png"]
    with pytest.raises(CliError, match="give a folder"):
        output_paths([("a", "x"), ("b", "x")], "o.png", None)
    unicode = output_paths([("a", "../../ 🍌 ünïcode"), ("a", "   ")], "o", None)
    assert all(p.parent == Path("o") for p, _ in unicode)


@pytest.mark.parametrize("prompt", ["", "   ", "\t\n"])
def test_empty_prompt_is_refused_before_anything_loads(
    prompt: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd
) -> None:
    image = write_image(tmp_path / "a.png", 20, 20, 0)
    monkeypatch.setattr(Segmenter, "load", lambda *a, **k: pytest.fail("model loaded"))
    argv = ["segment", "--image", str(image), "--prompt", prompt, "--out", str(tmp_path / "m.png")]
    assert main(argv) == 2
    err = capfd.readouterr().err
    assert "prompt is empty" in err


@pytest.mark.parametrize("kind", ["missing", "folder", "not an image"])
def test_bad_image_is_one_clear_error_with_no_opencv_warning(
    kind: str, checkpoint: Path, tmp_path: Path, capfd
) -> None:
    path = tmp_path / "x.png"
    if kind == "folder":
        path.mkdir()
    elif kind == "not an image":
        path.write_text("hello, not a PNG")
    argv = ["segment", "--checkpoint", str(checkpoint), "--image", str(path)]
    argv += ["--prompt", "a cup", "--out", str(tmp_path / "m.png")]
    assert main(argv) == 2
    err = capfd.readouterr().err
    assert "cannot read image" in err
    assert "WARN" not in err and "imread" not in err, err
    assert not (tmp_path / "m.png").exists()


def test_wrap_text_fits_every_line_and_keeps_every_character() -> None:
    text = "the small yellow banana next to the extraordinarilylongwordthatcannotfit cup"
    for width in (40, 90, 200, 2000):
        lines = wrap_text(text, width, 0.5, 1)
        for line in lines:
            assert cv2.getTextSize(line, cv2.FONT_HERSHEY_SIMPLEX, 0.5, 1)[0][0] <= width or (
                len(line) == 1
            )
        assert "".join(lines).replace(" ", "") == text.replace(" ", "")
    assert wrap_text("", 100, 0.5, 1) == []


def test_overlay_caption_is_wrapped_not_clipped() -> None:
    img = np.full((120, 90, 3), 100, np.uint8)
    prob = np.zeros((120, 90), np.float32)
    short = render_overlay(img, prob, "a cup")
    long = render_overlay(img, prob, "the shiny red cup left of the tall blue bottle")
    rows_short = int((short[:, :, 0] != 100).any(axis=1).sum())
    rows_long = int((long[:, :, 0] != 100).any(axis=1).sum())
    assert rows_long >= 2 * rows_short > 0  # the caption grew downwards, on several lines
    # and stays inside the image width: the last columns keep the image (no clipped text box)
    assert (long[rows_long + 5 :, :, 0] == 100).all()


def test_composer_overlay_shows_the_prompt_wrapped_to_the_width() -> None:
    from services.composer.overlay import draw_overlay
    from services.gateway.dashboard import _blank

    img = np.full((100, 100, 3), 100, np.uint8)
    plain = draw_overlay(img, None, _blank((100, 100)))
    prompt = draw_overlay(img, None, _blank((100, 100)), prompt="the yellow banana on the left")
    drawn_rows = np.flatnonzero((prompt != plain).any(axis=(1, 2)))
    assert drawn_rows.size and drawn_rows.max() > 30  # more than one line of text
    # nothing touches the right border column band the unwrapped text would have run into
    assert (prompt[:, -3:] == plain[:, -3:]).all()
