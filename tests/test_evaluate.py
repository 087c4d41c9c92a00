"""The evaluation protocol and `promptservo evaluate` on a tiny checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.cli import main
from services.segmenter import build_model
from services.segmenter.checkpoint import save_checkpoint
from services.segmenter.data.sample import Sample
from services.segmenter.evaluate import combine, evaluate_segmenter, save_figure
from services.segmenter.metrics import RESULT_KEYS

KEYS = set(RESULT_KEYS)


def pair_samples(n: int, size: int = 24) -> list[Sample]:
    """n referents, each an object sample then an affordance sample (a part of the object)."""
    rng = np.random.default_rng(0)
    out = []
    for k in range(n):
        img = rng.integers(0, 255, (size, size, 3), dtype=np.uint8)
        whole = np.zeros((size, size), bool)
        whole[4:16, 3 + k : 15 + k] = True
        part = whole.copy()
        part[10:] = False
        out.append(Sample(img, whole, "the mug", "object", f"s/{k}"))
        out.append(Sample(img, part, "the part of the mug you hold", "affordance", f"s/{k}"))
    return out


class Oracle:
    """Predicts the ground truth (or its complement): the protocol's extreme scores."""

    def __init__(self, samples: list[Sample], invert: bool = False) -> None:
        self.by_prompt = {(s.image.tobytes(), s.prompt): s.mask for s in samples}
        self.invert = invert
        self.calls = 0

    def predict(self, images: list[np.ndarray], prompts: list[str]) -> list[np.ndarray]:
        self.calls += 1
        out = []
        for img, p in zip(images, prompts, strict=True):
            m = self.by_prompt[(img.tobytes(), p)].astype(np.float32)
            out.append(1 - m if self.invert else m)
        return out


def test_overall_is_the_mean_of_the_two_kinds() -> None:
    obj = {k: 0.2 for k in KEYS} | {"n": 3}
    aff = {k: 0.6 for k in KEYS} | {"n": 3}
    overall = combine({"object": obj, "affordance": aff})
    assert overall["n"] == 6
    assert all(overall[k] == pytest.approx(0.4) for k in KEYS - {"n"})
    assert combine({"object": obj}) == obj
    with pytest.raises(ValueError):
        combine({})


def test_perfect_and_inverted_predictions_score_the_extremes() -> None:
    samples = pair_samples(4)
    perfect = evaluate_segmenter(Oracle(samples), samples, batch_size=3, progress=False)
    assert set(perfect.results) == {"overall", "object", "affordance"}
    for kind in ("object", "affordance"):
        r = perfect.results[kind]
        assert r["n"] == 4 and r["mae"] == 0 and r["sm"] == pytest.approx(1.0)
        assert r["maxf"] == pytest.approx(1.0, abs=1e-3)
    inverted = evaluate_segmenter(Oracle(samples, invert=True), samples, progress=False)
    assert inverted.results["overall"]["mae"] == pytest.approx(1.0)
    assert inverted.results["overall"]["sm"] < 0.1
    table = perfect.table().splitlines()
    assert table[0].split()[:5] == ["n", "MAE", "Sm", "wF", "maxF"]
    assert [line.split()[0] for line in table[1:]] == ["overall", "object", "affordance"]


def test_limit_and_negative_samples(tmp_path: Path) -> None:
    samples = pair_samples(3)
    neg = Sample(samples[0].image, np.zeros((24, 24), bool), "the banana", "negative", "n/0")
    ev = evaluate_segmenter(
        Oracle(samples + [neg]), [neg, *samples], limit=5, keep_examples=2, progress=False
    )
    assert ev.results["object"]["n"] == 2 and ev.results["affordance"]["n"] == 2
    assert [e.kind for e in ev.examples] == ["object", "affordance"]
    fig = save_figure(ev.examples, tmp_path / "grid.png", title="t")
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_evaluate_command_prints_table_and_writes_json_and_figure(tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=64)
    ckpt = save_checkpoint(model, tmp_path / "ckpt")
    out_json, fig = tmp_path / "r" / "eval.json", tmp_path / "r" / "grid.png"
    rc = main(
        [
            "evaluate",
            "--checkpoint", str(ckpt),
            "--data", "workspace:split=test,seed=3,n=3,size=64",
            "--json", str(out_json),
            "--figure", str(fig),
            "--figure-rows", "4",
            "--batch-size", "4",
        ]
    )  # fmt: skip
    assert rc == 0
    text = capsys.readouterr().out
    header = next(line for line in text.splitlines() if "MAE" in line)
    assert header.split()[:5] == ["n", "MAE", "Sm", "wF", "maxF"]
    for label in ("overall", "object", "affordance"):
        assert any(line.startswith(label) for line in text.splitlines())
    data = json.loads(out_json.read_text())
    for kind in ("overall", "object", "affordance"):
        assert set(data[kind]) == KEYS
    assert data["object"]["n"] == data["affordance"]["n"] == 3 and data["overall"]["n"] == 6
    assert data["overall"]["mae"] == pytest.approx(
        (data["object"]["mae"] + data["affordance"]["mae"]) / 2
    )
    assert fig.read_bytes()[:4] == b"\x89PNG"


def test_evaluate_command_explains_a_missing_checkpoint(tmp_path: Path, capsys) -> None:
    rc = main(
        ["evaluate", "--checkpoint", str(tmp_path / "nope"), "--data", "workspace:seed=0,n=1"]
    )
    assert rc == 2
    assert "does not exist" in capsys.readouterr().err
