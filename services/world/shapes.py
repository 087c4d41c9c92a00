"""Top-down geometry and albedo of every object kind, in the object's own metric frame.

An object is a stack of named parts, each a set of polygons (metres, object frame, scale 1, long
axis along +x, origin at the silhouette's centroid). The renderer transforms these polygons
straight into camera pixels, so colour, alpha and the part masks all come from the same geometry
at any pose and scale. Surface detail (streaks, specks, seams, wood grain, brushed steel) is
painted once into a cached albedo *sprite* in the same frame and warped per frame; shading and
shadows are computed at render time from the scene's light, so they stay consistent with the
world when the camera moves.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from services.world.catalogue import ObjectKind, PartSpec, get_kind
from services.world.textures import fbm, stable_seed

#: Sprite texel (m): 0.4 mm keeps a 224 px close-up of an apple sharp and sprites small.
TEXEL = 0.0004
#: Shape/texture variants per (kind, colour); a scene object's ``variant`` is taken modulo this.
N_VARIANTS = 6
_SHIFT = 3  # fixed-point bits for sub-pixel polygon rasterisation
_ONE = 1 << _SHIFT

Poly = np.ndarray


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


# --------------------------------------------------------------------------------------------
# polygon helpers (metres)


def circle(cx: float, cy: float, r: float, n: int = 96) -> Poly:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1)


def ellipse(cx: float, cy: float, a: float, b: float, rot: float = 0.0, n: int = 96) -> Poly:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    p = np.stack([a * np.cos(t), b * np.sin(t)], 1)
    return rotate(p, rot) + (cx, cy)


def radial(fn: Callable[[np.ndarray], np.ndarray], n: int = 180, c=(0.0, 0.0)) -> Poly:
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = fn(a)
    return np.stack([c[0] + r * np.cos(a), c[1] + r * np.sin(a)], 1)


def rotate(p: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return p @ np.array([[c, s], [-s, c]])


def _normals(spine: np.ndarray) -> np.ndarray:
    d = np.gradient(spine, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return np.stack([-d[:, 1], d[:, 0]], 1)


def ribbon(spine: np.ndarray, hw: np.ndarray | float, hw_right: np.ndarray | None = None) -> Poly:
    """A band of half-width ``hw`` (left) / ``hw_right`` around a polyline: a closed polygon."""
    hw = np.broadcast_to(np.asarray(hw, float), (len(spine),))
    hr = hw if hw_right is None else np.broadcast_to(np.asarray(hw_right, float), (len(spine),))
    n = _normals(spine)
    left = spine + n * hw[:, None]
    right = spine - n * hr[:, None]
    return np.concatenate([left, right[::-1]])


def capped_ribbon(spine: np.ndarray, hw: np.ndarray, start_cap: bool, end_cap: bool) -> Poly:
    """A ribbon with round caps (semicircles of the end half-widths) where asked."""
    n = _normals(spine)
    left = spine + n * hw[:, None]
    right = spine - n * hw[:, None]
    out = [left]
    if end_cap:
        d = spine[-1] - spine[-2]
        base = math.atan2(d[1], d[0])
        a = np.linspace(base + np.pi / 2, base - np.pi / 2, 16)[1:-1]
        out.append(spine[-1] + hw[-1] * np.stack([np.cos(a), np.sin(a)], 1))
    out.append(right[::-1])
    if start_cap:
        d = spine[1] - spine[0]
        base = math.atan2(d[1], d[0])
        a = np.linspace(base - np.pi / 2, base - 3 * np.pi / 2, 16)[1:-1]
        out.append(spine[0] + hw[0] * np.stack([np.cos(a), np.sin(a)], 1))
    return np.concatenate(out)


def rounded_box(x0: float, x1: float, y0: float, y1: float, r: float, n: int = 8) -> Poly:
    r = min(r, (x1 - x0) / 2, (y1 - y0) / 2)
    pts = []
    for cx, cy, a0 in (
        (x1 - r, y1 - r, 0.0),
        (x0 + r, y1 - r, np.pi / 2),
        (x0 + r, y0 + r, np.pi),
        (x1 - r, y0 + r, 1.5 * np.pi),
    ):
        a = np.linspace(a0, a0 + np.pi / 2, n)
        pts.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a)], 1))
    return np.concatenate(pts)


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
# the kinds


def _apple(b: _Build) -> None:
    rng, R = b.rng, b.L / 2
    ph = rng.uniform(0, 2 * np.pi, 3)
    body = radial(
        lambda a: (
            R
            * (
                1
                + 0.014 * np.cos(5 * a + ph[0])
                + 0.012 * np.cos(3 * a + ph[1])
                + 0.01 * np.cos(2 * a + ph[2])
            )
            / 1.02
        )
    )
    cav = rng.normal(0, 0.05 * R, 2)
    ang = rng.uniform(0, 2 * np.pi)
    s = np.linspace(0, 1, 24)[:, None]
    d = np.array([math.cos(ang), math.sin(ang)])
    nrm = np.array([-d[1], d[0]])
    slen = R * rng.uniform(0.32, 0.45)
    spine = cav + d * s * slen + nrm * (0.12 * slen * s**2)
    stem = capped_ribbon(spine, np.linspace(0.045, 0.034, 24) * R, False, True)
    stem_parts = [stem]
    leaf = None
    if rng.random() < 0.35:
        la = ang + rng.choice([-1, 1]) * rng.uniform(0.4, 0.9)
        ll, lw = R * rng.uniform(0.6, 0.8), R * rng.uniform(0.22, 0.3)
        t = np.linspace(0, 1, 40)
        half = lw * np.sin(np.pi * t) ** 0.8 * (1 - 0.3 * t)
        pts = np.concatenate([np.stack([t * ll, half], 1), np.stack([t * ll, -half], 1)[::-1]])
        leaf = rotate(pts, la) + spine[-4]
        stem_parts.append(leaf)
    b.part("body", [body], material=Material(relief=1.0, gloss=0.55, shininess=32))
    b.part("stem", stem_parts, material=Material(relief=0.6, gloss=0.1, shininess=8), union=True)
    cv = b.canvas()
    mb, ms = cv.m["body"], cv.m["stem"]
    cv.fill(mb, b.rgb)
    rx, ry = cv.X - cav[0], cv.Y - cav[1]
    r = np.hypot(rx, ry) / R
    phi = np.arctan2(ry, rx)
    # Streaks radiate from the stem: angular noise, broken up along the radius by 2-D noise.
    bins = 540
    streak1d = fbm((1, bins), 1.6, rng, octaves=2)[0]
    u = (phi + np.pi) / (2 * np.pi) * (bins - 1)
    streak = np.interp(u, np.arange(bins), streak1d).astype(np.float32)
    streak *= np.clip(0.6 + 0.6 * cv.noise(0.15 * R, octaves=2), 0, 1.2)
    streak *= _smooth(r, 0.08, 0.35)
    low = cv.noise(0.6 * R, octaves=3)
    if b.colour == "red":
        yellow = _c((0.85, 0.66, 0.26))
        cv.mix(mb, b.rgb * 0.66, np.clip(0.45 + 0.3 * low, 0, 1))
        patch = np.clip(0.45 * (low - 0.7), 0, 0.7) * _smooth(r, 0.15, 0.5)
        cv.mix(mb, yellow, np.clip(patch + 0.1 * np.clip(streak, 0, 2) * (0.3 + patch), 0, 1))
        cv.mul(mb, 1 + 0.05 * streak)
    else:
        blush = _c((0.75, 0.35, 0.15)) if b.colour == "yellow" else _c((0.8, 0.72, 0.25))
        cv.mix(mb, blush, np.clip(0.25 * (low - 0.3), 0, 0.4))
        cv.mul(mb, 1 + 0.035 * streak)
    # Lenticels: tiny pale dots.
    n = 160
    rr = R * np.sqrt(rng.uniform(0.02, 0.9, n))
    aa = rng.uniform(0, 2 * np.pi, n)
    cts = cav + np.stack([rr * np.cos(aa), rr * np.sin(aa)], 1)
    cv.dots(cts, rng.uniform(0.00012, 0.00025, n), (0.92, 0.86, 0.6), 0.3, mb)
    # Stem cavity: darker, brownish-green dimple.
    cv.mul(mb, 1 - 0.45 * np.exp(-((r / 0.22) ** 2)))
    cv.mix(mb, (0.45, 0.42, 0.18), 0.55 * np.exp(-((r / 0.11) ** 2)))
    # Stem and leaf.
    sl = np.clip(np.hypot(cv.X - cav[0], cv.Y - cav[1]) / slen, 0, 1)
    cv.fill(ms, (0.36, 0.24, 0.12))
    cv.mix(ms, (0.55, 0.45, 0.25), 0.5 * sl)
    if leaf is not None:
        ml = cv.raster([leaf]) > 0
        cv.fill(ml, (0.24, 0.48, 0.14))
        cv.mul(ml, 1 + 0.08 * cv.noise(0.004))
        mid = cv.stroke_layer(np.stack([spine[-4], leaf[len(leaf) // 2 - 1]]), 0.0006)
        cv.blend_layer(mid, (0.45, 0.62, 0.3), 0.8, ml.astype(np.float32))


def _pepper(b: _Build) -> None:
    rng, R = b.rng, b.L / 2
    nl = int(rng.choice([3, 4, 4, 4]))
    ph = rng.uniform(0, 2 * np.pi, 2)
    body = radial(
        lambda a: (
            R * (1 + 0.075 * np.cos(nl * a + ph[0]) + 0.02 * np.cos((nl + 1) * a + ph[1])) / 1.08
        ),
        n=200,
    )
    rc = 0.3 * R
    kpts = int(rng.choice([5, 6]))
    php = rng.uniform(0, 2 * np.pi)
    calyx = radial(lambda a: rc * (0.72 + 0.28 * np.cos(kpts * a + php) ** 2), n=120)
    ang = rng.uniform(0, 2 * np.pi)
    d = np.array([math.cos(ang), math.sin(ang)])
    s = np.linspace(0, 1, 20)[:, None]
    spine = d * s * R * rng.uniform(0.32, 0.42) + np.array([-d[1], d[0]]) * 0.1 * R * s**2
    stalk = capped_ribbon(spine, np.full(20, 0.085 * R), False, True)
    b.part("body", [body], material=Material(relief=0.9, gloss=0.75, shininess=40))
    b.part(
        "stem", [calyx, stalk], material=Material(relief=0.7, gloss=0.3, shininess=16), union=True
    )
    cv = b.canvas()
    mb, ms = cv.m["body"], cv.m["stem"]
    cv.fill(mb, b.rgb)
    r = np.hypot(cv.X, cv.Y) / R
    phi = np.arctan2(cv.Y, cv.X)
    low = cv.noise(0.5 * R)
    cv.mul(mb, 1 + 0.07 * low)
    for k in range(nl):
        va = (np.pi - ph[0] + 2 * np.pi * k) / nl
        dang = np.angle(np.exp(1j * (phi - va)))
        cv.mul(mb, 1 - 0.28 * np.exp(-((dang * r / 0.07) ** 2)) * _smooth(r, 0.25, 0.6))
    cv.mul(mb, 1 - 0.35 * np.exp(-(((r - 0.34) / 0.09) ** 2)))
    cv.fill(ms, (0.16, 0.34, 0.1))
    cv.mul(ms, 1 + 0.12 * cv.noise(0.003))
    ml = cv.raster([stalk]) > 0
    cv.fill(ml, (0.3, 0.5, 0.16))
    tip = np.clip(((cv.X * d[0] + cv.Y * d[1]) / (R * 0.4)), 0, 1)
    cv.mix(ml, (0.62, 0.66, 0.38), _smooth(tip, 0.75, 0.95))


def _lemon(b: _Build) -> None:
    rng = b.rng
    a = 1.0
    bb = rng.uniform(0.68, 0.76)
    t = np.linspace(-np.pi, np.pi, 220, endpoint=False)
    bump = 0.16 * np.exp(-((t / 0.16) ** 2)) + 0.07 * np.exp(-(((np.abs(t) - np.pi) / 0.22) ** 2))
    pts = np.stack([a * np.cos(t) * (1 + bump), bb * np.sin(t) * (1 + 0.04 * np.cos(2 * t))], 1)
    pts *= (b.L / 2) / np.abs(pts[:, 0]).max()
    hx = b.L / 2
    b.part("body", [pts], material=Material(relief=1.0, gloss=0.4, shininess=26))
    cv = b.canvas()
    mb = cv.m["body"]
    cv.fill(mb, b.rgb)
    pores = cv.noise(0.0005, octaves=1)
    cv.mul(mb, 1 - 0.12 * np.clip(pores - 0.6, 0, 2))
    cv.mul(mb, 1 + 0.03 * cv.noise(0.002, octaves=2))
    cv.mul(mb, 1 + 0.05 * cv.noise(0.02))
    ends = np.exp(-(((np.abs(cv.X) - hx) / (0.25 * hx)) ** 2))
    cv.mix(mb, (0.72, 0.74, 0.2), 0.35 * ends)
    scar = np.hypot(cv.X + hx * 0.97, cv.Y) / (0.05 * hx)
    cv.mix(mb, (0.45, 0.4, 0.15), 0.8 * np.exp(-(scar**2)))


def _tennis_ball(b: _Build) -> None:
    rng, R = b.rng, b.L / 2
    b.part("ball", [circle(0, 0, R, 160)], material=Material(relief=1.0, gloss=0.06, shininess=6))
    cv = b.canvas()
    mb = cv.m["ball"]
    cv.fill(mb, b.rgb)
    cv.mul(mb, 1 + 0.08 * cv.noise(0.0006, octaves=2) + 0.04 * cv.noise(0.006))
    # The seam: the classic curve on the unit sphere, randomly rotated, visible half projected.
    aa, bb = 0.62, 0.38
    th = np.linspace(0, 2 * np.pi, 600)
    p = np.stack(
        [
            aa * np.cos(th) + bb * np.cos(3 * th),
            aa * np.sin(th) - bb * np.sin(3 * th),
            2 * np.sqrt(aa * bb) * np.sin(2 * th),
        ],
        1,
    )
    q, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    p = p @ q.T
    vis = p[:, 2] > 0.05
    runs, cur = [], []
    for i in range(len(p)):
        if vis[i]:
            cur.append(p[i, :2] * R * 0.985)
        elif cur:
            runs.append(np.array(cur))
            cur = []
    if cur:
        runs.append(np.array(cur))
    within = mb.astype(np.float32)
    for run in runs:
        if len(run) < 2:
            continue
        cv.blend_layer(
            cv.stroke_layer(run, 0.17 * R, blur_m=0.0008), (0.5, 0.56, 0.12), 0.35, within
        )
        cv.blend_layer(
            cv.stroke_layer(run, 0.085 * R, blur_m=0.0002), (0.94, 0.94, 0.86), 0.95, within
        )


def _arc_spine(chord: float, span: float, n: int) -> tuple[np.ndarray, float, np.ndarray]:
    rc = chord / (2 * math.sin(span / 2))
    ang = np.linspace(np.pi / 2 + span / 2, np.pi / 2 - span / 2, n)
    centre = np.array([0.0, -rc * math.cos(span / 2)])
    sp = centre + rc * np.stack([np.cos(ang), np.sin(ang)], 1)
    return sp, rc, centre


def _banana(b: _Build) -> None:
    rng, L = b.rng, b.L
    span = rng.uniform(0.9, 1.3)
    chord = 0.84 * L
    n = 120
    sp, rc, ctr = _arc_spine(chord, span, n)
    s = np.linspace(0, 1, n)
    W = 0.105 * L
    hw = W * (0.2 + 0.8 * np.sin(np.pi * np.clip(s * 0.95 + 0.02, 0, 1)) ** 0.62)
    hw[-12:] = np.maximum(hw[-12:], 0.16 * W)
    body = capped_ribbon(sp, hw * 1.0, False, True)
    tang = sp[0] - sp[1]
    tang /= np.linalg.norm(tang)
    nrm = np.array([-tang[1], tang[0]])
    bend = rng.uniform(-0.25, 0.25)
    ss = np.linspace(0, 1, 24)[:, None]
    stem_sp = sp[3] + tang * ss * 0.15 * L + nrm * bend * 0.03 * L * ss**2
    shw = W * (0.17 + 0.05 * np.linspace(0, 1, 24) ** 6)
    stem = capped_ribbon(stem_sp, shw, False, True)
    b.part("body", [body], material=Material(relief=0.9, gloss=0.3, shininess=18))
    b.part("stem", [stem], material=Material(relief=0.7, gloss=0.1, shininess=8))
    cv = b.canvas()
    mb, ms = cv.m["body"], cv.m["stem"]
    # Spine coordinates of every texel: along (s) and across (d in -1..1).
    rx, ry = cv.X - ctr[0], cv.Y - ctr[1]
    ang = np.arctan2(ry, rx)
    sc = np.clip((np.pi / 2 + span / 2 - ang) / span, 0, 1)
    hws = np.interp(sc, s, hw)
    dc = (np.hypot(rx, ry) - rc) / hws
    ripe = b.colour == "yellow"
    cv.fill(mb, b.rgb)
    cv.mul(mb, 1 + 0.05 * cv.noise(0.01, anisotropy=5.0))
    for dk in (-0.55, 0.0, 0.55):
        cv.mul(mb, 1 - 0.09 * np.exp(-(((dc - dk) / 0.08) ** 2)))
    cv.mix(mb, (0.55, 0.6, 0.2), 0.55 * (1 - _smooth(sc, 0.0, 0.16)))
    cv.mix(mb, (0.5, 0.52, 0.16), 0.3 * _smooth(np.abs(dc), 0.75, 1.0))
    # Blossom tip: a dark nub.
    tipd = np.hypot(cv.X - sp[-1, 0], cv.Y - sp[-1, 1]) / (0.6 * hw[-1])
    cv.mix(mb, (0.22, 0.16, 0.07), np.exp(-(tipd**4)))
    # Sugar spots and bruises.
    nsp = int(rng.integers(15, 60)) if ripe else int(rng.integers(0, 6))
    spots = np.zeros((cv.h, cv.w), np.uint8)
    nr = _normals(sp)
    for _ in range(nsp):
        si, di = rng.uniform(0.12, 0.95), rng.uniform(-0.8, 0.8)
        k = int(si * (n - 1))
        c = cv.px(sp[k] + nr[k] * di * hw[k])
        tang = sp[min(k + 1, n - 1)] - sp[max(k - 1, 0)]
        axes = (rng.uniform(4e-4, 1.6e-3) / cv.t, rng.uniform(3e-4, 9e-4) / cv.t)
        cv2.ellipse(
            spots,
            (
                (float(c[0]), float(c[1])),
                (2 * axes[0], 2 * axes[1]),
                math.degrees(math.atan2(tang[1], tang[0])),
            ),
            int(rng.uniform(0.4, 0.85) * 255),
            -1,
            cv2.LINE_AA,
        )
    lay = cv2.GaussianBlur(spots.astype(np.float32) / 255.0, (0, 0), 2e-4 / cv.t)
    cv.blend_layer(lay, (0.35, 0.24, 0.08), 1.0, mb.astype(np.float32))
    if ripe:
        bruise = np.clip(cv.noise(0.02) - 1.0, 0, 1)
        cv.mix(mb, (0.55, 0.4, 0.12), 0.35 * bruise)
    cv.fill(ms, (0.5, 0.5, 0.22) if ripe else (0.4, 0.5, 0.2))
    cv.mul(ms, 1 + 0.1 * cv.noise(0.002, anisotropy=4.0))
    end = np.hypot(cv.X - stem_sp[-1, 0], cv.Y - stem_sp[-1, 1]) / (0.02 * L)
    cv.mix(ms, (0.25, 0.2, 0.1), np.exp(-(end**2)))


def _carrot(b: _Build) -> None:
    rng, L = b.rng, b.L
    trimmed = rng.random() < 0.35
    lr = (0.86 if trimmed else 0.7) * L
    n = 100
    s = np.linspace(0, 1, n)
    x = s * lr
    curv = rng.uniform(-0.25, 0.25)
    y = curv * 0.1 * lr * (s**2)
    spine = np.stack([x, y], 1)
    wc = 0.075 * L
    hw = wc * np.sqrt(np.clip(s / 0.035, 0, 1)) * (1 - s) ** 0.85 + 0.003 * wc
    hw *= 1 + 0.03 * np.sin(s * 23 + rng.uniform(0, 6))
    root = capped_ribbon(spine, hw, False, False)
    leaves = []
    k = int(rng.integers(3, 5)) if trimmed else int(rng.integers(4, 8))
    angs = np.linspace(-0.55, 0.55, k) + rng.normal(0, 0.08, k)
    for a in angs:
        ln = (rng.uniform(0.03, 0.055) * L / 0.2) if trimmed else rng.uniform(0.55, 1.0) * (L - lr)
        ss = np.linspace(0, 1, 20)[:, None]
        d = np.array([-math.cos(a), math.sin(a)])
        nrm = np.array([-d[1], d[0]])
        sp = np.array([0.01 * L, 0]) + d * ss * ln + nrm * rng.normal(0, 0.08) * ln * ss**2
        w0 = (0.0032 if trimmed else 0.0016) * L / 0.2
        leaves.append(capped_ribbon(sp, np.linspace(w0, w0 * 0.6, 20), False, True))
        if not trimmed:
            for j, t in enumerate(np.linspace(0.35, 0.95, 6)):
                p = sp[int(t * 19)]
                side = 1 if j % 2 else -1
                la = math.atan2(d[1], d[0]) + side * rng.uniform(0.6, 1.0)
                lw = rng.uniform(0.010, 0.016) * L / 0.2
                leaves.append(
                    ellipse(
                        *(p + lw * 0.45 * np.array([math.cos(la), math.sin(la)])),
                        lw * 0.5,
                        lw * 0.17,
                        la,
                        20,
                    )
                )
    b.part("leaves", leaves, material=Material(relief=0.5, gloss=0.15, shininess=10), union=True)
    b.part("body", [root], material=Material(relief=0.9, gloss=0.22, shininess=14))
    cv = b.canvas()
    ml, mb = cv.m["leaves"], cv.m["body"]
    cv.fill(ml, (0.24, 0.46, 0.12) if not trimmed else (0.36, 0.5, 0.2))
    cv.mul(ml, 1 + 0.15 * cv.noise(0.003))
    sc = np.clip(cv.X / lr, 0, 1)
    hws = np.interp(sc, s, hw)
    dc = (cv.Y - np.interp(cv.X, x, y)) / np.maximum(hws, 1e-6)
    cv.fill(mb, b.rgb)
    cv.mul(mb, 1 + 0.07 * cv.noise(0.004, anisotropy=6.0))
    for si in rng.uniform(0.05, 0.95, int(rng.integers(14, 26))):
        span = rng.uniform(0.2, 0.8)
        off = rng.uniform(-0.5, 0.5)
        ring = np.exp(-(((sc - si) * lr / 0.0006) ** 2)) * (np.abs(dc - off) < span)
        cv.mul(mb, 1 - 0.3 * ring)
    cv.mix(mb, (0.45, 0.35, 0.12), 0.6 * (1 - _smooth(sc, 0.0, 0.05)))
    cv.mix(mb, (0.95, 0.62, 0.3), 0.25 * _smooth(sc, 0.75, 1.0))


def _marker(b: _Build) -> None:
    rng, L = b.rng, b.L
    r = 0.0078
    rcap = 0.0086
    clen = 0.046
    xc = L / 2 - clen
    barrel = rounded_box(-L / 2, xc + 0.004, -r, r, 0.0035)
    cap = rounded_box(xc, L / 2, -rcap, rcap, 0.006)
    clip = rounded_box(xc - 0.004, L / 2 - 0.008, -0.0023, 0.0023, 0.0015)
    b.part("barrel", [barrel], material=Material(relief=1.0, gloss=0.45, shininess=40))
    b.part("cap", [cap, clip], material=Material(relief=1.0, gloss=0.55, shininess=40), union=True)
    cv = b.canvas()
    mb, mc = cv.m["barrel"], cv.m["cap"]
    white_barrel = rng.random() < 0.5
    col = b.rgb
    if white_barrel:
        cv.fill(mb, (0.9, 0.9, 0.88))
    else:
        cv.fill(mb, col * 0.92)
    # Printed label band with "text" marks, and a coloured end plug.
    lx0, lx1 = -L / 2 + 0.02, xc - 0.012
    band = mb & (lx0 < cv.X) & (lx1 > cv.X) & (np.abs(cv.Y) < r * 0.75)
    cv.fill(band, col if white_barrel else (0.93, 0.93, 0.9))
    txt = (0.95, 0.95, 0.95) if white_barrel else (0.15, 0.15, 0.15)
    xs = lx0 + 0.004
    while xs < lx1 - 0.004:
        wch = rng.uniform(0.0012, 0.0025)
        hch = rng.uniform(0.0025, 0.004)
        glyph = (xs < cv.X) & (xs + wch > cv.X) & (np.abs(cv.Y) < hch / 2) & band
        cv.mix(glyph, txt, 0.85)
        xs += wch + rng.uniform(0.0005, 0.0012) + (0.003 if rng.random() < 0.15 else 0)
    plug = mb & (cv.X < -L / 2 + 0.006)
    cv.fill(plug, col * 0.8)
    cv.fill(mc, col)
    cv.mul(mc, 1 + 0.03 * cv.noise(0.004))
    lip = mc & (xc < cv.X) & (xc + 0.0018 > cv.X)
    cv.mul(lip, 0.72)
    mclip = cv.raster([clip]) > 0
    cv.mul(mclip, 0.82)
    edge = cv.stroke_layer(np.array([[xc - 0.003, 0.0], [L / 2 - 0.009, 0.0]]), 0.0008)
    cv.blend_layer(edge, (1.0, 1.0, 1.0), 0.25, mclip.astype(np.float32))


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


def _knife(b: _Build) -> None:
    rng, L = b.rng, b.L
    lb = 0.53 * L
    lh = L - lb
    hb = 0.012 * L / 0.215 * rng.uniform(0.9, 1.15)
    x = np.linspace(-0.004, lb, 80)
    u_top = np.clip((x - 0.72 * lb) / (0.28 * lb), 0, 1)
    top = hb - (hb - 0.0015) * u_top**2
    u_bot = np.clip((x - 0.5 * lb) / (0.5 * lb), 0, 1)
    bot = -0.95 * hb * np.sqrt(np.clip(1 - u_bot**2, 0, 1)) * (1 - 0.0 * u_bot) + 0.0015 * u_bot
    blade = np.concatenate([np.stack([x, top], 1), np.stack([x, bot], 1)[::-1]])
    hx = np.linspace(-0.011, -lh, 50)
    uh = (hx + 0.011) / (-lh + 0.011)
    hhw = (0.0092 + 0.0018 * np.sin(np.pi * uh) ** 1.5 + 0.0008 * uh) * L / 0.215
    handle = capped_ribbon(np.stack([hx, np.full_like(hx, -0.001)], 1), hhw, False, True)
    bolster = rounded_box(-0.013, 0.001, -0.0112, 0.0112, 0.003)
    b.part("blade", [blade], material=Material(relief=0.06, gloss=0.9, shininess=60, metal=True))
    b.part(
        "handle",
        [handle, bolster],
        material=Material(relief=0.6, gloss=0.35, shininess=20),
        union=True,
    )
    cv = b.canvas()
    mbl, mh = cv.m["blade"], cv.m["handle"]
    _paint_steel(cv, mbl)
    botc = np.interp(cv.X, x, bot)
    topc = np.interp(cv.X, x, top)
    dist_edge = cv.Y - botc
    cv.mix(mbl, (0.86, 0.87, 0.9), 0.6 * (1 - _smooth(dist_edge, 0.0015, 0.0045)))
    cv.mix(mbl, (0.97, 0.97, 1.0), 0.6 * (1 - _smooth(dist_edge, 0.0, 0.0008)))
    cv.mul(mbl, 1 - 0.2 * (1 - _smooth(topc - cv.Y, 0.0, 0.0009)))
    if b.colour == "wooden":
        _paint_wood(cv, mh, b.rgb)
    else:
        cv.fill(mh, b.rgb)
        cv.mul(mh, 1 + 0.04 * cv.noise(0.003))
    mbo = cv.raster([bolster]) > 0
    _paint_steel(cv, mbo, (0.66, 0.67, 0.7))
    for xr in np.linspace(-0.028, -lh + 0.02, 3):
        ring = cv.layer([circle(xr, -0.001, 0.0022, 24)])
        cv.blend_layer(ring, (0.55, 0.55, 0.57), 1.0, mh.astype(np.float32))
        cv.blend_layer(
            cv.layer([circle(xr, -0.001, 0.0016, 24)]),
            (0.85, 0.85, 0.87),
            1.0,
            mh.astype(np.float32),
        )


def _mug(b: _Build) -> None:
    rng, L = b.rng, b.L
    R = rng.uniform(0.325, 0.355) * L
    reach = L - 2 * R
    # From above a mug's handle loop is seen edge-on: a solid rounded bar sticking out.
    hx = np.linspace(0.8 * R, R + reach - 0.0055 * L / 0.1175, 30)
    hw = np.linspace(0.0068, 0.0056, 30) * L / 0.1175 * rng.uniform(0.85, 1.15)
    handle = capped_ribbon(np.stack([hx, np.zeros_like(hx)], 1), hw, False, True)
    body = circle(0, 0, R, 160)
    b.part("handle", [handle], material=Material(relief=0.9, gloss=0.6, shininess=40))
    # Seen from above the body is a rim around a hollow: concave relief lights the inner wall
    # facing the lamp and shades the near one.
    b.part("body", [body], material=Material(relief=-0.3, gloss=0.6, shininess=50))
    cv = b.canvas()
    mh, mb = cv.m["handle"], cv.m["body"]
    cv.fill(mh, b.rgb)
    cv.mul(mh, 1 - 0.12 * np.exp(-((cv.Y / (0.0012 * L / 0.1175)) ** 2)))
    r = np.hypot(cv.X, cv.Y)
    rim = 0.0045 * L / 0.1175
    cv.fill(mb, b.rgb)
    inner = mb & (r < R - rim)
    glaze = b.rgb if b.colour == "white" or rng.random() < 0.5 else _c((0.86, 0.85, 0.82))
    cv.fill(inner, glaze)
    depth = (R - rim - r) / (R - rim)
    cv.mul(inner, 0.45 + 0.35 * _smooth(depth, 0.0, 0.6))
    cv.mul(mb, 1 - 0.3 * np.exp(-(((r - (R - rim)) / 0.0009) ** 2)))
    cv.mix(mb, (1.0, 1.0, 1.0), 0.3 * np.exp(-(((r - (R - rim * 0.5)) / 0.0008) ** 2)))
    if rng.random() < 0.3:  # some coffee left in it
        coffee = mb & (r < R - rim - 0.003)
        cv.fill(coffee, (0.2, 0.11, 0.05))
        cv.mul(coffee, 1 + 0.08 * cv.noise(0.01))
        cv.mix(coffee, (0.45, 0.3, 0.18), 0.5 * np.exp(-(((r - (R - rim - 0.0035)) / 0.001) ** 2)))


def _spoon(b: _Build) -> None:
    rng, L = b.rng, b.L
    a = 0.165 * L
    bw = 0.112 * L * rng.uniform(0.92, 1.08)
    bx = L / 2 - a
    t = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    bowl = np.stack([bx + a * np.cos(t), bw * np.sin(t) * (1 + 0.13 * np.cos(t))], 1)
    hx = np.linspace(bx - a * 0.8, -L / 2 + 0.0075 * L / 0.18, 60)
    uh = (hx - hx[0]) / (hx[-1] - hx[0])
    hhw = (0.0032 + 0.0048 * _smooth(uh, 0.0, 0.75)) * L / 0.18
    handle = capped_ribbon(np.stack([hx, np.zeros_like(hx)], 1), hhw, False, True)
    metal = b.colour == "silver"
    b.part(
        "handle",
        [handle],
        material=Material(
            relief=0.3, gloss=0.75 if metal else 0.2, shininess=50 if metal else 12, metal=metal
        ),
    )
    b.part(
        "bowl",
        [bowl],
        material=Material(
            relief=-0.35, gloss=0.85 if metal else 0.25, shininess=50 if metal else 12, metal=metal
        ),
    )
    cv = b.canvas()
    mh, mb = cv.m["handle"], cv.m["bowl"]
    if metal:
        _paint_steel(cv, mh, (0.75, 0.77, 0.8))
        _paint_steel(cv, mb, (0.75, 0.77, 0.8))
    else:
        _paint_wood(cv, mh, b.rgb)
        _paint_wood(cv, mb, b.rgb)
    e = np.hypot((cv.X - bx) / a, cv.Y / bw)
    cv.mul(mb, 0.8 + 0.25 * _smooth(e, 0.55, 0.92))
    cv.mix(mb, (1.0, 1.0, 1.0) if metal else b.rgb * 1.2, 0.3 * np.exp(-(((e - 0.94) / 0.03) ** 2)))


def _hammer(b: _Build) -> None:
    rng, L = b.rng, b.L
    u = L / 0.29
    hwx = 0.013 * u * rng.uniform(0.9, 1.1)
    xh = L / 2 - hwx
    hx = np.linspace(xh, -L / 2 + 0.012 * u, 60)
    uh = (hx - hx[0]) / (hx[-1] - hx[0])
    hhw = (0.0115 + 0.0025 * _smooth(uh, 0.55, 0.95)) * u
    handle = capped_ribbon(np.stack([hx, np.zeros_like(hx)], 1), hhw, False, True)
    face = rounded_box(xh - 0.0125 * u, xh + 0.0125 * u, -0.056 * u, -0.012 * u, 0.003 * u)
    block = rounded_box(xh - hwx, xh + hwx, -0.02 * u, 0.02 * u, 0.002 * u)
    cy = np.linspace(0.018, 0.056, 20) * u
    cw = (0.012 - 0.006 * _smooth((cy / u - 0.018) / 0.038, 0, 1)) * u
    claw_x = xh - 0.003 * u * ((cy / u - 0.018) / 0.038) ** 2
    claw = np.concatenate([np.stack([claw_x + cw, cy], 1), np.stack([claw_x - cw, cy], 1)[::-1]])
    b.part("handle", [handle], material=Material(relief=0.7, gloss=0.3, shininess=16))
    b.part(
        "head",
        [face, block, claw],
        material=Material(relief=0.35, gloss=0.75, shininess=40, metal=True),
        union=True,
    )
    cv = b.canvas()
    mh, mhd = cv.m["handle"], cv.m["head"]
    if b.colour == "wooden":
        _paint_wood(cv, mh, b.rgb)
    else:
        cv.fill(mh, b.rgb)
        cv.mul(mh, 1 + 0.04 * cv.noise(0.004))
        grip = mh & (-L / 2 + 0.11 * u > cv.X)
        cv.fill(grip, (0.12, 0.12, 0.13) if b.colour != "black" else (0.85, 0.7, 0.1))
        ribs = 0.5 + 0.5 * np.sin(cv.X / (0.0025 * u) * 2 * np.pi)
        cv.mul(grip, 0.85 + 0.2 * ribs)
    _paint_steel(cv, mhd, (0.5, 0.52, 0.56))
    slot = (np.abs(cv.X - xh) < 0.0016 * u) & (0.03 * u < cv.Y)
    cv.mul(slot & mhd, 0.35)
    cv.mix(mhd, (0.8, 0.82, 0.85), 0.5 * np.exp(-(((cv.Y + 0.054 * u) / (0.003 * u)) ** 2)))


def _scissors(b: _Build) -> None:
    rng, L = b.rng, b.L
    u = L / 0.185
    lb = 0.5 * L
    x = np.linspace(-0.012 * u, lb, 60)
    sfrac = np.clip(x / lb, 0, 1)
    top = 0.0078 * u * (1 - sfrac) ** 0.9 + 0.0004
    bot = -0.0068 * u * (1 - sfrac) ** 1.15 - 0.0004
    blades = np.concatenate([np.stack([x, top], 1), np.stack([x, bot], 1)[::-1]])
    boss = circle(0, 0, 0.0078 * u, 40)
    tilt = rng.uniform(-0.12, 0.12)
    lc1 = np.array([-0.058, 0.017]) * u
    lc2 = np.array([-0.062, -0.019]) * u
    loops = [
        ellipse(*lc1, 0.022 * u, 0.0135 * u, 0.1 + tilt),
        ellipse(*lc2, 0.03 * u, 0.0158 * u, -0.08 + tilt),
    ]
    holes = [
        ellipse(*lc1, 0.015 * u, 0.0075 * u, 0.1 + tilt),
        ellipse(*lc2, 0.0225 * u, 0.0092 * u, -0.08 + tilt),
    ]
    shanks = [
        ribbon(np.array([[-0.004 * u, 0.003 * u], lc1 + (0.018 * u, -0.002 * u)]), 0.0042 * u),
        ribbon(np.array([[-0.004 * u, -0.003 * u], lc2 + (0.025 * u, 0.002 * u)]), 0.0045 * u),
    ]
    b.part(
        "handles", loops + shanks, holes, Material(relief=0.6, gloss=0.4, shininess=24), union=True
    )
    b.part(
        "blades",
        [blades, boss],
        material=Material(relief=0.1, gloss=0.85, shininess=60, metal=True),
        union=True,
    )
    cv = b.canvas()
    mh, mb = cv.m["handles"], cv.m["blades"]
    cv.fill(mh, b.rgb)
    cv.mul(mh, 1 + 0.035 * cv.noise(0.003))
    _paint_steel(cv, mb)
    seam = cv.stroke_layer(np.array([[0.003 * u, 0.0004], [lb, 0.0]]), 0.0005)
    cv.blend_layer(seam, (0.3, 0.3, 0.32), 0.9, mb.astype(np.float32))
    cv.blend_layer(cv.layer([circle(0, 0, 0.003 * u, 24)]), (0.55, 0.56, 0.58), 1.0)
    cv.blend_layer(
        cv.stroke_layer(np.array([[-0.0022 * u, 0], [0.0022 * u, 0]]), 0.0006),
        (0.25, 0.25, 0.27),
        1.0,
    )


def _spatula(b: _Build) -> None:
    rng, L = b.rng, b.L
    u = L / 0.28
    bl = 0.36 * L
    x0, x1 = L / 2 - bl, L / 2
    xs = np.linspace(x0, x1 - 0.006 * u, 30)
    half = (0.024 + 0.014 * (xs - x0) / bl) * u
    front = np.linspace(-1, 1, 21)
    fx = x1 - 0.006 * u + 0.006 * u * np.sqrt(np.clip(1 - front**2, 0, 1))
    fy = front * half[-1]
    blade = np.concatenate(
        [np.stack([xs, -half], 1), np.stack([fx, fy], 1), np.stack([xs, half], 1)[::-1]]
    )
    neck_x = np.linspace(x0 - 0.05 * u, x0 + 0.005 * u, 20)
    nw = (0.009 + 0.015 * _smooth((neck_x - neck_x[0]) / (0.055 * u), 0.2, 1.0)) * u
    neck = ribbon(np.stack([neck_x, np.zeros_like(neck_x)], 1), nw)
    nslot = int(rng.integers(3, 5))
    slots = []
    for yk in np.linspace(-1, 1, nslot) * (0.6 * 0.024 * u):
        slots.append(
            rounded_box(x0 + 0.02 * u, x1 - 0.02 * u, yk - 0.0022 * u, yk + 0.0022 * u, 0.0021 * u)
        )
    hx = np.linspace(x0 - 0.045 * u, -L / 2 + 0.011 * u, 40)
    handle = capped_ribbon(
        np.stack([hx, np.zeros_like(hx)], 1), np.full(40, 0.011 * u), False, True
    )
    hang = circle(-L / 2 + 0.014 * u, 0, 0.0042 * u, 32)
    b.part("handle", [handle], [hang], Material(relief=0.6, gloss=0.35, shininess=20))
    b.part(
        "blade", [blade, neck], slots, Material(relief=0.05, gloss=0.35, shininess=24), union=True
    )
    cv = b.canvas()
    mh, mb = cv.m["handle"], cv.m["blade"]
    col = b.rgb
    cv.fill(mh, col * 0.92)
    cv.fill(mb, col)
    cv.mul(mb | mh, 1 + 0.03 * cv.noise(0.004))
    front_d = x1 - cv.X
    cv.mix(mb, np.minimum(col * 1.35 + 0.1, 1.0), 0.4 * (1 - _smooth(front_d, 0.0, 0.004 * u)))


def _umbrella(b: _Build) -> None:
    rng, L = b.rng, b.L
    u = L / 0.3
    xc0, xc1 = -L / 2 + 0.085 * u, L / 2 - 0.022 * u
    x = np.linspace(xc0, xc1, 90)
    s = (x - xc0) / (xc1 - xc0)
    rise = 0.4 + 0.6 * np.sin(np.pi / 2 * np.clip(s / 0.25, 0, 1)) ** 0.7
    prof = np.where(s < 0.25, rise, 1 - 0.85 * np.clip((s - 0.25) / 0.75, 0, 1) ** 1.1)
    wc = 0.024 * u
    left = wc * prof * (1 + 0.07 * np.sin(2 * np.pi * 5 * s + rng.uniform(0, 6)))
    right = wc * prof * (1 + 0.07 * np.sin(2 * np.pi * 6 * s + rng.uniform(0, 6)))
    canopy = np.concatenate([np.stack([x, left], 1), np.stack([x, -right], 1)[::-1]])
    tip_x = np.linspace(xc1 - 0.004 * u, L / 2 - 0.002 * u, 10)
    tip = capped_ribbon(
        np.stack([tip_x, np.zeros_like(tip_x)], 1), np.linspace(0.0035, 0.0022, 10) * u, False, True
    )
    sx = np.linspace(xc0 + 0.006 * u, -L / 2 + 0.05 * u, 12)
    shaft = ribbon(np.stack([sx, np.zeros_like(sx)], 1), 0.0032 * u)
    r_h = 0.021 * u
    hw = 0.0072 * u
    cxh = -L / 2 + r_h + hw
    straight = np.stack([np.linspace(-L / 2 + 0.056 * u, cxh, 10), np.zeros(10)], 1)
    side = 1 if rng.random() < 0.5 else -1
    # Semicircle from the shaft line round the far end and back: the J of the hook.
    a = np.linspace(-np.pi / 2, -1.5 * np.pi, 40)
    hook = np.stack([cxh + r_h * np.cos(a), side * (r_h + r_h * np.sin(a))], 1)
    spine = np.concatenate([straight, hook[1:]])
    jh = capped_ribbon(spine, np.full(len(spine), hw), True, True)
    b.part(
        "handle", [shaft, jh], material=Material(relief=0.9, gloss=0.5, shininess=30), union=True
    )
    b.part(
        "canopy", [canopy, tip], material=Material(relief=0.7, gloss=0.35, shininess=18), union=True
    )
    cv = b.canvas()
    mh, mc = cv.m["handle"], cv.m["canopy"]
    wooden = rng.random() < 0.4
    if wooden:
        _paint_wood(cv, mh, _c((0.45, 0.28, 0.14)))
    else:
        cv.fill(mh, (0.1, 0.1, 0.11))
        cv.mul(mh, 1 + 0.05 * cv.noise(0.004))
    ms = cv.raster([shaft]) > 0
    _paint_steel(cv, ms & ~cv.m["handle"] | ms, (0.5, 0.5, 0.52))
    cv.fill(mc, b.rgb)
    sc = np.clip((cv.X - xc0) / (xc1 - xc0), 0, 1)
    wl = np.interp(cv.X, x, left)
    wr = np.interp(cv.X, x, right)
    dc = np.where(cv.Y > 0, cv.Y / np.maximum(wl, 1e-6), cv.Y / np.maximum(wr, 1e-6))
    for dk in (-0.65, -0.25, 0.2, 0.6):
        wig = dk + 0.08 * np.sin(sc * 14 + dk * 9)
        cv.mul(mc, 1 - 0.3 * np.exp(-(((dc - wig) / 0.07) ** 2)) * (sc < 0.97))
    cv.mul(mc, 1 + 0.06 * cv.noise(0.01, anisotropy=4.0))
    strap_x = xc0 + 0.5 * (xc1 - xc0)
    strap = mc & (np.abs(cv.X - strap_x) < 0.006 * u)
    cv.mul(strap, 0.7)
    button = np.hypot(cv.X - strap_x, cv.Y) < 0.0035 * u
    cv.fill(button & mc, (0.7, 0.7, 0.72))
    mt = cv.raster([tip]) > 0
    _paint_steel(cv, mt & (xc1 - 0.002 * u < cv.X), (0.6, 0.6, 0.62))
    col = cv.m["canopy"] & (xc0 + 0.01 * u > cv.X)
    cv.mul(col, 0.7)


_BUILDERS: dict[str, Callable[[_Build], None]] = {
    "apple": _apple,
    "pepper": _pepper,
    "lemon": _lemon,
    "carrot": _carrot,
    "banana": _banana,
    "tennis_ball": _tennis_ball,
    "umbrella": _umbrella,
    "marker": _marker,
    "knife": _knife,
    "mug": _mug,
    "spoon": _spoon,
    "hammer": _hammer,
    "scissors": _scissors,
    "spatula": _spatula,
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
