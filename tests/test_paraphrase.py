"""Paraphrase matching of the text tower (``promptservo train-text``) and held-out grasp
wordings (``sim batch --wording heldout``)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from services.cli import main
from services.segmenter import build_model
from services.segmenter.checkpoint import load_checkpoint, save_checkpoint
from services.segmenter.train.paraphrase import (
    contrastive_loss,
    find_null_embedding,
    match_paraphrases,
    referent_targets,
    relative_error,
    sample_absent_wordings,
    sample_paraphrases,
)
from services.segmenter.train.text_warmup import ReferentVocab, text_tower_parameters
from services.world import grammar as G

pytestmark = pytest.mark.timeout(300)


def _heldout_phrases() -> list[str]:
    return [x.lower() for x in G.heldout_literals()]


def test_pairs_are_deterministic_and_keep_the_pools_apart() -> None:
    a = sample_paraphrases(96, seed=4)
    assert a == sample_paraphrases(96, seed=4) and a != sample_paraphrases(96, seed=5)
    held = _heldout_phrases()
    # Training wordings never contain a held-out phrase ...
    assert not [it.wording for it in a if any(h in it.wording.lower() for h in held)]
    # ... and every held-out wording is in a held-out frame.
    h = sample_paraphrases(96, seed=4, wording="heldout")
    assert all(any(p in it.wording.lower() for p in held) for it in h), [
        it.wording for it in h if not any(p in it.wording.lower() for p in held)
    ]
    vocab = ReferentVocab.from_world()
    parts = {vocab.parts[it.label[2]] for it in a}
    assert "whole" in parts and len(parts) > 2  # object-oriented and part prompts both
    assert all(it.templates for it in a)
    # A wording's templates are its referent's: an object prompt's are object templates, a
    # part prompt's name the part or its use (never the bare "pick up the ...").
    for it in a:
        if vocab.parts[it.label[2]] != "whole":
            assert not any(t.startswith(("pick up the", "grab the", "find the")) and " by " not in t
                           for t in it.templates), it  # fmt: skip
    with pytest.raises(ValueError):
        sample_paraphrases(4, seed=0, wording="secret")


def test_targets_are_rescaled_centroids_and_the_losses_behave() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=32).eval()
    clip, tok = model.backbone.clip, model.backbone.tokenize
    items = sample_paraphrases(24, seed=2)
    targets, table = referent_targets(clip, tok, items)
    for it, t in zip(items, targets, strict=True):
        members = torch.stack([table[x] for x in it.templates])
        assert torch.allclose(t.norm(), members.norm(dim=-1).mean(), rtol=1e-4)
        c = members.mean(0)
        assert float(torch.nn.functional.cosine_similarity(t, c, dim=0)) > 0.9999
    assert torch.allclose(relative_error(targets, targets), torch.zeros(len(items)))
    labels = torch.arange(len(items))[:, None].repeat(1, 3)  # all different referents
    good = contrastive_loss(targets, targets, labels, 0.1)
    bad = contrastive_loss(targets.roll(1, 0), targets, labels, 0.1)
    assert float(good) < float(bad)
    # Same-label rows are no negatives: two copies of one target do not compete.
    dup = torch.cat([targets[:1], targets[:1]])
    same = torch.zeros(2, 3, dtype=torch.long)
    assert float(contrastive_loss(dup, dup, same, 0.1)) == pytest.approx(0.0, abs=1e-6)


def test_matching_moves_only_the_text_tower_and_pulls_wordings_in() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=32)
    text = {id(p) for p in text_tower_parameters(model.backbone.clip)}
    before = {n: p.detach().clone() for n, p in model.named_parameters()}
    grads = {n: p.requires_grad for n, p in model.named_parameters()}
    result = match_paraphrases(model, steps=60, batch_size=64, lr=3e-3, pool_size=256,
                               heldout_size=64, progress=False)  # fmt: skip
    changed = {n for n, p in model.named_parameters() if not torch.equal(p, before[n])}
    by_name = dict(model.named_parameters())
    assert changed and all(id(by_name[n]) in text for n in changed)
    assert {n: p.requires_grad for n, p in model.named_parameters()} == grads
    assert result.steps == 60 and result.before.n == 64
    assert result.before.template_drift == 0.0
    # On its own pool the student ends closer to the targets than the teacher was.
    assert result.train_after.relative_error < result.before.relative_error
    assert result.after.relative_error < result.before.relative_error
    with pytest.raises(ValueError):
        match_paraphrases(model, steps=0, progress=False)


def test_train_text_command_writes_a_loadable_checkpoint(tmp_path: Path, capsys) -> None:
    torch.manual_seed(0)
    src = save_checkpoint(build_model("clipunetr", "tabletop-micro").eval(), tmp_path / "src")
    out = tmp_path / "out"
    rc = main(["train-text", "--checkpoint", str(src), "--out", str(out), "--steps", "3",
               "--batch-size", "16", "--pool", "64", "--heldout", "32", "--quiet",
               "--threads", "1"])  # fmt: skip
    assert rc == 0
    printed = capsys.readouterr().out
    assert "held-out wordings (32)" in printed and str(out) in printed
    model = load_checkpoint(out)
    extra = json.loads((out / "config.json").read_text())["extra"]
    assert extra["history"][-1]["stage"] == "train-text"
    assert extra["paraphrase"]["recipe"]["steps"] == 3
    assert json.loads((out / "paraphrase.json").read_text())["steps"] == 3
    orig = load_checkpoint(src)
    text = {id(p) for p in text_tower_parameters(orig.backbone.clip)}
    new = dict(model.named_parameters())
    for name, p in orig.named_parameters():
        if id(p) not in text:  # the image tower and the decoder are exactly the source's
            assert torch.equal(p, new[name]), name
    # The new folder must not overwrite its source, and a missing source is a clear error.
    assert main(["train-text", "--checkpoint", str(src), "--out", str(src), "--quiet"]) == 2
    assert "is the checkpoint itself" in capsys.readouterr().err
    assert main(["train-text", "--checkpoint", str(tmp_path / "nope"), "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2  # fmt: skip
    assert "does not exist" in capsys.readouterr().err


def test_a_heldout_grasp_prompt_is_seeded_heldout_and_names_the_referent() -> None:
    from services.sim.batch import grasp_case
    from services.world.rich_prompts import rich_object_prompt  # noqa: F401  (the source)

    held = _heldout_phrases()
    prompts = []
    for seed in range(30):
        case = grasp_case(seed)
        p = case.prompt("heldout")
        assert p == grasp_case(seed).prompt("heldout")  # drawn by the seed, not the run
        assert p != case.prompt("template")
        assert case.target_id in case.visible
        prompts.append(p)
    # Each prompt comes from the held-out pool: a held-out frame or decoration is in it.
    assert all(any(h in p.lower() for h in held) for p in prompts), prompts
    assert len(set(prompts)) > 20


def test_sim_batch_runs_heldout_wordings(capsys) -> None:
    from services.sim.batch import grasp_case

    code = main(["sim", "batch", "--n", "1", "--seed0", "8", "--segmenter", "oracle",
                 "--max-steps", "6", "--json", "--quiet", "--wording", "heldout"])  # fmt: skip
    assert code in (0, 1)
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["wording"] == "heldout" and out["n"] == 1
    assert out["runs"][0]["prompt"] == grasp_case(8).prompt("heldout")


def test_absent_wordings_name_only_things_outside_the_catalogue() -> None:
    from services.world.catalogue import KINDS
    from services.world.prompts import OBJECT_TEMPLATES

    a = sample_absent_wordings(200, seed=1)
    assert a == sample_absent_wordings(200, seed=1) and len(set(a)) > 100
    train_nouns, held_nouns = G.ABSENT_NOUNS["train"], G.ABSENT_NOUNS["heldout"]
    names = {n for k in KINDS.values() for n in k.nouns}
    for text in a:
        low = text.lower()
        assert not any(f" {n}" in f" {low}" for n in names if len(n) > 3), text
        assert not any(n in low for n in held_nouns if n not in train_nouns), text
    # half of them in the base templates, which is how the absent-object test prompts read
    starts = {t.split("{")[0] for t in OBJECT_TEMPLATES if t.split("{")[0]}
    assert sum(any(t.startswith(s) for s in starts) for t in a[::2]) > 60
    held = sample_absent_wordings(100, seed=1, wording="heldout")
    # (a typo may hit the noun in the grammar's decorated half)
    assert sum(any(n in t.lower() for n in held_nouns) for t in held) >= 85


def test_a_null_embedding_empties_the_map_on_views_it_was_not_fitted_on() -> None:
    # A random micro decoder barely reads its text, so this needs a trained one: the shipped.
    import numpy as np

    from services.segmenter.data.spec import open_dataset
    from services.segmenter.data.torch_dataset import normalise
    from services.segmenter.inference import DEFAULT_MODEL_DIR

    torch.manual_seed(0)
    model = load_checkpoint(DEFAULT_MODEL_DIR)
    for p in model.parameters():
        p.requires_grad_(False)
    data = open_dataset("workspace:seed=3,n=8,size=64", train=True, progress=False)  # fast
    order = [0, 2, 3, 4, 6, 7, 1, 5]  # held back last: views 1 and 5, a utensil in each
    x = torch.from_numpy(np.stack([data[i].image for i in order])).permute(0, 3, 1, 2) / 255
    x = normalise(x, model.config.mean, model.config.std)
    assert data[1].prompt == "look at the kitchen utensil"
    init = model.encode_text(model.tokenize([data[1].prompt]))[0]
    before = model(x[6:], text_embedding=init.expand(2, -1))[-1].amax()  # probabilities
    null = find_null_embedding(model, x, init, steps=40, batch_size=6)
    assert float(before) > 0.9  # the start draws the utensil
    assert null.embedding.shape == init.shape and null.empty_fraction == 1.0
    # every held-back pixel below the 0.5 that makes a map non-empty (version 4: 0.0003 at
    # 160 px; version 5, these 64 px views: 0.26)
    assert null.max_probability < 0.5
    after = model(x[6:], text_embedding=null.embedding.expand(2, -1))[-1].amax()
    # the fit scored the views in a batch of 8, this call in a batch of 2: the conv stem's
    # kernels differ with the batch size (logits by up to 0.016 of 19 for version 5)
    assert float(after) == pytest.approx(null.max_probability, abs=5e-3)
    with pytest.raises(ValueError, match="at least 4 views"):
        find_null_embedding(model, x[:3], init)


def test_matching_with_a_null_pulls_absent_wordings_onto_it() -> None:
    torch.manual_seed(0)
    model = build_model("clipunetr", "tabletop-micro", input_size=32)
    null = torch.randn(model.backbone.embed_dim) * 3
    result = match_paraphrases(model, steps=60, batch_size=64, lr=3e-3, pool_size=128,
                               heldout_size=64, null=null, absent_size=128,
                               progress=False)  # fmt: skip
    assert result.before.absent_to_null is not None and result.after.absent_to_null is not None
    assert result.after.absent_to_null < 0.75 * result.before.absent_to_null
    plain = match_paraphrases(model, steps=1, batch_size=8, pool_size=16, heldout_size=8,
                              progress=False)  # fmt: skip
    assert plain.after.absent_to_null is None
