"""The text tower's referent warm-up, FiLM at every tap, and warm starts from a checkpoint."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.cli import main
from services.segmenter import build_model
from services.segmenter.checkpoint import save_checkpoint
from services.segmenter.train.loop import init_from_checkpoint, parse_model_args
from services.segmenter.train.text_warmup import (
    WHOLE,
    ReferentVocab,
    freeze_text_tower,
    sample_prompt_pool,
    text_tower_parameters,
    warmup_text_tower,
)

pytestmark = pytest.mark.timeout(300)


def test_prompt_pool_labels_name_the_referent_and_are_deterministic() -> None:
    vocab = ReferentVocab.from_world()
    assert "banana" in vocab.kinds and "yellow" in vocab.colours and WHOLE in vocab.parts
    a = sample_prompt_pool(64, seed=3, vocab=vocab)
    b = sample_prompt_pool(64, seed=3, vocab=vocab)
    assert a.prompts == b.prompts and np.array_equal(a.labels, b.labels)
    assert len(a) == 64 and a.labels.shape == (64, 3)
    for prompt, (k, c, p) in zip(a.prompts, a.labels, strict=True):
        kind, colour, part = vocab.kinds[k], vocab.colours[c], vocab.parts[p]
        # Every label is one the catalogue allows for that kind.
        from services.world.catalogue import KINDS

        assert colour in KINDS[kind].colours
        assert part == WHOLE or part in {s.name for s in KINDS[kind].parts}
        assert prompt.strip()


def test_warmup_makes_the_text_tower_tell_referents_apart() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=32)  # frozen backbone
    vocab = ReferentVocab.from_world()
    held = sample_prompt_pool(256, seed=99, vocab=vocab)
    before = [p.detach().clone() for p in text_tower_parameters(model.backbone.clip)]
    result = warmup_text_tower(model, steps=150, batch_size=64, lr=3e-3, pool_size=1024,
                               progress=False)  # fmt: skip
    after = list(text_tower_parameters(model.backbone.clip))
    assert any(not torch.equal(x, y) for x, y in zip(before, after, strict=True))
    assert all(not p.requires_grad for p in after)  # frozen again, as it was
    chance = np.bincount(held.labels[:, 0]).max() / len(held)  # majority-class kind accuracy
    assert result.accuracy[0] > chance + 0.15, (result, chance)
    assert result.accuracy[2] > 0.5  # part (whole vs handle, blade, ...) is mostly in the words


def test_freeze_text_tower_touches_only_the_text_tower() -> None:
    model = build_model("clipunetr", "tabletop-micro", finetune=True, input_size=32)
    clip = model.backbone.clip
    n = freeze_text_tower(clip)
    assert n == sum(p.numel() for p in text_tower_parameters(clip)) > 0
    assert all(p.requires_grad for p in clip.visual.parameters())
    assert not clip.token_embedding.weight.requires_grad


def test_film_all_starts_as_film_last_and_init_warm_starts(tmp_path: Path) -> None:
    torch.manual_seed(0)
    last = build_model("clipunetr", "tabletop-micro", input_size=32).eval()
    save_checkpoint(last, tmp_path / "v1")
    grown = build_model("clipunetr", "tabletop-micro", input_size=32, film="all").eval()
    new = init_from_checkpoint(grown, tmp_path / "v1")
    assert new and all(k.startswith("film_taps.") for k in new)
    x = torch.randn(2, 3, 32, 32)
    tokens = last.tokenize(["the red apple", "the handle of the mug"])
    with torch.no_grad():
        a, b = last(x, tokens)[-1], grown(x, tokens)[-1]
    torch.testing.assert_close(a, b)  # identity-initialised FiLM changes nothing at first
    with pytest.raises(ValueError, match="not in this model"):
        init_from_checkpoint(last, _save(grown, tmp_path / "v2"))
    with pytest.raises(ValueError, match="film must be"):
        build_model("clipunetr", "tabletop-micro", film="some")


def _save(model: torch.nn.Module, folder: Path) -> Path:
    save_checkpoint(model, folder)
    return folder


def test_model_args_parse_json_values() -> None:
    assert parse_model_args(["film=all", "widths=[4,8,8,16]", "negative_slope=0.1"]) == {
        "film": "all", "widths": [4, 8, 8, 16], "negative_slope": 0.1,
    }  # fmt: skip
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_model_args(["film"])


def test_train_command_with_warmup_film_all_init_and_frozen_text(tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    save_checkpoint(build_model("clipunetr", "tabletop-micro", input_size=64), tmp_path / "v1")
    out = tmp_path / "run"
    rc = main(
        [
            "train", "--model", "clipunetr", "--backbone", "tabletop-micro", "--finetune",
            "--model-arg", "film=all", "--init", str(tmp_path / "v1"),
            "--text-warmup", "5", "--freeze-text",
            "--data", "workspace:seed=0,n=8,size=64", "--out", str(out),
            "--steps", "2", "--batch-size", "4", "--input-size", "64",
            "--log-every", "1", "--save-every", "0", "--threads", "1",
        ]
    )  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "new (untrained) tensors: film_taps." in printed and "text warm-up: 5 steps" in printed
    warm = json.loads((out / "text-warmup.json").read_text())
    assert warm["steps"] == 5 and len(warm["accuracy"]) == 3
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["model_kwargs"]["film"] == "all"
    assert cfg["extra"]["train"]["freeze_text"] is True
