"""A tabletop scene: the table, the light and the objects on it; random sampling and JSON.

Coordinates are the table frame of :mod:`services.sim.arm`: the table top spans x in [0, width]
and y in [0, depth] (0.9 m x 0.6 m by default). Objects are drawn in list order, so a later object
lies on top of (occludes) an earlier one where they overlap.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from typing import Any

import cv2
import numpy as np

from services.world.catalogue import KINDS, get_kind
from services.world.shapes import N_VARIANTS, get_geometry
from services.world.textures import TABLE_TEXTURES

SCENE_FORMAT_VERSION = 1
RGBf = tuple[float, float, float]


class SceneError(ValueError):
    """A scene (or its JSON) that is not valid; the message names the field and the fix."""


def _finite(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise SceneError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def _rgb(where: str, v: Any) -> RGBf:
    if not isinstance(v, Sequence) or isinstance(v, str) or len(v) != 3:
        raise SceneError(f"{where}: expected an [r, g, b] list of 3 numbers in 0..1, got {v!r}")
    out = tuple(_finite(f"{where}[{i}]", c) for i, c in enumerate(v))
    if not all(0.0 <= c <= 1.0 for c in out):
        raise SceneError(f"{where}: colour components must be in 0..1, got {list(out)}")
    return out  # type: ignore[return-value]


@dataclass(frozen=True)
class Table:
    """The table top: size (m), surface texture, its two colours (RGB 0..1) and pattern seed."""

    width: float = 0.9
    depth: float = 0.6
    texture: str = "wood"
    colour: RGBf = (0.72, 0.55, 0.36)
    colour2: RGBf = (0.5, 0.34, 0.2)
    seed: int = 0

    def __post_init__(self) -> None:
        for n in ("width", "depth"):
            if not _finite(f"table.{n}", getattr(self, n)) > 0:
                raise SceneError(f"table.{n} must be > 0 m, got {getattr(self, n)}")
        if self.texture not in TABLE_TEXTURES:
            raise SceneError(
                f"table.texture: unknown texture {self.texture!r}; valid: "
                f"{', '.join(TABLE_TEXTURES)}"
            )
        object.__setattr__(self, "colour", _rgb("table.colour", self.colour))
        object.__setattr__(self, "colour2", _rgb("table.colour2", self.colour2))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise SceneError(f"table.seed must be an integer >= 0, got {self.seed!r}")


@dataclass(frozen=True)
class Lighting:
    """One directional light plus ambient.

    ``azimuth``: table-frame direction the light comes *from* (rad, CCW from +x); ``elevation``
    above the table (rad, pi/2 = overhead). ``intensity`` scales the direct light, ``ambient``
    (0..1) is the share of light that reaches surfaces facing away. ``shadow`` (0..1) is how dark
    drop shadows get; ``falloff`` a brightness gradient across the table toward the light;
    ``colour`` tints the light.
    """

    azimuth: float = math.radians(60.0)
    elevation: float = math.radians(55.0)
    intensity: float = 1.0
    ambient: float = 0.35
    shadow: float = 0.45
    falloff: float = 0.08
    colour: RGBf = (1.0, 1.0, 1.0)

    def __post_init__(self) -> None:
        for n in ("azimuth", "elevation", "intensity", "ambient", "shadow", "falloff"):
            _finite(f"lighting.{n}", getattr(self, n))
        if not math.radians(5) <= self.elevation <= math.pi / 2:
            raise SceneError(
                f"lighting.elevation must be in [5 deg, 90 deg] (radians), got {self.elevation}"
            )
        if not 0 <= self.intensity <= 3:
            raise SceneError(f"lighting.intensity must be in [0, 3], got {self.intensity}")
        for n in ("ambient", "shadow"):
            if not 0 <= getattr(self, n) <= 1:
                raise SceneError(f"lighting.{n} must be in [0, 1], got {getattr(self, n)}")
        if not 0 <= self.falloff <= 0.5:
            raise SceneError(f"lighting.falloff must be in [0, 0.5], got {self.falloff}")
        object.__setattr__(self, "colour", _rgb("lighting.colour", self.colour))

    def direction(self) -> np.ndarray:
        """Unit vector toward the light in the table frame."""
        ce = math.cos(self.elevation)
        return np.array(
            [ce * math.cos(self.azimuth), ce * math.sin(self.azimuth), math.sin(self.elevation)]
        )


@dataclass(frozen=True)
class SceneObject:
    """One object: ``id`` (unique in the scene), catalogue ``kind``, one of its colours, pose
    (x, y in m; ``theta`` = heading of its long axis, rad), ``scale`` (x its nominal size) and
    ``variant`` (which of the kind's shape/texture variants)."""

    id: int
    kind: str
    colour: str
    x: float
    y: float
    theta: float = 0.0
    scale: float = 1.0
    variant: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.id, bool) or not isinstance(self.id, int) or self.id < 0:
            raise SceneError(f"object id must be an integer >= 0, got {self.id!r}")
        where = f"object {self.id}"
        try:
            kind = get_kind(self.kind)
        except KeyError as exc:
            raise SceneError(f"{where}: {exc.args[0]}") from None
        if self.colour not in kind.colours:
            raise SceneError(
                f"{where}: {self.colour!r} is not a colour of kind {self.kind!r}; valid: "
                f"{', '.join(kind.colours)}"
            )
        for n in ("x", "y", "theta", "scale"):
            _finite(f"{where}.{n}", getattr(self, n))
        if not 0.2 <= self.scale <= 5.0:
            raise SceneError(
                f"{where}.scale must be in [0.2, 5] (x nominal size), got {self.scale}"
            )
        if isinstance(self.variant, bool) or not isinstance(self.variant, int) or self.variant < 0:
            raise SceneError(f"{where}.variant must be an integer >= 0, got {self.variant!r}")

    @property
    def length(self) -> float:
        """Longest extent in metres (nominal length x scale)."""
        return KINDS[self.kind].nominal_length * self.scale

    def transform(self) -> np.ndarray:
        """3x3 map from the object's frame (m, scale 1) to the table frame."""
        c, s = math.cos(self.theta) * self.scale, math.sin(self.theta) * self.scale
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Scene:
    table: Table = field(default_factory=Table)
    lighting: Lighting = field(default_factory=Lighting)
    objects: tuple[SceneObject, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "objects", tuple(self.objects))
        seen: set[int] = set()
        for o in self.objects:
            if o.id in seen:
                raise SceneError(f"object id {o.id} is used twice; ids must be unique")
            seen.add(o.id)
            if not (0.0 <= o.x <= self.table.width and 0.0 <= o.y <= self.table.depth):
                raise SceneError(
                    f"object {o.id} ({o.kind}) at ({o.x:.3f}, {o.y:.3f}) is off the table; x must "
                    f"be in [0, {self.table.width}] and y in [0, {self.table.depth}] m"
                )

    def object(self, object_id: int) -> SceneObject:
        for o in self.objects:
            if o.id == object_id:
                return o
        raise KeyError(f"no object {object_id} in the scene; ids: {[o.id for o in self.objects]}")

    def kinds(self) -> set[str]:
        return {o.kind for o in self.objects}

    def with_pose(self, object_id: int, x: float, y: float, theta: float) -> Scene:
        """The same scene with one object moved (the simulator's per-step update)."""
        self.object(object_id)  # clear error for an unknown id
        objs = tuple(
            replace(o, x=float(x), y=float(y), theta=float(theta)) if o.id == object_id else o
            for o in self.objects
        )
        return replace(self, objects=objs)


# --------------------------------------------------------------------------------------------
# JSON


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    t, lt = scene.table, scene.lighting
    return {
        "version": SCENE_FORMAT_VERSION,
        "table": {
            "width": t.width,
            "depth": t.depth,
            "texture": t.texture,
            "colour": list(t.colour),
            "colour2": list(t.colour2),
            "seed": t.seed,
        },
        "lighting": {f.name: _jsonable(getattr(lt, f.name)) for f in fields(Lighting)},
        "objects": [
            {f.name: getattr(o, f.name) for f in fields(SceneObject)} for o in scene.objects
        ],
    }


def _jsonable(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def scene_to_json(scene: Scene, indent: int | None = 2) -> str:
    return json.dumps(scene_to_dict(scene), indent=indent)


def _section(d: Mapping[str, Any], where: str, cls: type, required: Iterable[str]) -> dict:
    if not isinstance(d, Mapping):
        raise SceneError(f"{where}: expected an object, got {type(d).__name__}")
    names = [f.name for f in fields(cls)]
    unknown = sorted(set(d) - set(names))
    if unknown:
        raise SceneError(f"{where}: unknown field(s) {unknown}; valid fields: {names}")
    missing = [n for n in required if n not in d]
    if missing:
        raise SceneError(f"{where}: missing required field(s) {missing}")
    return dict(d)


def scene_from_dict(d: Mapping[str, Any]) -> Scene:
    if not isinstance(d, Mapping):
        raise SceneError(f"scene: expected a JSON object, got {type(d).__name__}")
    version = d.get("version", SCENE_FORMAT_VERSION)
    if version != SCENE_FORMAT_VERSION:
        raise SceneError(
            f"scene version {version!r} is not supported (expected {SCENE_FORMAT_VERSION})"
        )
    extra = sorted(set(d) - {"version", "table", "lighting", "objects"})
    if extra:
        raise SceneError(
            f"scene: unknown field(s) {extra}; valid: version, table, lighting, objects"
        )
    if "objects" not in d:
        raise SceneError("scene: missing required field 'objects' (a list, may be empty)")
    table = Table(**_section(d.get("table", {}), "table", Table, ()))
    lighting = Lighting(**_section(d.get("lighting", {}), "lighting", Lighting, ()))
    objs = d["objects"]
    if not isinstance(objs, list):
        raise SceneError(f"objects: expected a list, got {type(objs).__name__}")
    out = []
    for i, od in enumerate(objs):
        sec = _section(od, f"objects[{i}]", SceneObject, ("id", "kind", "colour", "x", "y"))
        for n in ("kind", "colour"):
            if not isinstance(sec[n], str):
                raise SceneError(f"objects[{i}].{n}: expected a string, got {sec[n]!r}")
        try:
            out.append(SceneObject(**sec))
        except SceneError as exc:
            raise SceneError(f"objects[{i}]: {exc}") from None
    return Scene(table=table, lighting=lighting, objects=tuple(out))


def scene_from_json(text: str | bytes | Mapping[str, Any]) -> Scene:
    """Parse and validate a scene; every problem is a :class:`SceneError` naming the field."""
    if isinstance(text, Mapping):
        return scene_from_dict(text)
    try:
        d = json.loads(text)
    except json.JSONDecodeError as exc:
        raise SceneError(f"scene JSON does not parse: {exc}") from None
    return scene_from_dict(d)


# --------------------------------------------------------------------------------------------
# random scenes

_TABLE_PALETTES: dict[str, tuple[tuple[RGBf, RGBf], ...]] = {
    "wood": (
        ((0.76, 0.58, 0.38), (0.52, 0.35, 0.2)),
        ((0.62, 0.42, 0.26), (0.38, 0.24, 0.13)),
        ((0.84, 0.72, 0.54), (0.66, 0.52, 0.35)),
        ((0.45, 0.3, 0.2), (0.28, 0.17, 0.1)),
    ),
    "cloth": (
        ((0.94, 0.93, 0.9), (0.7, 0.14, 0.14)),
        ((0.93, 0.93, 0.93), (0.2, 0.32, 0.62)),
        ((0.92, 0.92, 0.88), (0.25, 0.5, 0.3)),
        ((0.82, 0.8, 0.74), (0.55, 0.5, 0.42)),
    ),
    "plain": (
        ((0.86, 0.86, 0.84), (0.72, 0.72, 0.7)),
        ((0.35, 0.36, 0.38), (0.28, 0.29, 0.31)),
        ((0.8, 0.74, 0.62), (0.68, 0.62, 0.5)),
        ((0.62, 0.68, 0.72), (0.5, 0.56, 0.6)),
    ),
    "checker": (
        ((0.9, 0.9, 0.88), (0.2, 0.2, 0.22)),
        ((0.86, 0.84, 0.76), (0.3, 0.45, 0.35)),
        ((0.88, 0.88, 0.88), (0.55, 0.55, 0.58)),
    ),
    "granite": (
        ((0.72, 0.72, 0.7), (0.25, 0.25, 0.27)),
        ((0.85, 0.82, 0.76), (0.45, 0.4, 0.36)),
        ((0.3, 0.3, 0.32), (0.12, 0.12, 0.13)),
    ),
}


def sample_table(rng: np.random.Generator, width: float = 0.9, depth: float = 0.6) -> Table:
    texture = str(rng.choice(TABLE_TEXTURES))
    pal = _TABLE_PALETTES[texture]
    c1, c2 = pal[int(rng.integers(len(pal)))]
    j = rng.normal(0, 0.03, 3)
    c1 = tuple(float(np.clip(v + dv, 0, 1)) for v, dv in zip(c1, j, strict=True))
    c2 = tuple(float(np.clip(v + dv, 0, 1)) for v, dv in zip(c2, j, strict=True))
    return Table(width, depth, texture, c1, c2, int(rng.integers(0, 2**31 - 1)))  # type: ignore[arg-type]


def sample_lighting(rng: np.random.Generator) -> Lighting:
    warm = rng.uniform(-0.06, 0.06)
    return Lighting(
        azimuth=float(rng.uniform(-math.pi, math.pi)),
        elevation=float(math.radians(rng.uniform(35, 85))),
        intensity=float(rng.uniform(0.8, 1.15)),
        ambient=float(rng.uniform(0.25, 0.5)),
        shadow=float(rng.uniform(0.25, 0.65)),
        falloff=float(rng.uniform(0.0, 0.15)),
        colour=(float(min(1.0, 1 + warm)), 1.0, float(min(1.0, 1 - warm))),
    )


def _footprint_mask(obj: SceneObject, table: Table, cell: float) -> np.ndarray:
    geom = get_geometry(obj.kind, obj.colour, obj.variant)
    m = np.zeros((int(math.ceil(table.depth / cell)), int(math.ceil(table.width / cell))), np.uint8)
    tr = obj.transform()
    for part in geom.parts:
        for c in part.contours:  # holes filled too: good enough for occupancy
            p = c @ tr[:2, :2].T + tr[:2, 2]
            cv2.fillPoly(m, [np.round(p / cell * 8).astype(np.int32)], 1, cv2.LINE_8, 3)
    return m.astype(bool)


def sample_scene(
    rng: np.random.Generator,
    n_objects: tuple[int, int] = (3, 7),
    kinds: Sequence[str] | None = None,
    *,
    table: Table | None = None,
    lighting: Lighting | None = None,
    overlap: float = 0.12,
    margin: float = 0.02,
    distinct: bool = False,
) -> Scene:
    """A random scene of ``lo..hi`` objects (inclusive) drawn from ``kinds`` (default: all).

    Placement is rejection-sampled on a 5 mm occupancy grid: an object may overlap earlier ones
    by at most ``overlap`` of its own footprint (some occlusion for domain randomisation, never a
    pile), and must lie on the table with ``margin`` to spare. ``distinct`` draws each kind at
    most once. Objects that cannot be placed after many tries are dropped (at least one stays).
    """
    lo, hi = n_objects
    if not 1 <= lo <= hi:
        raise ValueError(f"n_objects must be (lo, hi) with 1 <= lo <= hi, got {n_objects}")
    pool = list(kinds) if kinds is not None else list(KINDS)
    if not pool:
        raise ValueError("kinds is empty; pass None for all kinds")
    for k in pool:
        try:
            get_kind(k)
        except KeyError as exc:
            raise SceneError(str(exc.args[0])) from None
    if distinct and hi > len(pool):
        raise ValueError(f"distinct=True needs at least {hi} kinds, got {len(pool)}")
    table = table or sample_table(rng)
    lighting = lighting or sample_lighting(rng)
    n = int(rng.integers(lo, hi + 1))
    cell = 0.005
    occ = np.zeros((int(math.ceil(table.depth / cell)), int(math.ceil(table.width / cell))), bool)
    objects: list[SceneObject] = []
    for i in range(n):
        if distinct:
            used = {o.kind for o in objects}
            choices = [k for k in pool if k not in used]
        else:
            choices = pool
        kind = KINDS[str(rng.choice(choices))]
        colour = str(rng.choice(list(kind.colours)))
        length = rng.uniform(*kind.size_range)
        scale = float(length / kind.nominal_length)
        variant = int(rng.integers(0, N_VARIANTS))
        geom = get_geometry(kind.name, colour, variant)
        reach = geom.radius * scale + margin
        placed = None
        for _ in range(60):
            theta = float(rng.uniform(-math.pi, math.pi))
            x = float(
                rng.uniform(min(reach, table.width / 2), max(table.width - reach, table.width / 2))
            )
            y = float(
                rng.uniform(min(reach, table.depth / 2), max(table.depth - reach, table.depth / 2))
            )
            cand = SceneObject(i, kind.name, colour, x, y, theta, scale, variant)
            if not _inside(cand, geom, table, margin):
                continue
            fp = _footprint_mask(cand, table, cell)
            area = fp.sum()
            if area == 0 or (fp & occ).sum() > overlap * area:
                continue
            placed, occ = cand, occ | fp
            break
        if placed is not None:
            objects.append(placed)
    if not objects:
        raise RuntimeError("could not place any object; the table is too small for these kinds")
    return Scene(table=table, lighting=lighting, objects=tuple(objects))


def _inside(obj: SceneObject, geom, table: Table, margin: float) -> bool:
    tr = obj.transform()
    p = np.concatenate(geom.silhouette) @ tr[:2, :2].T + tr[:2, 2]
    lo, hi = p.min(0), p.max(0)
    return bool(
        lo[0] >= margin
        and lo[1] >= margin
        and hi[0] <= table.width - margin
        and hi[1] <= table.depth - margin
    )
