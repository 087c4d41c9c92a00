"""What a free-form prompt refers to in a scene, by the world's own description grammar.

The harness needs the prompt's referent only to *judge* a run (was the grasped object the one
the person meant?); it never tells the robot where anything is. So the resolver is deliberately
conservative: it answers with one object only when the prompt's words single it out, says
``absent`` when the prompt names a catalogue kind the scene lacks, and ``unknown`` otherwise
(several matches, or no words it knows), and the verdict is then reported as undecided.

The grammar is the catalogue's: kind nouns and synonyms (and plurals), categories ("fruit"),
uses ("something to write with"), shape adjectives ("curved"), parts ("the stem of ..."),
colours, and relative position in the start view when image positions are given (left, right,
top, bottom, nearest / closest, biggest, smallest). Pure: strings and scene values in, a
:class:`Resolution` out.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final, Literal

from services.world.catalogue import KINDS, ObjectKind
from services.world.scene import Scene, SceneObject

__all__ = ["Resolution", "object_label", "resolve_referent"]

Status = Literal["resolved", "absent", "unknown"]

_USAGE_FILLER: Final = frozenset({"something", "a", "an", "the", "that", "you", "thing", "one"})
_RELATIVE: Final[Mapping[str, tuple[str, int]]] = {
    # word -> (image axis or size, sign: -1 picks the smallest value, +1 the largest)
    "left": ("u", -1),
    "leftmost": ("u", -1),
    "right": ("u", +1),
    "rightmost": ("u", +1),
    "top": ("v", -1),
    "far": ("v", -1),
    "farthest": ("v", -1),
    "furthest": ("v", -1),
    "bottom": ("v", +1),
    "near": ("v", +1),
    "nearest": ("v", +1),
    "closest": ("v", +1),
    "biggest": ("size", +1),
    "largest": ("size", +1),
    "bigger": ("size", +1),
    "larger": ("size", +1),
    "smallest": ("size", -1),
    "smaller": ("size", -1),
    "tiny": ("size", -1),
}


@dataclass(frozen=True)
class Resolution:
    """The referent of a prompt: ``object_id`` when ``status`` is ``resolved``; ``candidates``
    the objects still in question; ``reason`` says how it was decided, for reports."""

    status: Status
    object_id: int | None
    candidates: tuple[int, ...]
    reason: str


def object_label(obj: SceneObject) -> str:
    """How reports and the wire name an object: ``<kind>-<id>`` (``banana-2``)."""
    return f"{obj.kind}-{obj.id}"


def _words(text: str) -> str:
    return " " + " ".join(re.findall(r"[a-z0-9]+(?:-[a-z0-9]+)?", text.lower())) + " "


def _has(text: str, phrase: str) -> bool:
    p = " ".join(re.findall(r"[a-z0-9]+(?:-[a-z0-9]+)?", phrase.lower()))
    return bool(p) and f" {p} " in text


def _has_noun(text: str, noun: str) -> bool:
    """The noun, or its plural (apples, peppers, knives), as whole words."""
    forms = {noun, f"{noun}s", f"{noun}es"}
    if noun.endswith("fe"):
        forms.add(noun[:-2] + "ves")
    if noun.endswith("f"):
        forms.add(noun[:-1] + "ves")
    return any(_has(text, f) for f in forms)


_RELATION: Final = (" next to ", " near ", " beside ", " by ", " left of ", " right of ",
                    " behind ", " in front of ", " close to ", " on top of ", " under ",
                    " with the ", " from the ")  # fmt: skip


def _first_mention(kind: ObjectKind, text: str) -> int:
    """Where in ``text`` the kind is first named (a large number when it is not)."""
    hits = []
    for noun in (*kind.nouns, *kind.categories):
        for form in {noun, f"{noun}s", f"{noun}es"}:
            i = text.find(f" {form} ")
            if i >= 0:
                hits.append(i)
    return min(hits, default=1 << 30)


def _usage_hit(text: str, usage: str) -> bool:
    core = [w for w in re.findall(r"[a-z]+", usage.lower()) if w not in _USAGE_FILLER]
    return bool(core) and _has(text, " ".join(core))


def _head(kind: ObjectKind, text: str) -> int:
    """How strongly the prompt names this kind: 3 noun, 2 use, 1 category, 0 not at all."""
    if any(_has_noun(text, n) for n in kind.nouns):
        return 3
    if any(_usage_hit(text, u) for u in kind.usages):
        return 2
    if any(_has_noun(text, c) for c in kind.categories):
        return 1
    return 0


def _colour_words(text: str) -> set[str]:
    every = {c for k in KINDS.values() for c in k.colours}
    return {c for c in every if _has(text, c)}


def _narrow(cands: list[SceneObject], keep: list[SceneObject]) -> list[SceneObject]:
    """Apply a filter only when it leaves something: a word that fits no candidate was about
    something else ("the apple next to the red marker")."""
    return keep if keep else cands


def resolve_referent(
    scene: Scene,
    prompt: str,
    *,
    positions: Mapping[int, tuple[float, float]] | None = None,
    candidates: Sequence[int] | None = None,
) -> Resolution:
    """The object of ``scene`` that ``prompt`` refers to, if its words single one out.

    ``positions`` (object id -> image ``(u, v)`` in the start view) enables left/right/nearest;
    ``candidates`` limits the objects considered (default: all of the scene's).
    """
    text = _words(prompt)
    pool = [o for o in scene.objects if candidates is None or o.id in set(candidates)]
    heads = {o.id: _head(KINDS[o.kind], text) for o in pool}
    best = max(heads.values(), default=0)
    # how many things the prompt names: with one ("the red apple"), every attribute must fit;
    # with several ("the apple next to the red marker"), an attribute may be about another
    mentioned = sum(_head(k, text) >= 2 for k in KINDS.values()) + len(
        {c for k in KINDS.values() for c in k.categories if _has_noun(text, c)}
    )
    strict = mentioned <= 1
    colours = _colour_words(text)
    if best == 0:
        named = [k for k in KINDS.values() if _head(k, text) >= 2]
        if named:
            kinds = ", ".join(k.noun for k in named)
            have = ", ".join(f"{o.colour} {KINDS[o.kind].noun}" for o in pool) or "nothing"
            return Resolution(
                "absent", None, (), f"the prompt names {kinds}, which the scene lacks ({have})"
            )
        cands = [o for o in pool if any(_has_noun(text, p) for p in KINDS[o.kind].part_names)]
        how = "by part name"
        if not cands and colours:
            cands, how = [o for o in pool if o.colour in colours], "by colour"
            if not cands:
                what = ", ".join(sorted(colours))
                return Resolution("absent", None, (), f"nothing is {what} in this scene")
        if not cands:
            cands = [o for o in pool if any(_has(text, sh) for sh in KINDS[o.kind].shapes)]
            how = "by shape"
        if not cands:
            return Resolution(
                "unknown", None, tuple(o.id for o in pool),
                f"no word of {prompt.strip()!r} names an object of the world's vocabulary",
            )  # fmt: skip
    else:
        cands = [o for o in pool if heads[o.id] == best]
        how = ("by category", "by use", "by name")[best - 1]
        kinds = {o.kind for o in cands}
        if len(kinds) > 1 and any(r in text for r in _RELATION):
            # "the banana next to the blue marker": the first thing named is the referent, and
            # only the words before the second one describe it
            marks = sorted((_first_mention(KINDS[k], text), k) for k in kinds)
            rel = min(i for r in _RELATION if (i := text.find(r)) >= 0)
            if rel < marks[0][0]:  # "next to the marker, the banana": the last one named
                cands = [o for o in cands if o.kind == marks[-1][1]]
                text = text[text.find(" ", marks[-2][0] + 1) :]
            else:
                cands = [o for o in cands if o.kind == marks[0][1]]
                found = (i for r in _RELATION if (i := text.find(r, marks[0][0])) >= 0)
                text = text[: min(found, default=marks[1][0]) + 1]
            how += ", the thing the relation is about"
            colours = _colour_words(text)
            strict = True
    every_shape = {sh for k in KINDS.values() for sh in k.shapes}
    shapes = {sh for sh in every_shape if _has(text, sh)}
    for words, fits in (
        (colours, lambda o: o.colour in colours),
        (shapes, lambda o: bool(shapes & set(KINDS[o.kind].shapes))),
    ):
        if not words:
            continue
        keep = [o for o in cands if fits(o)]
        if not keep and strict:
            what = ", ".join(sorted(words))
            return Resolution(
                "absent", None, (), f"nothing the prompt can mean {how} is {what} in this scene"
            )
        cands = _narrow(cands, keep)
    if len(cands) > 1:
        rel = [w for w in text.split() if w in _RELATIVE]
        if rel:
            axis, sign = _RELATIVE[rel[0]]
            if axis == "size":
                cands = [max(cands, key=lambda o: sign * o.scale * KINDS[o.kind].nominal_length)]
                how += f", {rel[0]}"
            elif positions is not None and all(o.id in positions for o in cands):
                i = 0 if axis == "u" else 1
                cands = [max(cands, key=lambda o: sign * positions[o.id][i])]
                how += f", {rel[0]} in the start view"
    if len(cands) == 1:
        o = cands[0]
        return Resolution(
            "resolved", o.id, (o.id,), f"the {o.colour} {KINDS[o.kind].noun} (id {o.id}), {how}"
        )
    names = ", ".join(f"{o.colour} {KINDS[o.kind].noun} (id {o.id})" for o in cands)
    return Resolution(
        "unknown", None, tuple(o.id for o in cands), f"the prompt fits several objects: {names}"
    )
