"""Referring-expression prompts for the world's objects, of the paper's two kinds (§III-A).

*Object-oriented* prompts name an object explicitly ("the yellow banana", "a photo of a mug") or
implicitly by shape, colour, category or intended usage ("the round fruit", "something to write
with"). *Affordance-enriched* prompts describe what an object or one of its parts is for ("the
part of the mug you hold", "where the knife cuts", "grab the spoon by its handle"); combined ones
put an object-oriented description inside an affordance template ("the handle of the red
marker"). Templates are written over generic slots, so the UMD loader reuses them for the UMD
labels (grasp, cut, scoop, contain, pound, support, wrap-grasp) with its own tool names.

A prompt is only offered for an object when it is unambiguous in the scene: each description is a
set of attributes (name, colour, category, shape, usage) and must match exactly one object among
those that could be confused with it. Negative prompts describe something that matches no object,
so their mask is empty (CLIPSeg-style negatives, p = 0.2).
"""

from __future__ import annotations

import re
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

from services.world import grammar as G
from services.world.catalogue import AFFORDANCES, KINDS, ObjectKind, PartSpec, get_kind
from services.world.render import View
from services.world.scene import Scene, SceneObject

PromptKind = Literal["object", "affordance", "negative"]

# --------------------------------------------------------------------------------------------
# templates
#
# Object templates take {the} ("the yellow banana"), {a} ("a yellow banana") or {desc} (the bare
# noun phrase). Usage templates take {usage} ("something to write with"). Affordance and part
# templates take {obj} (a noun phrase without article), {part}, and agreement slots {s} ("cut{s}"
# -> "cuts" / "cut" for "scissors") and {its} ("its" / "their").

OBJECT_TEMPLATES: tuple[str, ...] = (
    "{the}",
    "{a}",
    "a photo of {a}",
    "a photo of {the}",
    "a picture of {a}",
    "a close-up photo of {the}",
    "there is {a} on the table",
    "{the} on the table",
    "pick up {the}",
    "grab {the}",
    "move to {the}",
    "go to {the}",
    "find {the}",
    "where is {the}?",
    "segment {the}",
    "look at {the}",
    "point at {the}",
    "the object that is {a}",
)

USAGE_TEMPLATES: tuple[str, ...] = (
    "{usage}",
    "pick up {usage}",
    "find {usage}",
    "I need {usage}",
    "give me {usage}",
)

AFFORDANCE_TEMPLATES: dict[str, list[str]] = {
    "grasp": [
        "the part of the {obj} you hold",
        "where to grip the {obj}",
        "the part of the {obj} to grasp",
        "where you hold the {obj}",
        "the graspable part of the {obj}",
        "hold the {obj} here",
        "the place to pick up the {obj}",
    ],
    "wrap-grasp": [
        "wrap your hand around the {obj}",
        "the part of the {obj} you wrap your fingers around",
        "where to close your hand around the {obj}",
        "hold the {obj} in your palm",
        "grasp the {obj} with the whole hand",
    ],
    "cut": [
        "where the {obj} cut{s}",
        "the sharp part of the {obj}",
        "the cutting edge of the {obj}",
        "the part of the {obj} that slice{s}",
        "the part of the {obj} you cut with",
    ],
    "scoop": [
        "the part of the {obj} that scoop{s}",
        "the part of the {obj} you scoop with",
        "where the {obj} hold{s} the soup",
        "the scooping end of the {obj}",
    ],
    "contain": [
        "the part of the {obj} that holds the drink",
        "where you pour into the {obj}",
        "the inside of the {obj}",
        "the part of the {obj} that contains liquid",
    ],
    "pound": [
        "the part of the {obj} you hit with",
        "the striking end of the {obj}",
        "the part of the {obj} that pound{s} nails",
        "where the {obj} hit{s}",
    ],
    "support": [
        "the flat part of the {obj} that lifts food",
        "the part of the {obj} that support{s} the food",
        "the part of the {obj} you slide under a pancake",
        "where the {obj} hold{s} things up",
    ],
    "shelter": [
        "the part of the {obj} that keeps the rain off",
        "the folded canopy of the {obj}",
        "the part of the {obj} that opens up",
        "the fabric of the {obj}",
    ],
}

#: Templates over a part's name, for any part (with or without an affordance).
PART_TEMPLATES: tuple[str, ...] = (
    "the {part} of the {obj}",
    "the {obj}'s {part}",
    "the {obj} {part}",
    "point to the {part} of the {obj}",
    "look at the {part} of the {obj}",
)

#: Templates for holding an object by a graspable part.
GRAB_TEMPLATES: tuple[str, ...] = (
    "grab the {obj} by {its} {part}",
    "hold the {obj} by {its} {part}",
    "pick up the {obj} by {its} {part}",
)
_GRAB_AFFORDANCES = ("grasp", "wrap-grasp")

TEMPLATE_KINDS: dict[str, tuple[str, ...]] = {
    "object": OBJECT_TEMPLATES + USAGE_TEMPLATES,
    "affordance": tuple(t for ts in AFFORDANCE_TEMPLATES.values() for t in ts)
    + PART_TEMPLATES
    + GRAB_TEMPLATES,
}


def all_templates() -> list[tuple[str, str]]:
    """Every distinct template as (kind, text), kind "object" or "affordance"."""
    out, seen = [], set()
    for kind, ts in TEMPLATE_KINDS.items():
        for t in ts:
            if t not in seen:
                seen.add(t)
                out.append((kind, t))
    return out


# --------------------------------------------------------------------------------------------
# descriptions and matching


@dataclass(frozen=True)
class Referent:
    """What a prompt refers to: an object, or one named part of it."""

    object_id: int
    part: str | None = None


class PromptSample(NamedTuple):
    prompt: str
    kind: PromptKind
    referent: Referent | None


@dataclass(frozen=True)
class Description:
    """A noun phrase for an object (no article) and the attributes it commits to."""

    text: str
    attrs: tuple[tuple[str, str], ...]
    plural: bool = False


def _matches(kind: ObjectKind, colour: str, attrs: Iterable[tuple[str, str]]) -> bool:
    for key, val in attrs:
        if key == "name" and val not in kind.nouns:
            return False
        if key == "colour" and val != colour:
            return False
        if key == "category" and val not in kind.categories:
            return False
        if key == "shape" and val not in kind.shapes:
            return False
        if key == "usage" and val not in kind.usages:
            return False
    return True


def _describe(kind: ObjectKind, colour: str) -> list[Description]:
    """Every description of a ``kind`` in ``colour``, most explicit first."""
    is_pl = kind.plural
    out: list[Description] = []
    for n in kind.nouns:
        out.append(Description(n, (("name", n),), is_pl))
        out.append(Description(f"{colour} {n}", (("colour", colour), ("name", n)), is_pl))
        for sh in kind.shapes[:2]:
            out.append(Description(f"{sh} {n}", (("shape", sh), ("name", n)), is_pl))
    for cat in kind.categories:
        out.append(Description(f"{colour} {cat}", (("colour", colour), ("category", cat))))
        for sh in kind.shapes:
            out.append(Description(f"{sh} {cat}", (("shape", sh), ("category", cat))))
            out.append(
                Description(
                    f"{sh} {colour} {cat}",
                    (("shape", sh), ("colour", colour), ("category", cat)),
                )
            )
        out.append(Description(cat, (("category", cat),)))
    for sh in kind.shapes:
        out.append(Description(f"{sh} object", (("shape", sh),)))
    out.append(Description(f"{colour} object", (("colour", colour),)))
    out.append(Description(f"{colour} thing", (("colour", colour),)))
    return out


def _competitors(scene: Scene, visible: Collection[int] | None) -> list[SceneObject]:
    if visible is None:
        return list(scene.objects)
    return [o for o in scene.objects if o.id in visible]


def _unambiguous(
    obj: SceneObject, descs: Iterable[Description], others: Sequence[SceneObject]
) -> list[Description]:
    out = []
    for d in descs:
        hits = [o for o in others if _matches(KINDS[o.kind], o.colour, d.attrs)]
        if [o.id for o in hits] == [obj.id]:
            out.append(d)
    return out


def descriptions(
    obj: SceneObject, scene: Scene | None = None, *, visible: Collection[int] | None = None
) -> list[Description]:
    """The descriptions of ``obj`` that single it out in ``scene`` (all of them without a scene).

    ``visible`` limits the competitors to those object ids (what the camera can see).
    """
    descs = _describe(get_kind(obj.kind), obj.colour)
    if scene is None:
        return descs
    others = _competitors(scene, visible)
    if obj not in others:
        others = [*others, obj]
    return _unambiguous(obj, descs, others)


# --------------------------------------------------------------------------------------------
# rendering templates

_VOWEL = re.compile(r"\ba ([aeiou])", re.IGNORECASE)


def _a(desc: Description) -> str:
    if desc.plural:
        return f"a pair of {desc.text}" if desc.text.endswith(("scissors", "shears")) else desc.text
    return _VOWEL.sub(r"an \1", f"a {desc.text}")


def _fill_object(template: str, desc: Description) -> str:
    return template.format(the=f"the {desc.text}", a=_a(desc), desc=desc.text)


def _fill_part(template: str, obj_text: str, plural: bool, part: str) -> str:
    return template.format(
        obj=obj_text, part=part, s="" if plural else "s", its="their" if plural else "its"
    )


def _templates_for_part(spec: PartSpec, whole: bool = False) -> list[str]:
    """Templates for a part; ``whole`` when the part is the entire object (a tennis ball's
    "ball"), where naming the part ("the ball of the tennis ball") would be nonsense."""
    if whole:
        return list(AFFORDANCE_TEMPLATES[spec.affordance]) if spec.affordance else []
    ts = list(PART_TEMPLATES)
    if spec.affordance is not None:
        ts = AFFORDANCE_TEMPLATES[spec.affordance] + ts
        if spec.affordance in _GRAB_AFFORDANCES:
            ts += GRAB_TEMPLATES
    return ts


def _dedupe(items: Iterable[str]) -> list[str]:
    return list(dict.fromkeys(items))


# --------------------------------------------------------------------------------------------
# public API


def object_prompts(
    obj: SceneObject, scene: Scene, *, visible: Collection[int] | None = None
) -> list[str]:
    """All object-oriented prompts that refer to ``obj`` and nothing else in ``scene``."""
    descs = descriptions(obj, scene, visible=visible)
    out = [_fill_object(t, d) for d in descs for t in OBJECT_TEMPLATES]
    kind = get_kind(obj.kind)
    others = _competitors(scene, visible)
    for usage in kind.usages:
        hits = [o for o in others if usage in KINDS[o.kind].usages and o.id != obj.id]
        if not hits:
            out += [t.format(usage=usage) for t in USAGE_TEMPLATES]
    return _dedupe(out)


def affordance_prompts(
    obj: SceneObject,
    part: str,
    scene: Scene | None = None,
    *,
    visible: Collection[int] | None = None,
) -> list[str]:
    """Affordance-enriched prompts for ``part`` of ``obj`` (combined with every object
    description that is unambiguous in ``scene``; with no scene, the name-based ones)."""
    kind = get_kind(obj.kind)
    spec = kind.part(part)
    if scene is None:
        descs = [d for d in _describe(kind, obj.colour) if d.attrs[-1][0] == "name"][:2]
    else:
        descs = descriptions(obj, scene, visible=visible)
    part_word = spec.name
    out = [
        _fill_part(t, d.text, d.plural, part_word)
        for d in descs
        for t in _templates_for_part(spec, whole=len(kind.parts) == 1)
    ]
    return _dedupe(out)


def prompt_for_target(kind: str, colour: str | None = None) -> str:
    """The simulator's default prompt for a target: "the yellow banana", "the red pepper".

    ``colour`` defaults to the kind's first colour.
    """
    k = get_kind(kind)
    colour = colour or k.default_colour
    k.rgb(colour)
    return f"the {colour} {k.noun}"


def affordance_prompt_for(
    tool_name: str,
    affordance: str,
    rng: np.random.Generator,
    *,
    part: str | None = None,
    plural: bool | None = None,
) -> str:
    """One affordance-enriched prompt for a tool called ``tool_name`` (any noun, e.g. a UMD
    category such as "turner" or "shears") and one of :data:`AFFORDANCES`.

    With ``part`` (its name, e.g. "handle") the part-name templates join the pool.
    """
    if affordance not in AFFORDANCE_TEMPLATES:
        raise KeyError(f"unknown affordance {affordance!r}; valid: {', '.join(AFFORDANCES)}")
    if plural is None:
        plural = tool_name.endswith(("scissors", "shears", "tongs", "pliers"))
    pool = list(AFFORDANCE_TEMPLATES[affordance])
    if part is not None:
        pool += list(PART_TEMPLATES)
        if affordance in _GRAB_AFFORDANCES:
            pool += list(GRAB_TEMPLATES)
    t = pool[int(rng.integers(len(pool)))]
    return _fill_part(t, tool_name, plural, part or "part")


def object_prompt_for(name: str, rng: np.random.Generator, colour: str | None = None) -> str:
    """One object-oriented prompt for any noun (a UMD tool category, a PhraseCut phrase)."""
    text = f"{colour} {name}" if colour else name
    plural = name.endswith(("scissors", "shears"))
    d = Description(text, (("name", name),), plural)
    return _fill_object(OBJECT_TEMPLATES[int(rng.integers(len(OBJECT_TEMPLATES)))], d)


def mask_for(view: View, referent: Referent | None) -> np.ndarray:
    """The ground-truth mask of a referent: the object's or the part's visible pixels (empty for
    ``None``, the referent of a negative prompt)."""
    h, w = view.labels.shape
    if referent is None:
        return np.zeros((h, w), bool)
    if referent.part is None:
        m = view.object_masks.get(referent.object_id)
    else:
        m = view.part_masks.get((referent.object_id, referent.part))
    return np.zeros((h, w), bool) if m is None else m


def _visible_sets(
    view: View | None, min_pixels: int
) -> tuple[set[int] | None, set[int] | None, dict[tuple[int, str], int] | None]:
    if view is None:
        return None, None, None
    counts = view.visible_pixels()
    seen = {oid for oid, n in counts.items() if n > 0}
    targets = {oid for oid, n in counts.items() if n >= min_pixels}
    return seen, targets, view.part_pixels()


def negative_prompt(scene: Scene, rng: np.random.Generator) -> str | None:
    """A prompt that refers to nothing in ``scene`` (a kind that is absent), or ``None``."""
    present = scene.kinds()
    absent = [k for k in KINDS if k not in present]
    if not absent:
        return None
    for _ in range(8):
        kind = KINDS[absent[int(rng.integers(len(absent)))]]
        colour = list(kind.colours)[int(rng.integers(len(kind.colours)))]
        descs = [
            d
            for d in _describe(kind, colour)
            if not any(_matches(KINDS[o.kind], o.colour, d.attrs) for o in scene.objects)
        ]
        if not descs:
            continue
        d = descs[int(rng.integers(len(descs)))]
        if rng.random() < 0.5:
            t = OBJECT_TEMPLATES[int(rng.integers(len(OBJECT_TEMPLATES)))]
            return _fill_object(t, d)
        spec = kind.parts[int(rng.integers(len(kind.parts)))]
        ts = _templates_for_part(spec, whole=len(kind.parts) == 1)
        if not ts:
            continue
        return _fill_part(ts[int(rng.integers(len(ts)))], d.text, d.plural, spec.name)
    return None


def sample_training_prompt(
    scene: Scene,
    rng: np.random.Generator,
    p_negative: float = 0.2,
    *,
    view: View | None = None,
    min_pixels: int = 30,
) -> PromptSample:
    """One training prompt: object-oriented or affordance-enriched for a random object (or part)
    with probability 1 - ``p_negative`` (half each), else a negative with no referent.

    With ``view``, positives refer only to objects/parts with at least ``min_pixels`` visible
    pixels, and ambiguity is judged among the objects the camera sees.
    """
    if not 0.0 <= p_negative <= 1.0:
        raise ValueError(f"p_negative must be in [0, 1], got {p_negative}")
    seen, targets, part_px = _visible_sets(view, min_pixels)
    if rng.random() >= p_negative:
        cands = [o for o in scene.objects if targets is None or o.id in targets]
        order = rng.permutation(len(cands)) if cands else []
        want_aff = rng.random() < 0.5
        for i in order:
            obj = cands[int(i)]
            for kind in ("affordance", "object") if want_aff else ("object", "affordance"):
                got = _positive(obj, scene, kind, rng, seen, part_px, min_pixels)
                if got is not None:
                    return got
    neg = negative_prompt(scene, rng)
    if neg is not None:
        return PromptSample(neg, "negative", None)
    raise ValueError("this scene has every kind in it: no negative prompt, and no positive one")


def _positive(
    obj: SceneObject,
    scene: Scene,
    kind: str,
    rng: np.random.Generator,
    seen: set[int] | None,
    part_px: dict[tuple[int, str], int] | None,
    min_pixels: int,
) -> PromptSample | None:
    if kind == "object":
        ps = object_prompts(obj, scene, visible=seen)
        if not ps:
            return None
        return PromptSample(ps[int(rng.integers(len(ps)))], "object", Referent(obj.id))
    parts = list(get_kind(obj.kind).part_names)
    if part_px is not None:
        parts = [p for p in parts if part_px.get((obj.id, p), 0) >= max(1, min_pixels // 3)]
    rng.shuffle(parts)
    for p in parts:
        ps = affordance_prompts(obj, p, scene, visible=seen)
        if ps:
            return PromptSample(ps[int(rng.integers(len(ps)))], "affordance", Referent(obj.id, p))
    return None


def test_prompt_samples(
    scene: Scene, obj: SceneObject | int, rng: np.random.Generator, *, view: View | None = None
) -> tuple[PromptSample, PromptSample]:
    """The paper's test protocol for one referent: one object-oriented prompt (the whole object)
    and one affordance-enriched prompt (a random part of it that has an affordance)."""
    o = scene.object(obj) if isinstance(obj, int) else obj
    seen, _, part_px = _visible_sets(view, 1)
    ops = object_prompts(o, scene, visible=seen)
    if not ops:
        raise ValueError(
            f"object {o.id} ({o.colour} {o.kind}) cannot be told apart from another object in "
            "this scene by any object-oriented description"
        )
    kind = get_kind(o.kind)
    parts = [p.name for p in kind.parts if p.affordance is not None] or list(kind.part_names)
    if part_px is not None:
        vis = [p for p in parts if part_px.get((o.id, p), 0) > 0]
        parts = vis or parts
    part = parts[int(rng.integers(len(parts)))]
    aps = affordance_prompts(o, part, scene, visible=seen)
    obj_s = PromptSample(ops[int(rng.integers(len(ops)))], "object", Referent(o.id))
    aff_s = PromptSample(aps[int(rng.integers(len(aps)))], "affordance", Referent(o.id, part))
    return obj_s, aff_s


def test_prompts(
    scene: Scene, obj: SceneObject | int, rng: np.random.Generator, *, view: View | None = None
) -> tuple[str, str]:
    """(object-oriented prompt, affordance-enriched prompt) for one object; see
    :func:`test_prompt_samples` for their referents."""
    a, b = test_prompt_samples(scene, obj, rng, view=view)
    return a.prompt, b.prompt


test_prompts.__test__ = False  # type: ignore[attr-defined]  # not a pytest test
test_prompt_samples.__test__ = False  # type: ignore[attr-defined]


# --------------------------------------------------------------------------------------------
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


def absent_prompt(
    scene: Scene, rng: np.random.Generator, *, wording: G.Wording = "train"
) -> str | None:
    """A rich-grammar prompt for something not in ``scene``: a thing outside the catalogue
    ("the laptop"), a catalogue kind that is absent, or a present kind in a colour no object
    has ("the green apple" beside a red one); ``None`` if none fits."""
    r = rng.random()
    if r < 0.4:
        noun = G.choice(rng, G.ABSENT_NOUNS[wording])
        plural = noun.endswith("s") and noun not in ("glasses",)
        if rng.random() < 0.75:
            core = G.choice(rng, G.OBJECT_FRAMES[wording]).format(
                the=f"the {noun}", a=_article(noun, plural), desc=noun
            )
        else:
            frames = G.PART_FRAMES[wording]
            core = _fill_part(G.choice(rng, frames), noun, plural, G.choice(rng, ("handle", "top")))
        return G.decorate(core, rng, wording)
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
        cands = [o for o in scene.objects if targets is None or o.id in targets]
        order = rng.permutation(len(cands)) if cands else []
        want_aff = rng.random() < 0.5
        for i in order:
            obj = cands[int(i)]
            for kind in ("affordance", "object") if want_aff else ("object", "affordance"):
                if kind == "object":
                    got = rich_object_prompt(
                        obj, scene, rng, visible=seen, layout=layout, width=width
                    )
                    if got is not None:
                        return PromptSample(got, "object", Referent(obj.id))
                    continue
                parts = list(get_kind(obj.kind).part_names)
                if part_px is not None:
                    parts = [
                        p for p in parts if part_px.get((obj.id, p), 0) >= max(1, min_pixels // 3)
                    ]
                rng.shuffle(parts)
                for p in parts:
                    got = rich_part_prompt(obj, p, scene, rng, visible=seen)
                    if got is not None:
                        return PromptSample(got, "affordance", Referent(obj.id, p))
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
    deco = G.Decoration(p_prefix=0.4, p_suffix=0.2, p_typo=0.0, p_punct=0.5)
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
