"""What can lie on the table: the paper's robot objects and UMD-style tools with affordance parts.

The paper's online experiments used 5 foods (apple, red pepper, lemon, carrot, banana), 2 utility
objects (tennis ball, umbrella) and 4 marker pens; UMD+GT labels tool parts with 7 affordances
(grasp, cut, scoop, contain, pound, support, wrap-grasp). Each kind here carries everything the
renderer and the prompt generator need to agree on: real-world size, named colours, shape and
usage words, and named parts with their affordance. The red pepper is kind ``pepper`` with colour
``red`` (so a yellow pepper is the same kind); the geometry lives in :mod:`.shapes`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType

RGB = tuple[int, int, int]

#: UMD part-affordance labels in label-map order (``gt_label`` 1..7; 0 is background).
UMD_AFFORDANCES: tuple[str, ...] = (
    "grasp",
    "cut",
    "scoop",
    "contain",
    "pound",
    "support",
    "wrap-grasp",
)
#: Affordances of the robot objects that UMD has no label for (a closed umbrella's canopy).
EXTRA_AFFORDANCES: tuple[str, ...] = ("shelter",)
AFFORDANCES: tuple[str, ...] = UMD_AFFORDANCES + EXTRA_AFFORDANCES

#: The paper's task categories (Table II) plus the UMD tools.
GROUPS: tuple[str, ...] = ("food", "utility", "marker", "tool")


@dataclass(frozen=True)
class PartSpec:
    """A named part of an object and what it affords (``None``: nothing in particular)."""

    name: str
    affordance: str | None
    plural: bool = False
    """Whether the part's name is plural ("blades", "leaves"): templates agree with it."""

    def __post_init__(self) -> None:
        if self.affordance is not None and self.affordance not in AFFORDANCES:
            raise ValueError(
                f"part {self.name!r}: unknown affordance {self.affordance!r}; "
                f"valid: {', '.join(AFFORDANCES)}"
            )


@dataclass(frozen=True)
class ObjectKind:
    """One kind of object: its words, sizes, colours and parts.

    ``size_range`` is the longest horizontal extent in metres as seen from above (an apple's
    diameter, a banana's chord); ``height`` is how far it stands off the table (shadows).
    ``colours`` maps a colour word to its RGB albedo; the first is the default.
    ``usages`` are whole noun phrases of intended use ("something to write with"; two kinds that
    share one are told apart by it no better than by a shared colour); ``categories`` are the
    generic nouns
    ("fruit") and ``shapes`` the shape adjectives ("round") a prompt may use instead of the name.
    """

    name: str
    noun: str
    group: str
    size_range: tuple[float, float]
    height: float
    colours: Mapping[str, RGB]
    shapes: tuple[str, ...]
    categories: tuple[str, ...]
    usages: tuple[str, ...]
    parts: tuple[PartSpec, ...]
    synonyms: tuple[str, ...] = ()
    plural: bool = False
    """Grammatically plural noun ("scissors"): "a pair of scissors", "the scissors cut"."""
    gloss: float = 0.3
    """How shiny the dominant surface is (0 matte .. 1 mirror-like); used by prompts too."""

    def __post_init__(self) -> None:
        lo, hi = self.size_range
        if not 0 < lo <= hi:
            raise ValueError(f"kind {self.name!r}: bad size_range {self.size_range}")
        if self.group not in GROUPS:
            raise ValueError(f"kind {self.name!r}: group must be one of {GROUPS}")
        if not self.colours:
            raise ValueError(f"kind {self.name!r}: needs at least one colour")
        if not self.parts:
            raise ValueError(f"kind {self.name!r}: needs at least one part")
        object.__setattr__(self, "colours", MappingProxyType(dict(self.colours)))

    @property
    def nominal_length(self) -> float:
        """The longest extent at scale 1 (the middle of ``size_range``)."""
        return 0.5 * (self.size_range[0] + self.size_range[1])

    @property
    def default_colour(self) -> str:
        return next(iter(self.colours))

    @property
    def nouns(self) -> tuple[str, ...]:
        """Every name a prompt may call it by, the main noun first."""
        return (self.noun, *self.synonyms)

    @property
    def part_names(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parts)

    def part(self, name: str) -> PartSpec:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(
            f"kind {self.name!r} has no part {name!r}; its parts: {', '.join(self.part_names)}"
        )

    def rgb(self, colour: str) -> RGB:
        try:
            return self.colours[colour]
        except KeyError:
            raise KeyError(
                f"kind {self.name!r} has no colour {colour!r}; valid: {', '.join(self.colours)}"
            ) from None

    def affordances(self) -> tuple[str, ...]:
        return tuple(p.affordance for p in self.parts if p.affordance is not None)


def _kinds() -> dict[str, ObjectKind]:
    grip = PartSpec("handle", "grasp")
    kinds = [
        # ---- food (paper: apple, red pepper, lemon, carrot, banana) ----
        ObjectKind(
            name="apple",
            noun="apple",
            group="food",
            size_range=(0.07, 0.09),
            height=0.075,
            colours={"red": (176, 24, 30), "green": (128, 186, 58), "yellow": (226, 196, 64)},
            shapes=("round",),
            categories=("fruit", "food"),
            usages=("something to eat", "a healthy snack"),
            parts=(PartSpec("body", "wrap-grasp"), PartSpec("stem", None)),
            gloss=0.55,
        ),
        ObjectKind(
            name="pepper",
            noun="pepper",
            synonyms=("bell pepper",),
            group="food",
            size_range=(0.075, 0.095),
            height=0.08,
            colours={
                "red": (196, 22, 18),
                "yellow": (244, 190, 22),
                "green": (46, 128, 34),
                "orange": (238, 116, 18),
            },
            shapes=("round", "lumpy"),
            categories=("vegetable", "food"),
            usages=("something to cook with", "something for a salad"),
            parts=(PartSpec("body", "wrap-grasp"), PartSpec("stem", "grasp")),
            gloss=0.7,
        ),
        ObjectKind(
            name="lemon",
            noun="lemon",
            group="food",
            size_range=(0.065, 0.085),
            height=0.055,
            colours={"yellow": (246, 214, 44)},
            shapes=("oval",),
            categories=("fruit", "food", "citrus fruit"),
            usages=("something sour", "something to make lemonade with"),
            parts=(PartSpec("body", "wrap-grasp"),),
            gloss=0.35,
        ),
        ObjectKind(
            name="carrot",
            noun="carrot",
            group="food",
            size_range=(0.17, 0.23),
            height=0.03,
            colours={"orange": (236, 112, 22)},
            shapes=("long", "pointy", "tapered"),
            categories=("vegetable", "food", "root vegetable"),
            usages=("something a rabbit would eat", "something to make soup with"),
            parts=(PartSpec("body", "wrap-grasp"), PartSpec("leaves", "grasp", plural=True)),
            gloss=0.2,
        ),
        ObjectKind(
            name="banana",
            noun="banana",
            group="food",
            size_range=(0.16, 0.2),
            height=0.04,
            colours={"yellow": (240, 204, 56), "green": (168, 188, 64)},
            shapes=("curved", "long"),
            categories=("fruit", "food"),
            usages=("something to eat", "a snack you peel"),
            parts=(PartSpec("body", "wrap-grasp"), PartSpec("stem", "grasp")),
            gloss=0.25,
        ),
        # ---- utility (paper: tennis ball, umbrella) ----
        ObjectKind(
            name="tennis_ball",
            noun="tennis ball",
            synonyms=("ball",),
            group="utility",
            size_range=(0.064, 0.069),
            height=0.067,
            colours={"yellow": (212, 232, 64)},
            shapes=("round", "fuzzy"),
            categories=("ball", "toy"),
            usages=("something to play tennis with", "something to throw for a dog"),
            parts=(PartSpec("ball", "wrap-grasp"),),
            gloss=0.05,
        ),
        ObjectKind(
            name="umbrella",
            noun="umbrella",
            group="utility",
            # A closed umbrella is ~0.6 m long; scaled down to 0.3 m so it fits the workspace.
            size_range=(0.27, 0.33),
            height=0.05,
            colours={
                "black": (34, 34, 40),
                "blue": (32, 62, 158),
                "red": (168, 28, 34),
                "green": (32, 108, 62),
                "purple": (98, 42, 128),
            },
            shapes=("long", "folded"),
            categories=("accessory",),
            usages=("something to keep the rain off", "something that keeps you dry"),
            parts=(PartSpec("canopy", "shelter"), grip),
            gloss=0.3,
        ),
        # ---- marker pens (paper: 4 markers) ----
        ObjectKind(
            name="marker",
            noun="marker",
            synonyms=("marker pen", "pen"),
            group="marker",
            size_range=(0.125, 0.14),
            height=0.017,
            colours={
                "red": (208, 30, 32),
                "blue": (30, 72, 198),
                "green": (22, 148, 62),
                "black": (28, 28, 30),
                "orange": (244, 128, 22),
                "purple": (120, 52, 168),
            },
            shapes=("long", "thin", "cylindrical"),
            categories=("pen", "stationery"),
            usages=("something to write with", "something to draw with"),
            parts=(PartSpec("barrel", "grasp"), PartSpec("cap", None)),
            gloss=0.45,
        ),
        # ---- UMD-style tools ----
        ObjectKind(
            name="knife",
            noun="knife",
            group="tool",
            size_range=(0.19, 0.24),
            height=0.02,
            colours={"black": (32, 32, 34), "wooden": (128, 80, 42), "red": (176, 32, 32)},
            shapes=("long", "flat", "sharp"),
            categories=("tool", "utensil", "kitchen utensil"),
            usages=("something to cut with", "something to slice bread with"),
            parts=(PartSpec("blade", "cut"), grip),
            gloss=0.6,
        ),
        ObjectKind(
            name="mug",
            noun="mug",
            synonyms=("cup",),
            group="tool",
            size_range=(0.11, 0.125),
            height=0.095,
            colours={
                "white": (222, 220, 214),
                "blue": (40, 82, 170),
                "red": (188, 36, 36),
                "green": (44, 138, 82),
                "yellow": (238, 198, 52),
            },
            shapes=("round", "cylindrical"),
            categories=("container", "kitchen utensil"),
            usages=("something to drink from", "something to hold coffee"),
            parts=(PartSpec("body", "contain"), grip),
            gloss=0.65,
        ),
        ObjectKind(
            name="spoon",
            noun="spoon",
            group="tool",
            size_range=(0.16, 0.2),
            height=0.015,
            colours={"silver": (184, 188, 194), "wooden": (176, 124, 72)},
            shapes=("long",),
            categories=("utensil", "kitchen utensil", "cutlery"),
            usages=("something to eat soup with", "something to stir with"),
            parts=(PartSpec("bowl", "scoop"), grip),
            gloss=0.7,
        ),
        ObjectKind(
            name="hammer",
            noun="hammer",
            group="tool",
            size_range=(0.26, 0.32),
            height=0.03,
            colours={
                "wooden": (164, 112, 60),
                "red": (186, 32, 30),
                "black": (36, 36, 38),
                "yellow": (232, 188, 34),
            },
            shapes=("long", "t-shaped"),
            categories=("tool",),
            usages=("something to hit nails with", "something to drive nails with"),
            parts=(PartSpec("head", "pound"), grip),
            gloss=0.4,
        ),
        ObjectKind(
            name="scissors",
            noun="scissors",
            synonyms=("shears",),
            plural=True,
            group="tool",
            size_range=(0.16, 0.21),
            height=0.012,
            colours={
                "orange": (240, 118, 22),
                "black": (34, 34, 36),
                "blue": (34, 86, 196),
                "red": (196, 34, 36),
                "green": (36, 140, 70),
            },
            shapes=("pointed", "sharp"),
            categories=("tool", "stationery"),
            usages=("something to cut paper with", "something to cut with"),
            parts=(PartSpec("blades", "cut", plural=True), PartSpec("handles", "grasp", True)),
            gloss=0.5,
        ),
        ObjectKind(
            name="spatula",
            noun="spatula",
            synonyms=("turner",),
            group="tool",
            size_range=(0.25, 0.31),
            height=0.015,
            colours={
                "black": (38, 38, 40),
                "red": (184, 36, 34),
                "white": (218, 216, 210),
                "green": (44, 132, 70),
            },
            shapes=("flat", "long"),
            categories=("utensil", "kitchen utensil"),
            usages=("something to flip pancakes with", "something to lift food with"),
            parts=(PartSpec("blade", "support"), grip),
            gloss=0.3,
        ),
    ]
    return {k.name: k for k in kinds}


KINDS: Mapping[str, ObjectKind] = MappingProxyType(_kinds())
KIND_NAMES: tuple[str, ...] = tuple(KINDS)
#: The paper's robot objects (kinds); the rest are UMD-style tools.
ROBOT_KINDS: tuple[str, ...] = tuple(k for k, v in KINDS.items() if v.group != "tool")
TOOL_KINDS: tuple[str, ...] = tuple(k for k, v in KINDS.items() if v.group == "tool")


def get_kind(name: str) -> ObjectKind:
    """The kind called ``name``; the error lists the valid names (with a hint for near misses)."""
    try:
        return KINDS[name]
    except KeyError:
        pass
    hint = ""
    alias = name.strip().lower().replace(" ", "_").replace("-", "_")
    if alias in KINDS:
        hint = f" (did you mean {alias!r}?)"
    elif alias in ("red_pepper", "bell_pepper"):
        hint = " (a red pepper is kind 'pepper' with colour 'red')"
    elif alias.endswith("_marker") or alias == "marker_pen":
        hint = " (a marker pen is kind 'marker' with a colour such as 'red')"
    raise KeyError(f"unknown object kind {name!r}{hint}; valid kinds: {', '.join(KINDS)}")
