"""The rich prompt grammar: wordings people type, for training, and a held-out split.

Built on :mod:`services.world.grammar` (commands, politeness, filler, synonyms, typos, plurals)
and on the template prompts' descriptions (:mod:`services.world.prompts`): relative position
(left/right of, nearest, biggest, "the other one"), uses and parts, and absent-object prompts.
The held-out split (wordings and templates training never sees) is the project's own benchmark
of whether the model reads words or memorised templates.
"""

from __future__ import annotations

import re
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from services.world import grammar as G
from services.world.catalogue import KINDS, ObjectKind, get_kind
from services.world.prompts import (
    _GRAB_AFFORDANCES,
    OBJECT_TEMPLATES,
    Description,
    PromptSample,
    Referent,
    _a,
    _competitors,
    _dedupe,
    _describe,
    _fill_object,
    _fill_part,
    _matches,
    _visible_sets,
    descriptions,
    first_positive,
    negative_prompt,
    parts_to_try,
)
from services.world.render import View
from services.world.scene import Scene, SceneObject

# the rich grammar (services.world.grammar): training wordings and a held-out split

Grammar = Literal["basic", "rich"]
GRAMMARS: tuple[str, ...] = ("basic", "rich")


@dataclass(frozen=True)
class Placed:
    """Where an object shows in a view: centroid (x, y) in pixels and visible area."""

    x: float
    y: float
    area: int


def layout_of(view: View) -> dict[int, Placed]:
    """Every visible object's centroid and area, from the view's masks."""
    out: dict[int, Placed] = {}
    for oid, m in view.object_masks.items():
        ys, xs = np.nonzero(m)
        if len(xs):
            out[oid] = Placed(float(xs.mean()), float(ys.mean()), int(len(xs)))
    return out


def _synonym(text: str, kind: ObjectKind, rng: np.random.Generator, p: float = 0.3) -> str:
    """``text`` with the kind's main noun swapped for one of the grammar's extra synonyms."""
    extra = G.EXTRA_NOUNS.get(kind.name, ())
    if extra and rng.random() < p and re.search(rf"\b{re.escape(kind.noun)}$", text):
        return text[: len(text) - len(kind.noun)] + G.choice(rng, extra)
    return text


def _usages_for(obj: SceneObject, others: Sequence[SceneObject]) -> list[str]:
    """Every use (base or grammar) that fits ``obj`` and no other object in ``others``."""
    kind = get_kind(obj.kind)
    out = []
    for usage in kind.usages:
        if not [o for o in others if usage in KINDS[o.kind].usages and o.id != obj.id]:
            out.append(usage)
    for usage, kinds in G.EXTRA_USAGES.items():
        if obj.kind in kinds and not [o for o in others if o.kind in kinds and o.id != obj.id]:
            out.append(usage)
    return out


def relative_descriptions(
    obj: SceneObject, scene: Scene, layout: dict[int, Placed], width: int
) -> list[str]:
    """Noun phrases (with article) that single ``obj`` out by where it is in the view:
    "the left apple", "the biggest fruit", "the mug next to the red knife". Only relations the
    layout settles with a clear margin (8 % of the width; 1.5x in area or distance)."""
    if obj.id not in layout:
        return []
    kind = get_kind(obj.kind)
    me = layout[obj.id]
    visible = [o for o in scene.objects if o.id in layout]
    margin = 0.08 * width
    out: list[str] = []
    descs = [d for d in _describe(kind, obj.colour) if len(d.attrs) <= 2]
    landmarks = [
        (o, ds)
        for o in visible
        if o.id != obj.id and (ds := descriptions(o, scene, visible=set(layout)))
    ]
    for d in descs:
        group = [o for o in visible if _matches(KINDS[o.kind], o.colour, d.attrs)]
        rest = [layout[o.id] for o in group if o.id != obj.id]
        if rest:
            if all(r.x - me.x >= margin for r in rest):
                out += [f"the {d.text} on the left", f"the left {d.text}", f"the leftmost {d.text}"]
            if all(me.x - r.x >= margin for r in rest):
                out += [
                    f"the {d.text} on the right",
                    f"the right {d.text}",
                    f"the rightmost {d.text}",
                ]
            if all(me.area >= 1.5 * r.area for r in rest):
                out += [f"the biggest {d.text}", f"the largest {d.text}"]
            if all(1.5 * me.area <= r.area for r in rest):
                out.append(f"the smallest {d.text}")
        for lm, lds in landmarks:
            at = layout[lm.id]
            ld = lds[0].text
            peers = [layout[o.id] for o in group if o.id not in (obj.id, lm.id)]
            if me.x <= at.x - margin and all(p.x > at.x - margin for p in peers):
                out += [f"the {d.text} left of the {ld}", f"the {d.text} to the left of the {ld}"]
            if me.x >= at.x + margin and all(p.x < at.x + margin for p in peers):
                out += [
                    f"the {d.text} right of the {ld}",
                    f"the {d.text} to the right of the {ld}",
                ]
            dist = np.hypot(me.x - at.x, me.y - at.y)
            if peers:
                near = all(1.5 * dist <= np.hypot(p.x - at.x, p.y - at.y) for p in peers)
            else:  # the only one: it must be the landmark's clear nearest neighbour
                near = all(
                    1.5 * dist <= np.hypot(layout[o.id].x - at.x, layout[o.id].y - at.y)
                    for o in visible
                    if o.id not in (obj.id, lm.id)
                )
            if near:
                out += [
                    f"the {d.text} next to the {ld}",
                    f"the {d.text} nearest the {ld}",
                    f"the {d.text} closest to the {ld}",
                ]
    return _dedupe(out)


def _article(text: str, plural: bool) -> str:
    return _a(Description(text, (), plural))


def rich_object_prompt(
    obj: SceneObject,
    scene: Scene,
    rng: np.random.Generator,
    *,
    wording: G.Wording = "train",
    visible: Collection[int] | None = None,
    layout: dict[int, Placed] | None = None,
    width: int = 0,
    deco: G.Decoration = G.TRAIN_DECORATION,
) -> str | None:
    """One object-oriented prompt for ``obj`` in the rich grammar's ``wording`` pool: a
    description, a use or (with ``layout``, training only) a relative position, in a frame,
    decorated; ``None`` if nothing singles it out."""
    kind = get_kind(obj.kind)
    others = _competitors(scene, visible)
    r = rng.random()
    if r < 0.15:
        usages = _usages_for(obj, others)
        if usages:
            core = G.choice(rng, G.USAGE_FRAMES[wording]).format(usage=G.choice(rng, usages))
            return G.decorate(core, rng, wording, deco)
    if r < 0.35 and layout is not None and wording == "train":
        rel = relative_descriptions(obj, scene, layout, width)
        if rel:
            the = G.choice(rng, rel)
            frame = G.choice(rng, [f for f in G.OBJECT_FRAMES[wording] if "{a}" not in f])
            core = frame.format(the=the, desc=the)
            return G.decorate(core, rng, wording, deco)
    descs = descriptions(obj, scene, visible=visible)
    if not descs:
        return None
    d = descs[int(rng.integers(len(descs)))]
    text = _synonym(d.text, kind, rng)
    plural = d.plural
    if not plural and rng.random() < 0.08:
        text, plural = G.pluralise(text), True
    frame = G.choice(rng, G.OBJECT_FRAMES[wording])
    core = frame.format(the=f"the {text}", a=_article(text, plural), desc=text)
    return G.decorate(core, rng, wording, deco)


def rich_part_prompt(
    obj: SceneObject,
    part: str,
    scene: Scene,
    rng: np.random.Generator,
    *,
    wording: G.Wording = "train",
    visible: Collection[int] | None = None,
    deco: G.Decoration = G.TRAIN_DECORATION,
) -> str | None:
    """One affordance-enriched prompt for ``part`` of ``obj`` in the rich grammar."""
    kind = get_kind(obj.kind)
    spec = kind.part(part)
    descs = descriptions(obj, scene, visible=visible)
    if not descs:
        return None
    frames: list[str] = []
    if spec.affordance is not None:
        frames += G.AFFORDANCE_FRAMES[wording][spec.affordance]
    if len(kind.parts) > 1:
        frames += G.PART_FRAMES[wording]
        if spec.affordance in _GRAB_AFFORDANCES:
            frames += G.GRAB_FRAMES[wording]
    if not frames:
        return None
    d = descs[int(rng.integers(len(descs)))]
    text = _synonym(d.text, kind, rng)
    core = _fill_part(G.choice(rng, frames), text, d.plural, spec.name)
    return G.decorate(core, rng, wording, deco)


def outside_catalogue_prompt(
    rng: np.random.Generator, *, wording: G.Wording = "train", templates: bool = False
) -> str:
    """A prompt for a thing outside the catalogue ("grab the laptop", "the handle of the
    kettle"), so absent from every scene: in the grammar's frames, decorated, or with
    ``templates`` in the base object templates, as the absent-object test prompts are."""
    noun = G.choice(rng, G.ABSENT_NOUNS[wording])
    plural = noun.endswith("s") and noun not in ("glasses",)
    if templates:
        return _fill_object(G.choice(rng, OBJECT_TEMPLATES), Description(noun, (), plural))
    if rng.random() < 0.75:
        core = G.choice(rng, G.OBJECT_FRAMES[wording]).format(
            the=f"the {noun}", a=_article(noun, plural), desc=noun
        )
    else:
        frames = G.PART_FRAMES[wording]
        core = _fill_part(G.choice(rng, frames), noun, plural, G.choice(rng, ("handle", "top")))
    return G.decorate(core, rng, wording)


def absent_prompt(
    scene: Scene, rng: np.random.Generator, *, wording: G.Wording = "train"
) -> str | None:
    """A rich-grammar prompt for something not in ``scene``: a thing outside the catalogue
    ("the laptop"), a catalogue kind that is absent, or a present kind in a colour no object
    has ("the green apple" beside a red one); ``None`` if none fits."""
    r = rng.random()
    if r < 0.4:
        return outside_catalogue_prompt(rng, wording=wording)
    kinds = list(KINDS)
    for _ in range(8):
        kind = KINDS[kinds[int(rng.integers(len(kinds)))]]
        colour = list(kind.colours)[int(rng.integers(len(kind.colours)))]
        descs = [
            d
            for d in _describe(kind, colour)
            if not any(_matches(KINDS[o.kind], o.colour, d.attrs) for o in scene.objects)
            and any(k == "name" for k, _ in d.attrs)
        ]
        if not descs:
            continue
        d = descs[int(rng.integers(len(descs)))]
        if rng.random() < 0.7 or len(kind.parts) < 2:
            core = G.choice(rng, G.OBJECT_FRAMES[wording]).format(
                the=f"the {d.text}", a=_a(d), desc=d.text
            )
        else:
            spec = kind.parts[int(rng.integers(len(kind.parts)))]
            core = _fill_part(G.choice(rng, G.PART_FRAMES[wording]), d.text, d.plural, spec.name)
        return G.decorate(core, rng, wording)
    return None


def sample_rich_training_prompt(
    scene: Scene,
    rng: np.random.Generator,
    p_negative: float = 0.3,
    *,
    view: View | None = None,
    min_pixels: int = 30,
) -> PromptSample:
    """:func:`sample_training_prompt` in the rich grammar's training pool: the same referents,
    reworded, relative positions from the view, and absent-object negatives."""
    if not 0.0 <= p_negative <= 1.0:
        raise ValueError(f"p_negative must be in [0, 1], got {p_negative}")
    seen, targets, part_px = _visible_sets(view, min_pixels)
    layout = layout_of(view) if view is not None else None
    width = view.labels.shape[1] if view is not None else 0
    if rng.random() >= p_negative:

        def attempt(obj: SceneObject, kind: str) -> PromptSample | None:
            if kind == "object":
                got = rich_object_prompt(obj, scene, rng, visible=seen, layout=layout, width=width)
                return None if got is None else PromptSample(got, "object", Referent(obj.id))
            for p in parts_to_try(obj, part_px, min_pixels, rng):
                got = rich_part_prompt(obj, p, scene, rng, visible=seen)
                if got is not None:
                    return PromptSample(got, "affordance", Referent(obj.id, p))
            return None

        positive = first_positive(scene, targets, rng, attempt)
        if positive is not None:
            return positive
    for _ in range(4):
        neg = absent_prompt(scene, rng)
        if neg is not None:
            return PromptSample(neg, "negative", None)
    raise ValueError("no positive prompt and no absent-object prompt for this scene")


def heldout_test_prompt_samples(
    scene: Scene, obj: SceneObject | int, rng: np.random.Generator, *, view: View | None = None
) -> tuple[PromptSample, PromptSample]:
    """:func:`test_prompt_samples` reworded with the grammar's held-out pool only: the same
    referent and part (the part is the generator's first draw in both), wordings and frames
    that training never sees."""
    o = scene.object(obj) if isinstance(obj, int) else obj
    seen, _, part_px = _visible_sets(view, 1)
    kind = get_kind(o.kind)
    parts = [p.name for p in kind.parts if p.affordance is not None] or list(kind.part_names)
    if part_px is not None:
        vis = [p for p in parts if part_px.get((o.id, p), 0) > 0]
        parts = vis or parts
    part = parts[int(rng.integers(len(parts)))]
    deco = G.TEST_DECORATION
    op = rich_object_prompt(o, scene, rng, wording="heldout", visible=seen, deco=deco)
    ap = rich_part_prompt(o, part, scene, rng, wording="heldout", visible=seen, deco=deco)
    if op is None or ap is None:
        raise ValueError(f"object {o.id} ({o.colour} {o.kind}) has no held-out wording here")
    return (
        PromptSample(op, "object", Referent(o.id)),
        PromptSample(ap, "affordance", Referent(o.id, part)),
    )


def absent_test_prompt(scene: Scene, rng: np.random.Generator) -> str:
    """An absent-object test prompt in the base templates (so every model has seen the frame):
    half a catalogue kind not in the scene, half a held-out thing outside the catalogue."""
    if rng.random() < 0.5:
        neg = negative_prompt(scene, rng)
        if neg is not None:
            return neg
    noun = G.choice(rng, G.ABSENT_NOUNS["heldout"])
    d = Description(noun, (("name", noun),), noun.endswith("s"))
    return _fill_object(OBJECT_TEMPLATES[int(rng.integers(len(OBJECT_TEMPLATES)))], d)


heldout_test_prompt_samples.__test__ = False  # type: ignore[attr-defined]
absent_test_prompt.__test__ = False  # type: ignore[attr-defined]
