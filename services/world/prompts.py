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
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np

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
    text = template.format(
        obj=obj_text, part=part, s="" if plural else "s", its="their" if plural else "its"
    )
    if plural and obj_text.endswith("s"):  # "the scissors' handles", not "scissors's"
        text = text.replace(f"{obj_text}'s ", f"{obj_text}' ")
    return text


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


def hard_negative_pairs(scene: Scene) -> list[tuple[str, str]]:
    """(kind, colour) pairs that no object of ``scene`` is, but that look like one that is: an
    absent kind in a colour some object has ("the yellow lemon" beside a yellow pepper), or a
    present kind in a colour none of its objects has ("the green banana" beside a yellow one).

    Why: the model's commonest mistake is a confident mask on an object that shares the
    prompt's colour or kind; a uniformly drawn absent kind rarely asks that question.
    """
    present = scene.kinds()
    colours = {o.colour for o in scene.objects}
    out = []
    for name, kind in KINDS.items():
        have = {o.colour for o in scene.objects if o.kind == name}
        for colour in kind.colours:
            if name in present:
                if colour not in have:
                    out.append((name, colour))
            elif colour in colours:
                out.append((name, colour))
    return out


def negative_prompt(scene: Scene, rng: np.random.Generator, *, hard: bool = False) -> str | None:
    """A prompt that refers to nothing in ``scene`` (a kind that is absent), or ``None``.

    ``hard``: the kind and colour come from :func:`hard_negative_pairs` and the description
    names both (falling back to an absent kind when the scene has no such pair).
    """
    present = scene.kinds()
    absent = [k for k in KINDS if k not in present]
    pairs = hard_negative_pairs(scene) if hard else []
    if not absent and not pairs:
        return None
    for _ in range(8):
        if pairs:
            name, colour = pairs[int(rng.integers(len(pairs)))]
            kind = KINDS[name]
        else:
            kind = KINDS[absent[int(rng.integers(len(absent)))]]
            colour = list(kind.colours)[int(rng.integers(len(kind.colours)))]
        descs = [
            d
            for d in _describe(kind, colour)
            if not any(_matches(KINDS[o.kind], o.colour, d.attrs) for o in scene.objects)
            and (not pairs or {"name", "colour"} <= {key for key, _ in d.attrs})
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
    return negative_prompt(scene, rng) if pairs else None


def sample_training_prompt(
    scene: Scene,
    rng: np.random.Generator,
    p_negative: float = 0.2,
    *,
    view: View | None = None,
    min_pixels: int = 30,
    p_hard: float = 0.0,
) -> PromptSample:
    """One training prompt: object-oriented or affordance-enriched for a random object (or part)
    with probability 1 - ``p_negative`` (half each), else a negative with no referent; with
    probability ``p_hard`` that negative is a hard one (:func:`hard_negative_pairs`).

    With ``view``, positives refer only to objects/parts with at least ``min_pixels`` visible
    pixels, and ambiguity is judged among the objects the camera sees.
    """
    if not 0.0 <= p_negative <= 1.0:
        raise ValueError(f"p_negative must be in [0, 1], got {p_negative}")
    if not 0.0 <= p_hard <= 1.0:
        raise ValueError(f"p_hard must be in [0, 1], got {p_hard}")
    seen, targets, part_px = _visible_sets(view, min_pixels)
    if rng.random() >= p_negative:
        got = first_positive(
            scene,
            targets,
            rng,
            lambda obj, kind: _positive(obj, scene, kind, rng, seen, part_px, min_pixels),
        )
        if got is not None:
            return got
    # no draw when p_hard is 0, so the recipes before p_hard replay exactly
    hard = p_hard > 0 and bool(rng.random() < p_hard)
    neg = negative_prompt(scene, rng, hard=hard)
    if neg is not None:
        return PromptSample(neg, "negative", None)
    raise ValueError("this scene has every kind in it: no negative prompt, and no positive one")


def first_positive(
    scene: Scene,
    targets: Collection[int] | None,
    rng: np.random.Generator,
    attempt: Callable[[SceneObject, str], PromptSample | None],
) -> PromptSample | None:
    """The first prompt ``attempt(obj, kind)`` gives over the candidate objects in random order,
    trying "object" and "affordance" in an order drawn once (half each); None if none gives one.
    Both grammars' training samplers draw their positives through this."""
    cands = [o for o in scene.objects if targets is None or o.id in targets]
    order = rng.permutation(len(cands)) if cands else []
    want_aff = rng.random() < 0.5
    for i in order:
        obj = cands[int(i)]
        for kind in ("affordance", "object") if want_aff else ("object", "affordance"):
            got = attempt(obj, kind)
            if got is not None:
                return got
    return None


def parts_to_try(
    obj: SceneObject,
    part_px: dict[tuple[int, str], int] | None,
    min_pixels: int,
    rng: np.random.Generator,
) -> list[str]:
    """``obj``'s parts with at least a third of ``min_pixels`` in view (all without a view), in
    random order."""
    parts = list(get_kind(obj.kind).part_names)
    if part_px is not None:
        parts = [p for p in parts if part_px.get((obj.id, p), 0) >= max(1, min_pixels // 3)]
    rng.shuffle(parts)
    return parts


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
    for p in parts_to_try(obj, part_px, min_pixels, rng):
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
