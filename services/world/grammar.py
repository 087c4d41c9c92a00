"""A richer prompt grammar: how people actually type a request, with a held-out split.

The base templates of :mod:`.prompts` are one clean wording per idea. People write "pls grab
the mug", "CAN YOU FIND THE BANAN", "the knife, pick it up", "something to cut with" or "the
apple left of the mug". This module adds, on top of the base grammar's unambiguous
descriptions:

- **frames**: commands, questions and requests, several word orders ("the mug, grab it");
- **decoration**: politeness ("please", "could you"), filler ("um", "okay so"), casing,
  trailing punctuation, one typo in a long word, a plural head noun ("the bananas");
- **vocabulary**: more synonyms per kind ("coffee cup", "mallet") and uses ("the thing you cut
  with"), each bound to the kinds it fits so a use is offered only when it singles one out;
- **relative position**, where the view can resolve it: left/right, leftmost/rightmost,
  biggest/smallest, left/right of or next to a landmark object;
- **absent objects**: things that are not in the catalogue at all ("the laptop").

Every frame, decoration and out-of-catalogue noun lives in exactly one of two pools: ``train``
(what :func:`services.world.prompts.sample_training_prompt` draws from) and ``heldout`` (only
what the evaluation draws from). Each held-out entry carries a literal phrase that no training
entry contains, so a test can check that the training sampler never writes one.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

Wording = Literal["train", "heldout"]
WORDINGS: tuple[str, ...] = ("train", "heldout")

# --------------------------------------------------------------------------------------------
# frames ({the}: "the mug", {a}: "a mug", {desc}: "mug")

OBJECT_FRAMES: dict[str, tuple[str, ...]] = {
    "train": (
        "{the}",
        "{desc}",
        "pick up {the}",
        "grab {the}",
        "get {the}",
        "take {the}",
        "reach for {the}",
        "select {the}",
        "highlight {the}",
        "find {the}",
        "where is {the}",
        "go to {the}",
        "move to {the}",
        "segment {the}",
        "point at {the}",
        "I want {the}",
        "I need {the}",
        "give me {the}",
        "pick {the} up",
        "grab {a}",
        "{the} please",
        "{the}, pick it up",
        "{the} - grab it",
        "{the}: where is it",
        "{the} on the table",
        "the object that is {a}",
        "a photo of {the}",
        "there is {a} on the table",
    ),
    "heldout": (
        "hand me {the}",
        "bring me {the}",
        "show me {the}",
        "I'm looking for {the}",
        "can I have {the}",
        "fetch {the} for me",
        "locate {the}",
        "{the} is what I am after",
        "which one is {the}",
        "go and collect {the}",
    ),
}

USAGE_FRAMES: dict[str, tuple[str, ...]] = {
    "train": (
        "{usage}",
        "pick up {usage}",
        "find {usage}",
        "I need {usage}",
        "give me {usage}",
        "grab {usage}",
        "get me {usage}",
    ),
    "heldout": (
        "hand me {usage}",
        "I'm looking for {usage}",
        "bring me {usage}",
    ),
}

#: Affordance frames by affordance ({obj}: noun phrase without article, {s}/{its}: agreement).
AFFORDANCE_FRAMES: dict[str, dict[str, tuple[str, ...]]] = {
    "train": {
        "grasp": (
            "the part of the {obj} you hold",
            "where to grip the {obj}",
            "where you hold the {obj}",
            "the graspable part of the {obj}",
            "hold the {obj} here",
            "the place to pick up the {obj}",
            "where do I hold the {obj}",
            "the grip of the {obj}",
        ),
        "wrap-grasp": (
            "wrap your hand around the {obj}",
            "where to close your hand around the {obj}",
            "hold the {obj} in your palm",
            "grasp the {obj} with the whole hand",
            "the part of the {obj} you wrap your fingers around",
        ),
        "cut": (
            "where the {obj} cut{s}",
            "the sharp part of the {obj}",
            "the cutting edge of the {obj}",
            "the part of the {obj} that slice{s}",
            "the part of the {obj} you cut with",
        ),
        "scoop": (
            "the part of the {obj} that scoop{s}",
            "the part of the {obj} you scoop with",
            "where the {obj} hold{s} the soup",
            "the scooping end of the {obj}",
        ),
        "contain": (
            "the part of the {obj} that holds the drink",
            "where you pour into the {obj}",
            "the inside of the {obj}",
            "the part of the {obj} that contains liquid",
        ),
        "pound": (
            "the part of the {obj} you hit with",
            "the striking end of the {obj}",
            "the part of the {obj} that pound{s} nails",
            "where the {obj} hit{s}",
        ),
        "support": (
            "the flat part of the {obj} that lifts food",
            "the part of the {obj} that support{s} the food",
            "the part of the {obj} you slide under a pancake",
            "where the {obj} hold{s} things up",
        ),
        "shelter": (
            "the part of the {obj} that keeps the rain off",
            "the folded canopy of the {obj}",
            "the part of the {obj} that opens up",
            "the fabric of the {obj}",
        ),
    },
    "heldout": {
        "grasp": ("the spot where a hand goes on the {obj}", "which bit of the {obj} do I grab"),
        "wrap-grasp": ("the part of the {obj} a whole hand closes on",),
        "cut": ("the edge on the {obj} that does the cutting",),
        "scoop": ("the end of the {obj} that ladles",),
        "contain": ("the hollow of the {obj} where coffee goes",),
        "pound": ("the heavy end of the {obj} that bangs",),
        "support": ("the wide end of the {obj} for flipping",),
        "shelter": ("the top of the {obj} that stays over your head",),
    },
}

PART_FRAMES: dict[str, tuple[str, ...]] = {
    "train": (
        "the {part} of the {obj}",
        "the {obj}'s {part}",
        "the {obj} {part}",
        "point to the {part} of the {obj}",
        "look at the {part} of the {obj}",
        "find the {part} of the {obj}",
        "{part} of the {obj}",
    ),
    "heldout": (
        "the {obj}, specifically {its} {part}",
        "just the {part} on the {obj}",
    ),
}

#: Holding an object by a graspable part (grasp and wrap-grasp parts only).
GRAB_FRAMES: dict[str, tuple[str, ...]] = {
    "train": (
        "grab the {obj} by {its} {part}",
        "hold the {obj} by {its} {part}",
        "pick up the {obj} by {its} {part}",
    ),
    "heldout": ("lift the {obj} using {its} {part}",),
}

#: Relative noun phrases ({d}: a description that fits several objects, {l}: a landmark's).
#: They become the {the}/{desc} of an object frame. Training only: the held-out split scores
#: the protocol's plain referents.
RELATIVE_FRAMES: tuple[str, ...] = (
    "the {d} on the left",
    "the left {d}",
    "the leftmost {d}",
    "the {d} on the right",
    "the right {d}",
    "the rightmost {d}",
    "the biggest {d}",
    "the largest {d}",
    "the smallest {d}",
    "the {d} left of the {l}",
    "the {d} to the left of the {l}",
    "the {d} right of the {l}",
    "the {d} to the right of the {l}",
    "the {d} next to the {l}",
    "the {d} nearest the {l}",
    "the {d} closest to the {l}",
)

# --------------------------------------------------------------------------------------------
# decoration

PREFIXES: dict[str, tuple[str, ...]] = {
    "train": (
        "please",
        "could you",
        "can you",
        "kindly",
        "um",
        "uh",
        "ok",
        "okay so",
        "hey robot,",
        "alright,",
        "now",
        "robot,",
        "pls",
    ),
    "heldout": ("would you be so kind as to", "hmm let me see,", "listen robot,", "well then,"),
}

SUFFIXES: dict[str, tuple[str, ...]] = {
    "train": ("please", "thanks", "thank you", "now", "for me"),
    "heldout": ("cheers mate", "if you would be so kind", "much obliged"),
}

PUNCTUATION: tuple[str, ...] = ("", "", ".", "!", "?", "...")

# --------------------------------------------------------------------------------------------
# vocabulary (training and test alike: a word never seen in training cannot be learnt)

EXTRA_NOUNS: dict[str, tuple[str, ...]] = {
    "apple": (),
    "pepper": ("capsicum",),
    "lemon": (),
    "carrot": (),
    "banana": (),
    "tennis_ball": ("tennisball",),
    "umbrella": ("brolly",),
    "marker": ("felt-tip pen", "sharpie"),
    "knife": ("kitchen knife",),
    "mug": ("coffee mug", "coffee cup", "teacup"),
    "spoon": ("teaspoon", "soup spoon"),
    "hammer": ("mallet",),
    "scissors": ("pair of scissors",),
    "spatula": ("flipper", "fish slice"),
}

#: Extra uses, each with the kinds it fits ("the thing you cut with" fits knife and scissors).
EXTRA_USAGES: dict[str, tuple[str, ...]] = {
    "the thing you cut with": ("knife", "scissors"),
    "something sharp": ("knife", "scissors"),
    "the thing you write with": ("marker",),
    "something to draw on paper with": ("marker",),
    "the thing you drink from": ("mug",),
    "something for my tea": ("mug",),
    "the thing you eat soup with": ("spoon",),
    "something to stir my coffee": ("spoon",),
    "the thing you hit nails with": ("hammer",),
    "a tool for nails": ("hammer",),
    "something to flip a pancake": ("spatula",),
    "the thing you open when it rains": ("umbrella",),
    "something to play with": ("tennis_ball",),
    "something sour": ("lemon",),
    "a fruit": ("apple", "banana", "lemon"),
    "a vegetable": ("carrot", "pepper"),
    "something to eat": ("apple", "banana", "lemon", "carrot", "pepper"),
    "something I can eat": ("apple", "banana", "lemon", "carrot", "pepper"),
    "a piece of fruit": ("apple", "banana", "lemon"),
    "a kitchen tool": ("knife", "spoon", "spatula", "mug"),
}

#: Things that are never on the table: absent-object prompts ("the laptop").
ABSENT_NOUNS: dict[str, tuple[str, ...]] = {
    "train": (
        "laptop",
        "phone",
        "keys",
        "bottle",
        "book",
        "remote control",
        "wallet",
        "glasses",
        "plate",
        "fork",
        "screwdriver",
        "toothbrush",
        "candle",
        "sock",
        "cucumber",
    ),
    "heldout": ("stapler", "tomato", "wrench", "headphones", "teapot", "pear"),
}

# --------------------------------------------------------------------------------------------
# helpers


def check_wording(wording: str) -> Wording:
    if wording not in WORDINGS:
        raise ValueError(f"wording must be one of {WORDINGS}, got {wording!r}")
    return wording  # type: ignore[return-value]


def choice(rng: np.random.Generator, options: Sequence[str]) -> str:
    if not options:
        raise ValueError("nothing to choose from")
    return options[int(rng.integers(len(options)))]


_IRREGULAR = {"knife": "knives", "scissors": "scissors", "shears": "shears", "glasses": "glasses"}


def pluralise(noun_phrase: str) -> str:
    """The phrase with its last word in the plural ("red apple" -> "red apples")."""
    head, _, last = noun_phrase.rpartition(" ")
    if last in _IRREGULAR:
        plural = _IRREGULAR[last]
    elif last.endswith(("s", "x", "ch", "sh")):
        plural = last if last.endswith("s") else last + "es"
    elif last.endswith("y") and len(last) > 1 and last[-2] not in "aeiou":
        plural = last[:-1] + "ies"
    else:
        plural = last + "s"
    return f"{head} {plural}" if head else plural


#: Words a typo must never touch: flipping swaps left/right, so they must stay spelt.
_PROTECTED = {"left", "right", "leftmost", "rightmost"}
_KEYBOARD = "qwertyuiopasdfghjklzxcvbnm"


def typo(text: str, rng: np.random.Generator) -> str:
    """One typo (drop, double, swap or replace a letter) in one word of >= 4 letters."""
    words = text.split(" ")
    idx = [
        i
        for i, w in enumerate(words)
        if len(w) >= 4 and w.isalpha() and w.lower() not in _PROTECTED
    ]
    if not idx:
        return text
    i = idx[int(rng.integers(len(idx)))]
    w = words[i]
    j = int(rng.integers(1, len(w) - 1))
    op = int(rng.integers(4))
    if op == 0:
        w = w[:j] + w[j + 1 :]
    elif op == 1:
        w = w[:j] + w[j] + w[j:]
    elif op == 2:
        w = w[: j - 1] + w[j] + w[j - 1] + w[j + 1 :]
    else:
        w = w[:j] + _KEYBOARD[int(rng.integers(len(_KEYBOARD)))] + w[j + 1 :]
    words[i] = w
    return " ".join(words)


def recase(text: str, rng: np.random.Generator) -> str:
    r = rng.random()
    if r < 0.55:
        return text
    if r < 0.8:
        return text[:1].upper() + text[1:]
    if r < 0.9:
        return text.lower()
    if r < 0.95:
        return text.upper()
    return text.title()


@dataclass(frozen=True)
class Decoration:
    """How often each surface variation is applied (the defaults are training's)."""

    p_prefix: float = 0.3
    p_suffix: float = 0.15
    p_typo: float = 0.15
    p_punct: float = 0.5


TRAIN_DECORATION = Decoration()
TEST_DECORATION = Decoration(p_prefix=0.4, p_suffix=0.2, p_typo=0.0, p_punct=0.5)
"""The held-out test protocol's decoration: more politeness, no typos (wording is tested)."""


def decorate(
    core: str, rng: np.random.Generator, wording: Wording, deco: Decoration = TRAIN_DECORATION
) -> str:
    """``core`` with politeness/filler, casing, punctuation and maybe a typo, from ``wording``."""
    text = core
    if rng.random() < deco.p_typo:
        text = typo(text, rng)
    if rng.random() < deco.p_prefix:
        text = f"{choice(rng, PREFIXES[wording])} {text}"
    if rng.random() < deco.p_suffix:
        text = f"{text} {choice(rng, SUFFIXES[wording])}"
    text = recase(text, rng)
    if rng.random() < deco.p_punct:
        text = text.rstrip("?.!") + choice(rng, PUNCTUATION)
    return re.sub(r"\s+", " ", text).strip()


def frame_literals(frame: str) -> list[str]:
    """The fixed words of a frame, slot by slot ("hand me {the}" -> ["hand me"])."""
    parts = re.split(r"\{[a-z]+\}", frame)
    return [p.strip(" ,:-'") for p in parts if len(p.strip(" ,:-'")) >= 3]


def _train_texts() -> list[str]:
    out = list(OBJECT_FRAMES["train"]) + list(USAGE_FRAMES["train"]) + list(PART_FRAMES["train"])
    out += [f for fs in AFFORDANCE_FRAMES["train"].values() for f in fs]
    out += list(GRAB_FRAMES["train"]) + list(RELATIVE_FRAMES)
    return out + list(PREFIXES["train"]) + list(SUFFIXES["train"]) + list(ABSENT_NOUNS["train"])


def heldout_literals() -> list[str]:
    """One phrase per held-out entry that no training frame, decoration or noun contains.

    Raises ``ValueError`` if a held-out entry has no such phrase (it would not be held out).
    """
    train = [t.lower() for t in _train_texts()]
    frames = (
        *OBJECT_FRAMES["heldout"],
        *USAGE_FRAMES["heldout"],
        *PART_FRAMES["heldout"],
        *GRAB_FRAMES["heldout"],
        *(f for fs in AFFORDANCE_FRAMES["heldout"].values() for f in fs),
    )
    out: list[str] = []
    for entry in (*frames, *PREFIXES["heldout"], *SUFFIXES["heldout"], *ABSENT_NOUNS["heldout"]):
        lits = [x.strip(" ,") for x in frame_literals(entry) or [entry]]
        own = [
            x for x in lits if not any(re.search(rf"\b{re.escape(x.lower())}\b", t) for t in train)
        ]
        if not own:
            raise ValueError(f"held-out entry {entry!r} has no phrase that training lacks")
        out.append(max(own, key=len))
    return out
