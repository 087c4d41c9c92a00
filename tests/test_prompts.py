"""Referring-expression prompts: templates, unambiguity, negatives and the test protocol."""

from __future__ import annotations

import numpy as np
import pytest

from services.world import (
    AFFORDANCE_TEMPLATES,
    UMD_AFFORDANCES,
    CameraPose,
    Lighting,
    Referent,
    Scene,
    SceneObject,
    Table,
    affordance_prompt_for,
    affordance_prompts,
    all_templates,
    get_kind,
    mask_for,
    object_prompt_for,
    object_prompts,
    prompt_for_target,
    render_sample,
    render_view,
    sample_scene,
    sample_training_prompt,
)
from services.world import test_prompt_samples as protocol_samples
from services.world import test_prompts as protocol_prompts
from services.world.catalogue import KINDS
from services.world.prompts import hard_negative_pairs, negative_prompt

TABLE = Table(texture="plain", seed=2)


def scene_of(*specs: tuple[str, str]) -> Scene:
    xs = np.linspace(0.15, 0.75, len(specs)) if len(specs) > 1 else [0.45]
    objs = tuple(
        SceneObject(i, kind, colour, float(x), 0.3)
        for i, ((kind, colour), x) in enumerate(zip(specs, xs, strict=True))
    )
    return Scene(TABLE, Lighting(), objs)


def test_at_least_39_distinct_templates_of_both_kinds() -> None:
    ts = all_templates()
    texts = [t for _, t in ts]
    assert len(texts) == len(set(texts)) >= 39
    kinds = {k for k, _ in ts}
    assert kinds == {"object", "affordance"}
    assert sum(k == "object" for k, _ in ts) >= 15
    assert sum(k == "affordance" for k, _ in ts) >= 15
    assert any("a photo of" in t for t in texts)


def test_affordance_templates_cover_the_umd_labels_generically() -> None:
    assert set(UMD_AFFORDANCES) <= set(AFFORDANCE_TEMPLATES)
    rng = np.random.default_rng(0)
    for aff in UMD_AFFORDANCES:
        for tool in ("turner", "ladle", "shears", "tenderizer"):
            p = affordance_prompt_for(tool, aff, rng)
            assert tool in p and "{" not in p
    assert affordance_prompt_for("shears", "cut", np.random.default_rng(0)).count("cuts") == 0
    with pytest.raises(KeyError, match="unknown affordance 'fly'; valid: grasp"):
        affordance_prompt_for("knife", "fly", rng)
    p = affordance_prompt_for("mug", "grasp", np.random.default_rng(1), part="handle")
    assert "mug" in p
    assert (
        object_prompt_for("apple", np.random.default_rng(3), colour="red").count("red apple") == 1
    )


def test_the_brief_examples_are_produced() -> None:
    scene = scene_of(("mug", "blue"), ("knife", "black"), ("hammer", "red"), ("spoon", "silver"))
    mug, knife, hammer, spoon = scene.objects
    assert "the part of the mug you hold" in affordance_prompts(mug, "handle", scene)
    assert "where the knife cuts" in affordance_prompts(knife, "blade", scene)
    assert "the handle of the hammer" in affordance_prompts(hammer, "handle", scene)
    assert "grab the spoon by its handle" in affordance_prompts(spoon, "handle", scene)
    fruit = scene_of(("banana", "yellow"), ("marker", "red"))
    assert "the yellow banana" in object_prompts(fruit.objects[0], fruit)
    assert "something to write with" in object_prompts(fruit.objects[1], fruit)
    assert "a photo of a banana" in object_prompts(fruit.objects[0], fruit)
    # Combinations of both kinds: an affordance template around a colour/shape description.
    combo = affordance_prompts(fruit.objects[1], "barrel", fruit)
    assert "the part of the red marker you hold" in combo


def test_prompts_are_unambiguous_in_their_scene() -> None:
    two_fruit = scene_of(("apple", "red"), ("apple", "green"), ("lemon", "yellow"))
    red, green, lemon = two_fruit.objects
    ps = object_prompts(red, two_fruit)
    assert "the round fruit" not in ps and "the apple" not in ps
    assert "the red apple" in ps and "the red fruit" in ps
    assert "the oval fruit" in object_prompts(lemon, two_fruit)
    assert "something to eat" not in ps
    alone = scene_of(("apple", "red"), ("marker", "blue"))
    assert "the round fruit" in object_prompts(alone.objects[0], alone)
    assert "something to eat" in object_prompts(alone.objects[0], alone)
    markers = scene_of(("marker", "red"), ("marker", "blue"), ("knife", "black"))
    mp = object_prompts(markers.objects[0], markers)
    assert "the marker" not in mp and "something to write with" not in mp
    assert "the red marker" in mp
    ap = affordance_prompts(markers.objects[1], "cap", markers)
    assert "the cap of the blue marker" in ap and "the cap of the marker" not in ap
    # Two identical objects cannot be told apart at all.
    twins = scene_of(("lemon", "yellow"), ("lemon", "yellow"))
    assert object_prompts(twins.objects[0], twins) == []


@pytest.mark.parametrize("seed", range(8))
def test_no_prompt_is_shared_by_two_referents(seed: int) -> None:
    scene = sample_scene(np.random.default_rng(seed), (4, 8), kinds=None)
    owner: dict[str, object] = {}
    for o in scene.objects:
        for p in object_prompts(o, scene):
            assert owner.setdefault(p, o.id) == o.id, f"{p!r} fits two objects"
        for part in get_kind(o.kind).part_names:
            for p in affordance_prompts(o, part, scene):
                key = (o.id, part)
                assert owner.setdefault(p, key) == key, f"{p!r} fits two referents"
    for p in owner:
        assert "{" not in p and "  " not in p and " a a" not in p and not p.startswith("a a")


def test_articles_agreement_and_whole_object_parts() -> None:
    scene = scene_of(
        ("apple", "red"), ("marker", "orange"), ("scissors", "black"), ("tennis_ball", "yellow")
    )
    apple, marker, scissors, ball = scene.objects
    assert "an apple" in object_prompts(apple, scene)
    assert "an orange marker" in object_prompts(marker, scene)
    sp = object_prompts(scissors, scene)
    assert "a pair of scissors" in sp and "a scissors" not in sp
    cut = affordance_prompts(scissors, "blades", scene)
    assert "where the scissors cut" in cut and "where the scissors cuts" not in cut
    assert "grab the scissors by their handles" in affordance_prompts(scissors, "handles", scene)
    bp = affordance_prompts(ball, "ball", scene)
    assert bp and not any("ball of the" in p for p in bp)


def test_prompt_for_target() -> None:
    assert prompt_for_target("banana") == "the yellow banana"
    assert prompt_for_target("pepper", "red") == "the red pepper"
    assert prompt_for_target("pepper") == "the red pepper"
    assert prompt_for_target("marker", "blue") == "the blue marker"
    with pytest.raises(KeyError, match="valid kinds"):
        prompt_for_target("durian")
    with pytest.raises(KeyError, match="valid: red, blue"):
        prompt_for_target("marker", "silver")


def test_negative_prompts_refer_to_nothing() -> None:
    view, scene, _ = render_sample(np.random.default_rng(5))
    taken = set()
    for o in scene.objects:
        taken |= set(object_prompts(o, scene))
        for part in get_kind(o.kind).part_names:
            taken |= set(affordance_prompts(o, part, scene))
    for seed in range(20):
        s = sample_training_prompt(scene, np.random.default_rng(seed), p_negative=1.0)
        assert s.kind == "negative" and s.referent is None
        assert not mask_for(view, s.referent).any()
        assert s.prompt not in taken
        present = {get_kind(o.kind).noun for o in scene.objects}
        assert not any(f"the {n}" == s.prompt for n in present)


def test_training_prompts_mix_kinds_and_refer_to_visible_pixels() -> None:
    kinds = {"object": 0, "affordance": 0, "negative": 0}
    for seed in range(40):
        rng = np.random.default_rng(seed)
        view, scene, _ = render_sample(rng, (128, 128))
        s = sample_training_prompt(scene, rng, p_negative=0.2, view=view)
        kinds[s.kind] += 1
        if s.kind == "negative":
            assert s.referent is None
            continue
        mask = mask_for(view, s.referent)
        assert mask.any(), f"{s} has an empty mask"
        if s.kind == "affordance":
            assert s.referent.part is not None
            assert np.array_equal(mask, view.part_masks[(s.referent.object_id, s.referent.part)])
        else:
            assert s.referent.part is None
    assert all(n >= 3 for n in kinds.values()), kinds
    with pytest.raises(ValueError, match="p_negative"):
        sample_training_prompt(scene, np.random.default_rng(0), p_negative=1.5)


def test_test_protocol_gives_one_prompt_of_each_kind() -> None:
    scene = scene_of(("knife", "black"), ("banana", "yellow"), ("mug", "white"))
    for o in scene.objects:
        obj_p, aff_p = protocol_prompts(scene, o, np.random.default_rng(o.id))
        assert obj_p in object_prompts(o, scene)
        a, b = protocol_samples(scene, o.id, np.random.default_rng(o.id))
        assert (a.prompt, b.prompt) == (obj_p, aff_p)
        assert a.kind == "object" and a.referent == Referent(o.id)
        assert b.kind == "affordance" and b.referent.part is not None
        assert get_kind(o.kind).part(b.referent.part).affordance is not None
        assert aff_p in affordance_prompts(o, b.referent.part, scene)
    twins = scene_of(("lemon", "yellow"), ("lemon", "yellow"))
    with pytest.raises(ValueError, match="cannot be told apart"):
        protocol_prompts(twins, 0, np.random.default_rng(0))


def test_mask_for_objects_and_parts() -> None:
    scene = scene_of(("spatula", "red"))
    view = render_view(scene, CameraPose(0.45, 0.3, height=0.4))
    whole = mask_for(view, Referent(0))
    blade = mask_for(view, Referent(0, "blade"))
    handle = mask_for(view, Referent(0, "handle"))
    assert blade.any() and handle.any()
    assert np.array_equal(blade | handle, whole) and not (blade & handle).any()
    assert not mask_for(view, Referent(7)).any()
    assert not mask_for(view, None).any()


# ---- the rich grammar and its held-out split ------------------------------------------------

import re  # noqa: E402

from services.world import grammar as G  # noqa: E402
from services.world import rich_prompts as P  # noqa: E402


def _heldout_patterns() -> list[re.Pattern[str]]:
    return [re.compile(rf"\b{re.escape(x.lower())}\b") for x in G.heldout_literals()]


def test_every_heldout_entry_has_a_phrase_that_training_lacks() -> None:
    lits = G.heldout_literals()
    n_entries = (
        len(G.OBJECT_FRAMES["heldout"])
        + len(G.USAGE_FRAMES["heldout"])
        + len(G.PART_FRAMES["heldout"])
        + len(G.GRAB_FRAMES["heldout"])
        + sum(len(v) for v in G.AFFORDANCE_FRAMES["heldout"].values())
        + len(G.PREFIXES["heldout"])
        + len(G.SUFFIXES["heldout"])
        + len(G.ABSENT_NOUNS["heldout"])
    )
    assert len(lits) == n_entries
    train = set(G.OBJECT_FRAMES["train"]) | set(G.PART_FRAMES["train"])
    assert not train & (set(G.OBJECT_FRAMES["heldout"]) | set(G.PART_FRAMES["heldout"]))
    assert not set(G.ABSENT_NOUNS["train"]) & set(G.ABSENT_NOUNS["heldout"])
    assert set(G.AFFORDANCE_FRAMES["heldout"]) == set(G.AFFORDANCE_FRAMES["train"])


def test_training_sampler_never_writes_a_heldout_wording() -> None:
    pats = _heldout_patterns()
    kinds: dict[str, int] = {}
    n = 0
    for seed in range(60):
        scene = sample_scene(np.random.default_rng(seed))
        for j in range(40):
            ps = P.sample_rich_training_prompt(scene, np.random.default_rng([seed, j]), 0.3)
            low = ps.prompt.lower()
            hit = [p.pattern for p in pats if p.search(low)]
            assert not hit, (ps.prompt, hit)
            kinds[ps.kind] = kinds.get(ps.kind, 0) + 1
            n += 1
    assert n == 2400 and set(kinds) == {"object", "affordance", "negative"}
    assert 0.2 < kinds["negative"] / n < 0.4


def test_heldout_test_prompts_use_heldout_frames_and_keep_the_referent() -> None:
    pats = _heldout_patterns()
    for seed in range(3):
        view, scene, _ = render_sample(np.random.default_rng(seed), (96, 96))
        for obj in scene.objects:
            try:
                a, b = protocol_samples(scene, obj, np.random.default_rng(7), view=view)
            except ValueError:
                continue
            h1, h2 = P.heldout_test_prompt_samples(scene, obj, np.random.default_rng(7), view=view)
            assert (h1.referent, h2.referent) == (a.referent, b.referent)
            assert (h1.kind, h2.kind) == ("object", "affordance")
            for ps in (h1, h2):
                assert any(p.search(ps.prompt.lower()) for p in pats), ps.prompt


def test_rich_prompts_vary_surface_and_vocabulary() -> None:
    seen = set()
    scene = scene_of(("mug", "blue"), ("knife", "black"), ("banana", "yellow"))
    for j in range(600):
        ps = P.sample_rich_training_prompt(scene, np.random.default_rng(j), 0.0)
        seen.add(ps.prompt)
    text = "\n".join(seen)
    assert len(seen) > 300
    assert any(p.isupper() for p in seen) and any(p.endswith("!") for p in seen)
    assert re.search(r"\b(please|could you|pls)\b", text, re.I)
    assert re.search(r"coffee (mug|cup)|teacup|kitchen knife", text, re.I)
    assert re.search(r"the thing you (cut|drink from)", text, re.I)


def test_usages_are_offered_only_when_they_single_out_the_object() -> None:
    scene = scene_of(("knife", "black"), ("scissors", "red"), ("mug", "blue"))
    knife, _scissors, mug = scene.objects
    assert "the thing you cut with" not in P._usages_for(knife, scene.objects)
    assert "the thing you drink from" in P._usages_for(mug, scene.objects)
    alone = scene_of(("knife", "black"), ("mug", "blue"))
    assert "the thing you cut with" in P._usages_for(alone.objects[0], alone.objects)


def test_relative_descriptions_follow_the_layout() -> None:
    scene = scene_of(("apple", "red"), ("apple", "green"), ("mug", "blue"))
    layout = {0: P.Placed(10, 50, 300), 1: P.Placed(60, 50, 100), 2: P.Placed(90, 50, 200)}
    left = P.relative_descriptions(scene.objects[0], scene, layout, 100)
    right = P.relative_descriptions(scene.objects[1], scene, layout, 100)
    assert "the left apple" in left and "the biggest apple" in left
    assert "the right apple" in right and "the smallest apple" in right
    assert "the left apple" not in right and "the biggest apple" not in right
    assert not set(left) & set(right)  # no phrase fits both apples
    assert "the apple next to the mug" in right and "the apple next to the mug" not in left
    # too close to call: no left/right
    near = {0: P.Placed(50, 50, 100), 1: P.Placed(53, 50, 100), 2: P.Placed(90, 50, 200)}
    close = P.relative_descriptions(scene.objects[0], scene, near, 100)
    assert not {"the left apple", "the leftmost apple", "the apple on the left"} & set(close)


def test_typos_spare_left_right_and_plurals_agree() -> None:
    for j in range(200):
        out = G.typo("the apple left of the rightmost mug", np.random.default_rng(j))
        assert " left " in out and "rightmost" in out
    assert G.pluralise("red knife") == "red knives"
    assert G.pluralise("tennis ball") == "tennis balls"
    assert G.pluralise("scissors") == "scissors"
    assert G.typo("a b", np.random.default_rng(0)) == "a b"


def test_absent_prompts_name_nothing_in_the_scene() -> None:
    from services.world import KINDS

    words = {n for k in KINDS.values() for n in (*k.nouns, *k.categories)}
    for pool in G.ABSENT_NOUNS.values():
        assert not set(pool) & words
    scene = scene_of(("apple", "red"), ("mug", "blue"))
    for j in range(200):
        p = P.absent_prompt(scene, np.random.default_rng(j))
        assert p is not None
        low = p.lower()
        assert not re.search(r"\bred apple\b|\bblue (mug|cup)\b", low), p
    for j in range(50):
        assert P.absent_test_prompt(scene, np.random.default_rng(j))


def test_a_plural_possessive_takes_no_s() -> None:
    from services.world.prompts import _fill_part

    assert _fill_part("the {obj}'s {part}", "green scissors", True, "handles") == (
        "the green scissors' handles"
    )
    assert _fill_part("the {obj}'s {part}", "yellow banana", False, "peel") == (
        "the yellow banana's peel"
    )


# --- hard negatives: a colour and a kind that are each in view, but not together ---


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
