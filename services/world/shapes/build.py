"""What a built kind is (:class:`Geometry`) and the context a builder paints it in.

A builder declares its parts on a :class:`_Build`, asks for the :class:`_Canvas` (a metric grid
over the parts' bounds) and paints the albedo on it; :func:`_finish` turns the drafts into the
frozen :class:`Geometry` (contours, silhouette, sprite, centroid origin). The shared surface
finishes (wood grain, brushed steel) live here too, as several families use them. This is apart
from the per-family builders so that each of them reads as "outline, then paint".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from services.world.catalogue import ObjectKind, PartSpec
from services.world.shapes.outline import Poly
from services.world.textures import fbm, stable_seed

#: Sprite texel (m): 0.4 mm keeps a 224 px close-up of an apple sharp and sprites small.
TEXEL = 0.0004
_SHIFT = 3  # fixed-point bits for sub-pixel polygon rasterisation
_ONE = 1 << _SHIFT


@dataclass(frozen=True)
class Material:
    """How a part reacts to light.

    ``relief``: dome height as a fraction of the part's half-width (1 = round like a fruit or a
    pen barrel, ~0 = flat like a blade, < 0 = concave like a spoon's bowl). ``gloss`` scales the
    specular highlight, ``shininess`` its tightness; ``metal`` tints the highlight by the albedo.
    """

    relief: float = 0.8
    gloss: float = 0.3
    shininess: float = 24.0
    metal: bool = False


@dataclass(frozen=True, eq=False)
class Part:
    """One named part: its contours are filled together with the even-odd rule (holes work)."""

    spec: PartSpec
    contours: tuple[Poly, ...]
    material: Material

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def affordance(self) -> str | None:
        return self.spec.affordance


@dataclass(frozen=True, eq=False)
class Geometry:
    """An object kind in one colour and shape variant, ready to render at any pose and scale.

    ``parts`` are painted in order (a later part covers an earlier one where they overlap, e.g. a
    mug's body over the root of its handle), so visible part masks are disjoint by construction.
    ``sprite`` is the RGB albedo (uint8) in the object frame; ``sprite_from_object`` maps object
    metres to sprite pixels. ``radius`` bounds every vertex (m, scale 1).
    """

    kind: str
    colour: str
    variant: int
    parts: tuple[Part, ...]
    silhouette: tuple[Poly, ...]
    sprite: np.ndarray
    sprite_from_object: np.ndarray
    radius: float
    height: float
    area: float

    def part(self, name: str) -> Part:
        for p in self.parts:
            if p.name == name:
                return p
        raise KeyError(f"{self.kind} has no part {name!r}; parts: {[p.name for p in self.parts]}")

    def footprint(self) -> Poly:
        """Convex hull of the silhouette (m, object frame, scale 1): a collision shape."""
        pts = np.concatenate(self.silhouette).astype(np.float32)
        return cv2.convexHull(pts).reshape(-1, 2).astype(np.float64)


def _smooth(t: np.ndarray, e0: float, e1: float) -> np.ndarray:
    x = np.clip((t - e0) / (e1 - e0), 0.0, 1.0)
    return x * x * (3 - 2 * x)


def _c(rgb: Sequence[float]) -> np.ndarray:
    return np.asarray(rgb, np.float32)


# --------------------------------------------------------------------------------------------
# build context: parts first, then a canvas to paint the albedo on


@dataclass
class _PartDraft:
    spec: PartSpec
    polys: list[Poly]
    holes: list[Poly]
    material: Material
    union: bool


class _Canvas:
    """The sprite being painted: float RGB over a metric grid (``X``, ``Y`` in metres)."""

    def __init__(self, lo: np.ndarray, hi: np.ndarray, rng: np.random.Generator) -> None:
        self.t = TEXEL
        self.x0, self.y0 = float(lo[0]), float(lo[1])
        self.w = int(math.ceil((hi[0] - lo[0]) / self.t)) + 1
        self.h = int(math.ceil((hi[1] - lo[1]) / self.t)) + 1
        xs = self.x0 + self.t * np.arange(self.w, dtype=np.float32)
        ys = self.y0 + self.t * np.arange(self.h, dtype=np.float32)
        self.X, self.Y = np.meshgrid(xs, ys)
        self.rgb = np.zeros((self.h, self.w, 3), np.float32)
        self.rng = rng
        self.m: dict[str, np.ndarray] = {}

    def px(self, p: np.ndarray) -> np.ndarray:
        return (p - (self.x0, self.y0)) / self.t

    def raster(
        self, polys: Sequence[Poly], holes: Sequence[Poly] = (), scale: int = 1
    ) -> np.ndarray:
        m = np.zeros((self.h * scale, self.w * scale), np.uint8)
        for p in polys:
            q = np.round(self.px(p) * scale * _ONE).astype(np.int32)
            cv2.fillPoly(m, [q], 255, cv2.LINE_8, _SHIFT)
        for p in holes:
            q = np.round(self.px(p) * scale * _ONE).astype(np.int32)
            cv2.fillPoly(m, [q], 0, cv2.LINE_8, _SHIFT)
        return m

    def noise(self, cell_m: float, octaves: int = 3, anisotropy: float = 1.0) -> np.ndarray:
        return fbm((self.h, self.w), cell_m / self.t, self.rng, octaves, 0.5, anisotropy)

    def fill(self, mask: np.ndarray, rgb: Sequence[float] | np.ndarray) -> None:
        self.rgb[mask] = np.asarray(rgb, np.float32)[..., :3] if np.ndim(rgb) == 1 else rgb[mask]

    def mix(self, mask: np.ndarray, rgb: Sequence[float], weight: np.ndarray | float) -> None:
        """Blend ``rgb`` in with ``weight`` (0..1, scalar or per pixel) inside ``mask``."""
        w = np.broadcast_to(np.asarray(weight, np.float32), mask.shape)[mask][:, None]
        self.rgb[mask] = self.rgb[mask] * (1 - w) + _c(rgb) * w

    def mul(self, mask: np.ndarray, factor: np.ndarray | float) -> None:
        f = np.broadcast_to(np.asarray(factor, np.float32), mask.shape)[mask][:, None]
        self.rgb[mask] *= f

    def layer(self, polys: Sequence[Poly], holes: Sequence[Poly] = (), blur_m: float = 0.0):
        """A soft coverage layer (0..1) of polygons, optionally blurred."""
        m = self.raster(polys, holes).astype(np.float32) / 255.0
        if blur_m > 0:
            m = cv2.GaussianBlur(m, (0, 0), blur_m / self.t)
        return m

    def stroke_layer(self, pts: np.ndarray, width_m: float, closed: bool = False, blur_m=0.0):
        m = np.zeros((self.h, self.w), np.uint8)
        q = np.round(self.px(pts) * _ONE).astype(np.int32)
        th = max(1, int(round(width_m / self.t)))
        cv2.polylines(m, [q], closed, 255, th, cv2.LINE_AA, _SHIFT)
        f = m.astype(np.float32) / 255.0
        if blur_m > 0:
            f = cv2.GaussianBlur(f, (0, 0), blur_m / self.t)
        return f

    def blend_layer(self, layer: np.ndarray, rgb: Sequence[float], alpha: float = 1.0, within=None):
        a = layer * alpha
        if within is not None:
            a = a * within
        self.rgb = self.rgb * (1 - a[..., None]) + _c(rgb) * a[..., None]

    def dots(self, centres: np.ndarray, radii: np.ndarray, rgb, alpha: float, within: np.ndarray):
        lay = np.zeros((self.h, self.w), np.uint8)
        for (x, y), r in zip(centres, radii, strict=True):
            c = np.round(self.px(np.array([x, y])) * _ONE).astype(int)
            cv2.circle(
                lay,
                (int(c[0]), int(c[1])),
                max(1, int(r / self.t * _ONE)),
                255,
                -1,
                cv2.LINE_AA,
                _SHIFT,
            )
        self.blend_layer(lay.astype(np.float32) / 255.0, rgb, alpha, within.astype(np.float32))


class _Build:
    def __init__(self, kind: ObjectKind, colour: str, variant: int) -> None:
        self.kind = kind
        self.colour = colour
        self.variant = variant
        self.rgb = _c(kind.rgb(colour)) / 255.0
        self.L = kind.nominal_length
        self.rng = np.random.default_rng(stable_seed("geometry", kind.name, colour, variant))
        self.drafts: list[_PartDraft] = []
        self.cv: _Canvas | None = None

    def part(
        self,
        name: str,
        polys: Sequence[Poly],
        holes: Sequence[Poly] = (),
        material: Material | None = None,
        union: bool = False,
    ) -> None:
        """Declare part ``name``; ``union`` when its polygons overlap (leaves, loops + shanks)."""
        spec = self.kind.part(name)
        self.drafts.append(
            _PartDraft(
                spec,
                [np.asarray(p, float) for p in polys],
                [np.asarray(h, float) for h in holes],
                material or Material(),
                union,
            )
        )

    def canvas(self) -> _Canvas:
        pts = np.concatenate([p for d in self.drafts for p in d.polys])
        pad = 6 * TEXEL
        cv = _Canvas(pts.min(0) - pad, pts.max(0) + pad, self.rng)
        for d in self.drafts:
            cv.m[d.spec.name] = cv.raster(d.polys, d.holes) > 0
        self.cv = cv
        return cv


def _contours_from_mask(mask: np.ndarray, cv: _Canvas, scale: int) -> tuple[Poly, ...]:
    """Even-odd contours (outer boundaries and holes) of a raster, back in metres."""
    cs, _ = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_NONE)
    out = []
    for c in cs:
        c = c.reshape(-1, 2).astype(np.float32)
        if len(c) < 6:
            continue
        k = 5  # circular moving average removes the raster staircase
        pad = np.concatenate([c[-k:], c, c[:k]])
        ker = np.ones(2 * k + 1, np.float32) / (2 * k + 1)
        sm = np.stack([np.convolve(pad[:, i], ker, "valid") for i in (0, 1)], 1)
        ap = cv2.approxPolyDP(sm.reshape(-1, 1, 2), 0.35, True).reshape(-1, 2)
        if len(ap) < 3:
            continue
        out.append(ap.astype(np.float64) / scale * cv.t + (cv.x0, cv.y0))
    return tuple(out)


def _finish(b: _Build) -> Geometry:
    cv = b.cv
    assert cv is not None, "builder must call canvas() and paint"
    up = 2
    sil_hi = np.zeros((cv.h * up, cv.w * up), np.uint8)
    parts_contours: list[tuple[Poly, ...]] = []
    for d in b.drafts:
        if d.union or len(d.polys) > 1 and d.holes:
            m = cv.raster(d.polys, d.holes, scale=up)
            parts_contours.append(_contours_from_mask(m, cv, up))
            sil_hi |= m
        else:
            parts_contours.append(tuple(d.polys) + tuple(d.holes))
            sil_hi |= cv.raster(d.polys, d.holes, scale=up)
    sil = _contours_from_mask(sil_hi, cv, up)
    # Centroid of the silhouette becomes the object origin (centre of mass for the simulator).
    ys, xs = np.nonzero(sil_hi)
    centre = np.array([xs.mean(), ys.mean()]) / up * cv.t + (cv.x0, cv.y0)
    area = float(len(xs)) * (cv.t / up) ** 2
    parts = tuple(
        Part(d.spec, tuple(np.ascontiguousarray(p - centre) for p in cs), d.material)
        for d, cs in zip(b.drafts, parts_contours, strict=True)
    )
    sil = tuple(np.ascontiguousarray(p - centre) for p in sil)
    radius = float(max(np.linalg.norm(p, axis=1).max() for part in parts for p in part.contours))
    # Push colours past the silhouette so bilinear sampling at the edge never picks up black.
    painted = np.zeros((cv.h, cv.w), bool)
    for mk in cv.m.values():
        painted |= mk
    inside = painted.astype(np.float32)
    rgb = cv.rgb * inside[..., None]
    for sigma in (2.0, 6.0):
        num = cv2.GaussianBlur(rgb, (0, 0), sigma)
        den = cv2.GaussianBlur(inside, (0, 0), sigma)[..., None]
        fillv = num / np.maximum(den, 1e-4)
        rgb = np.where(inside[..., None] > 0, rgb, np.where(den > 1e-3, fillv, rgb))
        inside = np.maximum(inside, (den[..., 0] > 1e-3).astype(np.float32))
    sprite = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
    sprite.setflags(write=False)
    s = 1.0 / cv.t
    m = np.array(
        [[s, 0, (centre[0] - cv.x0) * s], [0, s, (centre[1] - cv.y0) * s], [0, 0, 1]], np.float64
    )
    return Geometry(
        kind=b.kind.name,
        colour=b.colour,
        variant=b.variant,
        parts=parts,
        silhouette=sil,
        sprite=sprite,
        sprite_from_object=m,
        radius=radius,
        height=b.kind.height,
        area=area,
    )


# --------------------------------------------------------------------------------------------
# surface finishes shared by several families


def _wood_field(cv: _Canvas, scale: float = 1.0) -> np.ndarray:
    """Wood grain along x in 0..1 (for handles, spoons, hammer shafts)."""
    warp = cv.noise(0.01 * scale, octaves=2, anisotropy=6.0)
    rings = 0.5 + 0.5 * np.sin((cv.Y / (0.0018 * scale) + 2.5 * warp) * 2 * np.pi / 3)
    grain = cv.noise(0.0008, octaves=2, anisotropy=20.0)
    return np.clip(0.45 + 0.35 * rings**2 + 0.15 * grain, 0, 1)


def _paint_wood(cv: _Canvas, mask: np.ndarray, rgb: np.ndarray) -> None:
    f = _wood_field(cv)
    cv.fill(mask, rgb * 1.08)
    cv.mix(mask, rgb * 0.62, f * 0.8)


def _paint_steel(cv: _Canvas, mask: np.ndarray, base=(0.72, 0.74, 0.77)) -> None:
    cv.fill(mask, base)
    cv.mul(mask, 1 + 0.05 * cv.noise(0.002, octaves=2, anisotropy=30.0))
    cv.mul(mask, 1 + 0.07 * cv.noise(0.03, octaves=2))
