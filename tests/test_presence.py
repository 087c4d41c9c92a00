"""The presence head: an empty map, not a false one, for a prompt about nothing in view."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.cli import main
from services.segmenter import Segmenter, build_model
from services.segmenter.checkpoint import load_checkpoint, save_checkpoint
from services.segmenter.train.presence import (
    _Features,
    choose_threshold,
    presence_scores,
    train_presence_head,
)

pytestmark = pytest.mark.timeout(300)


def _micro(**kw):
    torch.manual_seed(0)
    return build_model("clipunetr", "tabletop-micro", input_size=32, **kw).eval()


def _inputs(model, n: int = 3):
    x = torch.randn(n, 3, 32, 32)
    text = model.encode_text(model.tokenize(["the red apple", "the mug's handle", "a laptop"][:n]))
    return x, text


def test_the_head_reads_the_filmed_tokens_and_changes_no_map() -> None:
    model = _micro()
    x, text = _inputs(model)
    with torch.no_grad():
        before = model.forward_logits(x, text_embedding=text)
        maps, none = model.forward_with_presence(x, text_embedding=text)
        assert none is None and not model.has_presence
        model.add_presence_head(16, threshold=0.3)
        after, presence = model.forward_with_presence(x, text_embedding=text)
    assert model.has_presence and presence.shape == (3,)
    for a, b, c in zip(before, maps, after, strict=True):
        assert torch.equal(a, b) and torch.equal(a, c)
    # The head is a maximum over per-token scores of the FiLM-ed last tap.
    with torch.no_grad():
        last = model.backbone.forward_tokens(x, model.taps)[-1]
        filmed = model.film(last[:, 1:], text)
        per_token = model.presence.mlp(model.presence.norm(filmed)).squeeze(-1)
        assert torch.allclose(presence, per_token.amax(1), atol=1e-6)
        assert torch.allclose(model.presence_logits_from_tokens(last, text), presence, atol=1e-6)
    assert model.config.model_kwargs["presence"] == 16
    assert model.config.model_kwargs["presence_threshold"] == 0.3
    with pytest.raises(ValueError, match="presence_threshold"):
        build_model("clipunetr", "tabletop-micro", presence_threshold=1.5)
    with pytest.raises(ValueError, match="presence"):
        build_model("clipunetr", "tabletop-micro", presence=-1)
    with pytest.raises(ValueError, match="no presence head"):
        _micro().presence_logits_from_tokens(last, text)


def test_checkpoints_keep_the_head_and_older_ones_load_without(tmp_path: Path) -> None:
    plain = save_checkpoint(_micro(), tmp_path / "plain")
    assert not load_checkpoint(plain).has_presence
    model = _micro()
    model.add_presence_head(8, threshold=0.25)
    folder = save_checkpoint(model, tmp_path / "gated")
    back = load_checkpoint(folder)
    assert back.has_presence and back.presence_threshold == 0.25
    x, text = _inputs(model)
    with torch.no_grad():
        _, p1 = model.forward_with_presence(x, text_embedding=text)
        _, p2 = back.forward_with_presence(x, text_embedding=text)
    assert torch.allclose(p1, p2, atol=1e-6)


def _set_head_bias(model, value: float) -> None:
    with torch.no_grad():
        last = model.presence.mlp[-1]
        last.weight.zero_()
        last.bias.fill_(value)


@pytest.mark.parametrize("backend", ["torch", "onnx"])
def test_the_segmenter_empties_only_the_maps_judged_absent(
    backend: str, tmp_path: Path, monkeypatch
) -> None:
    monkeypatch.setenv("PROMPTSERVO_CACHE", str(tmp_path))
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 256, (40, 48, 3), dtype=np.uint8) for _ in range(3)]
    prompts = ["the red apple", "the stapler", "the mug"]
    model = _micro()
    plain, scores = Segmenter(model, backend=backend).predict_scored(images, prompts)
    assert scores == [None, None, None]
    model.add_presence_head(8, threshold=0.5)
    _set_head_bias(model, 20.0)  # present, whatever the prompt
    kept, s = Segmenter(model, backend=backend).predict_scored(images, prompts)
    assert all(v > 0.99 for v in s)
    for a, b in zip(plain, kept, strict=True):
        assert np.abs(a - b).max() < 1e-4
    _set_head_bias(model, -20.0)  # absent, whatever the prompt
    gated, s = Segmenter(model, backend=backend).predict_scored(images, prompts)
    assert all(v < 0.01 for v in s)
    for m, img in zip(gated, images, strict=True):
        assert m.shape == img.shape[:2] and not m.any()
    # The gate can be turned off, and then the decoder's maps come back.
    off = Segmenter(model, backend=backend, presence_gate=False).predict(images, prompts)
    for a, b in zip(plain, off, strict=True):
        assert np.abs(a - b).max() < 1e-4


def test_onnx_presence_matches_torch(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("PROMPTSERVO_CACHE", str(tmp_path))
    model = _micro()
    model.add_presence_head(8)
    rng = np.random.default_rng(1)
    images = [rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for _ in range(4)]
    prompts = ["the banana", "the stapler", "the blue cup", "a pear"]
    _, a = Segmenter(model, backend="torch").predict_scored(images, prompts)
    _, b = Segmenter(model, backend="onnx").predict_scored(images, prompts)
    assert np.allclose(a, b, atol=1e-4), (a, b)


def test_the_threshold_keeps_what_it_promises() -> None:
    prob = np.array([0.9, 0.8, 0.6, 0.3, 0.2, 0.1, 0.05, 0.7])
    present = np.array([1, 1, 1, 1, 1, 0, 0, 0], bool)
    nonempty = np.array([1, 1, 1, 1, 0, 1, 1, 1], bool)
    for keep in (1.0, 0.75, 0.5, 0.26):
        th = choose_threshold(prob, present, nonempty, keep)
        cand = prob[present & nonempty]
        assert (cand >= th).mean() >= keep
        higher = cand[cand > th]
        if higher.size:  # the next candidate up would keep too few
            assert (cand >= higher.min()).mean() < keep
    assert choose_threshold(prob, present, nonempty, 1.0) == 0.3
    assert choose_threshold(prob, present, np.zeros(8, bool), 0.9) == 0.5
    s = presence_scores(prob, present, nonempty, 0.5)
    assert (s.n_present, s.n_absent) == (5, 3)
    assert s.absent_rejected == pytest.approx(2 / 3)  # 0.1, 0.05 rejected; 0.7 passes
    assert s.present_kept == pytest.approx(3 / 5)
    assert s.kept_of_nonempty == pytest.approx(3 / 4)
    assert s.absent_empty_ungated == 0.0 and s.absent_empty_gated == pytest.approx(2 / 3)
    assert s.present_nonempty_ungated == pytest.approx(4 / 5)
    assert s.present_nonempty_gated == pytest.approx(3 / 5)
    with pytest.raises(ValueError):
        choose_threshold(prob, present, nonempty, 0.0)
    with pytest.raises(ValueError):
        presence_scores(prob, np.ones(8, bool), nonempty, 0.5)


def _planted(model, n: int, seed: int) -> _Features:
    """Views whose tokens carry a planted bump exactly when the prompt's referent is there."""
    g = torch.Generator().manual_seed(seed)
    d = model.backbone.width
    direction = torch.randn(d, generator=torch.Generator().manual_seed(99))
    tokens = torch.randn(n, 1 + 9, d, generator=g)
    present = (torch.rand(n, generator=g) < 0.5).float()
    hit = torch.randint(1, 10, (n,), generator=g)
    tokens[torch.arange(n), hit] += 4.0 * present[:, None] * direction
    emb = model.encode_text(model.tokenize(["the thing"])).detach()
    return _Features(
        tokens.half(),
        torch.arange(n),
        torch.zeros(n, dtype=torch.long),
        present,
        emb,
        torch.ones(n, dtype=torch.bool),
    )


def test_training_learns_a_signal_that_is_there_and_sets_the_threshold() -> None:
    model = _micro()
    model.add_presence_head(16)
    train, val = _planted(model, 512, 0), _planted(model, 256, 1)
    frozen = {k: v.clone() for k, v in model.state_dict().items() if "presence" not in k}
    result = train_presence_head(model, train, val, steps=300, batch_size=64, keep=0.95,
                                 progress=False)  # fmt: skip
    assert result.val.kept_of_nonempty >= 0.95
    assert result.val.absent_rejected > 0.8, result.val
    assert model.presence_threshold == result.val.threshold
    for k, v in model.state_dict().items():  # nothing but the head moved
        if "presence" not in k:
            assert torch.equal(v, frozen[k]), k
    one_class = _planted(model, 16, 2)
    one_class.present[:] = 1.0
    with pytest.raises(ValueError, match="present and absent"):
        train_presence_head(model, one_class, val, steps=1, progress=False)


def test_train_presence_command_writes_a_gated_checkpoint(tmp_path: Path, capsys) -> None:
    src = save_checkpoint(_micro(), tmp_path / "src")
    out = tmp_path / "out"
    data = "workspace:seed=0,n=12,size=48,grammar=rich,p_negative=0.5"
    val = "workspace:split=test,seed=3,n=6,size=48,absent=1"
    rc = main(["train-presence", "--checkpoint", str(src), "--out", str(out), "--data", data,
               "--val", val, "--views", "12", "--prompts-per-view", "2", "--steps", "20",
               "--hidden", "8", "--threads", "1", "--quiet"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "presence head: threshold" in printed and str(out) in printed
    model = load_checkpoint(out)
    assert model.has_presence
    extra = json.loads((out / "config.json").read_text())["extra"]
    assert extra["history"][-1]["stage"] == "train-presence"
    assert extra["presence"]["recipe"]["data"] == data
    report = json.loads((out / "presence.json").read_text())
    assert report["val"]["threshold"] == pytest.approx(model.presence_threshold)
    assert report["val"]["n_absent"] == 6 and report["val"]["n_present"] == 12
    orig = dict(load_checkpoint(src).named_parameters())
    for name, p in model.named_parameters():
        if not name.startswith("presence."):
            assert torch.equal(p, orig[name]), name
    assert main(["train-presence", "--checkpoint", str(src), "--out", str(src), "--quiet"]) == 2
    assert "is the checkpoint itself" in capsys.readouterr().err
    no_absent = "workspace:split=test,seed=3,n=2,size=48"
    rc = main(["train-presence", "--checkpoint", str(src), "--out", str(tmp_path / "x"),
               "--data", data, "--val", no_absent, "--quiet"])  # fmt: skip
    assert rc == 2 and "absent=1" in capsys.readouterr().err


def test_segment_says_when_the_gate_emptied_a_map(tmp_path: Path, capsys, monkeypatch) -> None:
    import cv2

    monkeypatch.setenv("PROMPTSERVO_CACHE", str(tmp_path))
    image = tmp_path / "scene.png"
    cv2.imwrite(str(image), np.random.default_rng(0).integers(0, 256, (36, 44, 3), np.uint8))
    model = _micro()
    model.add_presence_head(8, threshold=0.5)
    _set_head_bias(model, -20.0)
    folder = save_checkpoint(model, tmp_path / "absent")
    out = tmp_path / "mask.png"
    argv = ["segment", "--checkpoint", str(folder), "--image", str(image), "--prompt",
            "pick up the stapler", "--out", str(out)]  # fmt: skip
    assert main(argv) == 0
    assert "empty: not in view, presence 0.000 < 0.500" in capsys.readouterr().out
    assert not cv2.imread(str(out), cv2.IMREAD_UNCHANGED).any()
    _set_head_bias(model, 20.0)
    folder = save_checkpoint(model, tmp_path / "present")
    assert main(argv[:2] + [str(folder)] + argv[3:]) == 0
    assert "above 0.5, presence 1.000" in capsys.readouterr().out


def test_training_images_are_prepared_as_the_segmenter_prepares_them() -> None:
    from types import SimpleNamespace

    from services.segmenter.train.presence import _images

    model = _micro()
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, shape, dtype=np.uint8) for shape in ((40, 56, 3), (32, 32, 3))]
    got = _images([SimpleNamespace(image=i) for i in imgs], (32, 32), model.config.mean,
                  model.config.std)  # fmt: skip
    want = Segmenter(model).preprocess(imgs)  # mixed sizes, one batch
    assert got.shape == (2, 3, 32, 32)
    assert torch.allclose(got, want, atol=1e-6)
