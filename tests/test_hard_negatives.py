"""Hard negatives: prompts about a colour or kind that is in view, but not together."""

from __future__ import annotations

import re

import numpy as np
import pytest

from services.world import (
    Lighting,
    Scene,
    SceneObject,
    Table,
    render_sample,
    sample_training_prompt,
)
from services.world.catalogue import KINDS
from services.world.prompts import hard_negative_pairs, negative_prompt

TABLE = Table(texture="plain", seed=2)


def scene_of(*specs: tuple[str, str]) -> Scene:
    xs = np.linspace(0.15, 0.75, len(specs))
    objs = tuple(
        SceneObject(i, kind, colour, float(x), 0.3)
        for i, ((kind, colour), x) in enumerate(zip(specs, xs, strict=True))
    )
    return Scene(TABLE, Lighting(), objs)


def test_pairs_look_like_the_scene_but_are_not_in_it() -> None:
    scene = scene_of(("pepper", "yellow"), ("banana", "yellow"), ("mug", "white"))
    pairs = set(hard_negative_pairs(scene))
    have = {(o.kind, o.colour) for o in scene.objects}
    assert pairs and not pairs & have
    assert ("lemon", "yellow") in pairs  # an absent kind in a colour that is in view
    assert ("banana", "green") in pairs  # a present kind in a colour none of its objects has
    assert ("lemon", "green") not in pairs  # absent kind, absent colour: an easy negative
    colours = {o.colour for o in scene.objects}
    kinds = {o.kind for o in scene.objects}
    for kind, colour in pairs:
        assert colour in KINDS[kind].colours
        assert kind in kinds or colour in colours


def named_pairs(prompt: str) -> set[tuple[str, str]]:
    """The (kind, colour) pairs a prompt names: a colour word and one of the kind's nouns."""

    def has(word: str) -> bool:
        return re.search(rf"\b{re.escape(word)}\b", prompt) is not None

    return {
        (name, colour)
        for name, kind in KINDS.items()
        for colour in kind.colours
        if has(colour) and any(has(n) for n in kind.nouns)
    }


def test_hard_negatives_name_a_colour_and_kind_that_no_object_is() -> None:
    for seed in range(30):
        _, scene, _ = render_sample(np.random.default_rng(seed))
        have = {(o.kind, o.colour) for o in scene.objects}
        pairs = set(hard_negative_pairs(scene))
        for draw in range(5):
            prompt = negative_prompt(scene, np.random.default_rng([seed, draw]), hard=True)
            assert prompt is not None
            named = named_pairs(prompt)
            assert named & pairs, (prompt, sorted(pairs))
            assert not named & have, (prompt, sorted(have))


def test_p_hard_zero_replays_the_old_stream_and_one_gives_hard_negatives() -> None:
    _, scene, _ = render_sample(np.random.default_rng(3))
    for seed in range(20):
        a = sample_training_prompt(scene, np.random.default_rng(seed), 0.5)
        b = sample_training_prompt(scene, np.random.default_rng(seed), 0.5, p_hard=0.0)
        assert a == b
    pairs = hard_negative_pairs(scene)
    colours = {c for _, c in pairs}
    hard = [
        sample_training_prompt(scene, np.random.default_rng(seed), 1.0, p_hard=1.0)
        for seed in range(20)
    ]
    assert all(s.kind == "negative" and s.referent is None for s in hard)
    assert all(any(f" {c} " in f" {s.prompt} " for c in colours) for s in hard)
    with pytest.raises(ValueError, match="p_hard"):
        sample_training_prompt(scene, np.random.default_rng(0), 0.2, p_hard=1.5)


def test_workspace_spec_takes_p_hard_for_the_basic_grammar_only() -> None:
    from services.segmenter.data.spec import SpecError, format_spec, parse_spec
    from services.segmenter.data.workspace import WorkspaceDataset

    spec = parse_spec("workspace:seed=0,n=2,size=64,p_hard=0.5")
    assert spec.p_hard == 0.5  # type: ignore[union-attr]
    assert parse_spec(format_spec(spec)) == spec
    with pytest.raises(SpecError, match="p_hard"):
        parse_spec("workspace:seed=0,n=2,p_hard=2")
    with pytest.raises(ValueError, match="grammar=basic"):
        WorkspaceDataset(seed=0, n=2, size=64, train=True, p_hard=0.5, grammar="rich")
    ds = WorkspaceDataset(seed=0, n=2, size=64, train=True, p_negative=1.0, p_hard=1.0)
    s = ds[0]
    assert s.kind == "negative" and not s.mask.any()
    assert named_pairs(s.prompt) & set(hard_negative_pairs(ds.rendered(0).scene)), s.prompt
