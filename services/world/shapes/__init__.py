"""Top-down geometry and albedo of every object kind, in the object's own metric frame.

An object is a stack of named parts, each a set of polygons (metres, object frame, scale 1, long
axis along +x, origin at the silhouette's centroid). The renderer transforms these polygons
straight into camera pixels, so colour, alpha and the part masks all come from the same geometry
at any pose and scale. Surface detail (streaks, specks, seams, wood grain, brushed steel) is
painted once into a cached albedo *sprite* in the same frame and warped per frame; shading and
shadows are computed at render time from the scene's light, so they stay consistent with the
world when the camera moves.

The package is split along its seams: :mod:`~services.world.shapes.outline` (polygon building
blocks), :mod:`~services.world.shapes.build` (:class:`Geometry`, the build context and shared
finishes) and one builder module per object family (:mod:`~services.world.shapes.food`,
:mod:`~services.world.shapes.tools`, :mod:`~services.world.shapes.utility`). This module keeps
the registry and the cache, so ``get_geometry`` and ``N_VARIANTS`` are imported from here.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import lru_cache

from services.world.catalogue import get_kind
from services.world.shapes import food, tools, utility
from services.world.shapes.build import TEXEL, Geometry, Material, Part, _Build, _finish
from services.world.shapes.outline import (
    Poly,
    capped_ribbon,
    circle,
    ellipse,
    radial,
    ribbon,
    rotate,
    rounded_box,
)

__all__ = [
    "N_VARIANTS",
    "TEXEL",
    "Geometry",
    "Material",
    "Part",
    "Poly",
    "capped_ribbon",
    "circle",
    "ellipse",
    "get_geometry",
    "radial",
    "ribbon",
    "rotate",
    "rounded_box",
]

#: Shape/texture variants per (kind, colour); a scene object's ``variant`` is taken modulo this.
N_VARIANTS = 6

_BUILDERS: dict[str, Callable[[_Build], None]] = {
    **food.BUILDERS,
    **utility.BUILDERS,
    **tools.BUILDERS,
}


@lru_cache(maxsize=512)
def _geometry(kind: str, colour: str, variant: int) -> Geometry:
    k = get_kind(kind)
    k.rgb(colour)  # validates the colour with a clear error
    b = _Build(k, colour, variant)
    _BUILDERS[kind](b)
    got = [d.spec.name for d in b.drafts]
    if sorted(got) != sorted(k.part_names):
        raise AssertionError(f"builder for {kind} made parts {got}, catalogue says {k.part_names}")
    return _finish(b)


def get_geometry(kind: str, colour: str | None = None, variant: int = 0) -> Geometry:
    """The cached geometry of ``kind`` in ``colour`` (default: the kind's first colour)."""
    k = get_kind(kind)
    return _geometry(k.name, colour or k.default_colour, int(variant) % N_VARIANTS)
