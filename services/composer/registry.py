"""The four constraint kinds of the paper as one small registry: name, labels, is-line, compute.

Every place that needs to know about a constraint kind (which error components it has, whether
it needs the target's principal line, how its error is computed and drawn) asks this registry;
nothing switches on constraint names. A new kind is one more :class:`ConstraintKind` entry.

``compute`` gets a :class:`Geometry` (the end-effector heuristics in pixels and the target's
features) and returns the raw error components (pixels, or a sine for ``par``) and the error
segments to draw.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from services.composer.features import Features
from services.composer.geometry import (
    foot_of_perpendicular,
    line_to_line,
    parallel,
    point_to_line,
    point_to_point,
)

__all__ = [
    "CONSTRAINTS",
    "DEFAULT_CONSTRAINTS",
    "KINDS",
    "LINE_CONSTRAINTS",
    "ConstraintKind",
    "Geometry",
    "Segment",
    "check_constraints",
    "kind",
]

Segment = tuple[str, np.ndarray, np.ndarray]


@dataclass(frozen=True)
class Geometry:
    """What a constraint is computed from: end-effector points and line in pixels, and the
    target's features (principal point, oriented principal line)."""

    ee_point: np.ndarray
    ee_f1: np.ndarray
    ee_f2: np.ndarray
    ee_line: np.ndarray
    target: Features


@dataclass(frozen=True)
class ConstraintKind:
    """One constraint kind: its error components' labels (and which are in pixels), whether it
    needs the target's principal line, which end-effector keypoints it draws, and its error."""

    name: str
    labels: tuple[str, ...]
    pixel: tuple[bool, ...]
    is_line: bool
    ee_points: tuple[str, ...]
    """End-effector points it uses (``ee``, ``ee_f1``, ``ee_f2``), for drawing."""
    uses_ee_line: bool
    compute: Callable[[Geometry], tuple[list[float], list[Segment]]]

    def __post_init__(self) -> None:
        if len(self.labels) != len(self.pixel):
            raise ValueError(f"{self.name}: labels and pixel flags differ in length")


def _p2p(g: Geometry) -> tuple[list[float], list[Segment]]:
    p = g.target.point
    return list(point_to_point(g.ee_point, p)), [("p2p", g.ee_point, p.copy())]


def _p2l(g: Geometry) -> tuple[list[float], list[Segment]]:
    line = g.target.line
    foot = foot_of_perpendicular(g.ee_point, line)
    return [point_to_line(g.ee_point, line)], [("p2l", g.ee_point, foot)]


def _l2l(g: Geometry) -> tuple[list[float], list[Segment]]:
    line = g.target.line
    raw = list(line_to_line(g.ee_f1, g.ee_f2, line))
    segs = [
        ("l2l.f1", g.ee_f1, foot_of_perpendicular(g.ee_f1, line)),
        ("l2l.f2", g.ee_f2, foot_of_perpendicular(g.ee_f2, line)),
    ]
    return raw, segs


def _par(g: Geometry) -> tuple[list[float], list[Segment]]:
    return [parallel(g.ee_line, g.target.line)], []


KINDS: Final[Mapping[str, ConstraintKind]] = {
    k.name: k
    for k in (
        ConstraintKind("p2p", ("p2p.x", "p2p.y"), (True, True), False, ("ee",), False, _p2p),
        ConstraintKind("p2l", ("p2l",), (True,), True, ("ee",), False, _p2l),
        ConstraintKind(
            "l2l", ("l2l.f1", "l2l.f2"), (True, True), True, ("ee_f1", "ee_f2"), True, _l2l
        ),
        ConstraintKind("par", ("par",), (False,), True, (), True, _par),
    )
}
"""The paper's constraints (§III-C) in its order: point-to-point, point-to-line, line-to-line,
parallel-line."""

CONSTRAINTS: Final[tuple[str, ...]] = tuple(KINDS)
"""Constraint names the composer accepts, in the paper's order."""

LINE_CONSTRAINTS: Final[frozenset[str]] = frozenset(n for n, k in KINDS.items() if k.is_line)
"""Kinds that need the target's principal line (undefined on a round target)."""

DEFAULT_CONSTRAINTS: Final[tuple[str, ...]] = ("p2p", "par")
"""What a task servos on when it names no constraints: the paper's grasp (point plus heading).
The one definition: the gateway, the composer and the sim all use it."""


def kind(name: str) -> ConstraintKind:
    """The registry entry of ``name``; ``ValueError`` lists the valid names."""
    try:
        return KINDS[name]
    except KeyError:
        raise ValueError(f"unknown constraint {name!r}; valid: {list(CONSTRAINTS)}") from None


def check_constraints(constraints: str | Sequence[str]) -> tuple[str, ...]:
    """A validated, non-empty, duplicate-free tuple of constraint names."""
    names = (constraints,) if isinstance(constraints, str) else tuple(constraints)
    if not names:
        raise ValueError(f"give at least one constraint; valid: {list(CONSTRAINTS)}")
    unknown = [n for n in names if n not in KINDS]
    if unknown:
        raise ValueError(f"unknown constraint(s) {unknown}; valid: {list(CONSTRAINTS)}")
    if len(set(names)) != len(names):
        raise ValueError(f"constraint list has duplicates: {list(names)}")
    return names
