"""Render what a top-down camera sees of a scene, with exact visible object and part masks.

Objects are rasterised straight into camera pixels: each part's polygons go through
``homography @ object_transform``, the cached albedo sprite is warped by the same map, and
shading (a height field from the distance to each part's edge, lit by the scene's light turned
into the camera frame), drop shadows and anti-aliased edges are computed per frame on the
object's pixel window only. Objects are drawn in scene order, and the label image records the
last part drawn at each pixel, so masks are visibility-aware: an occluded part of an object is not
in its mask, and occluders drawn by the randomiser cut masks too.

Everything random comes from the ``rng`` argument; the same scene, camera and seed give the same
image bit for bit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from functools import cached_property

import cv2
import numpy as np

from services.world.camera import (
    DEFAULT_FOV_DEG,
    CameraPose,
    focal_px,
    homography,
    project,
    rotation,
    unproject,
)
from services.world.scene import Scene, SceneObject, sample_scene
from services.world.shapes import TEXEL, Geometry, get_geometry
from services.world.textures import PATTERN_VARIANTS, TABLE_MARGIN, table_pattern

__all__ = [
    "CameraPose",
    "RenderEffects",
    "View",
    "render_view",
    "render_sample",
    "sample_camera",
    "project",
    "unproject",
    "homography",
]

_SHIFT = 4
_ONE = float(1 << _SHIFT)
_FLOOR = np.array([0.2, 0.2, 0.22], np.float32)


@dataclass(frozen=True)
class RenderEffects:
    """Image-level domain randomisation, applied on top of the scene's own lighting and shadows.

    All zero/identity by default. ``clutter`` distractors (paper scraps, crumbs, stains, tape) lie
    on the table under the objects and have no mask; ``occluders`` are drawn over everything and
    cut the masks where they cover them. Colour terms act on the linear 0..1 image.
    """

    blur_sigma: float = 0.0
    motion_blur: float = 0.0
    """Length of a linear motion blur in pixels (0 = none), along ``motion_angle`` (rad)."""
    motion_angle: float = 0.0
    noise_sigma: float = 0.0
    shot_noise: float = 0.0
    brightness: float = 0.0
    contrast: float = 1.0
    saturation: float = 1.0
    hue_shift: float = 0.0
    """Degrees around the colour wheel."""
    gamma: float = 1.0
    white_balance: tuple[float, float, float] = (1.0, 1.0, 1.0)
    vignette: float = 0.0
    jpeg_quality: int = 0
    """Re-encode as JPEG at this quality (0 = off)."""
    clutter: int = 0
    occluders: int = 0
    shadow_scale: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            vals = v if isinstance(v, tuple) else (v,)
            if not all(math.isfinite(x) for x in vals):
                raise ValueError(f"RenderEffects.{f.name} must be finite, got {v}")
        if self.blur_sigma < 0 or self.motion_blur < 0 or self.noise_sigma < 0:
            raise ValueError("RenderEffects blur_sigma, motion_blur and noise_sigma must be >= 0")
        if self.clutter < 0 or self.occluders < 0:
            raise ValueError("RenderEffects clutter and occluders are counts >= 0")
        if not 0 <= self.jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be 0 (off) or 1..100, got {self.jpeg_quality}")

    @property
    def needs_rng(self) -> bool:
        return bool(self.noise_sigma or self.shot_noise or self.clutter or self.occluders)

    @classmethod
    def sample(cls, rng: np.random.Generator, strength: float = 1.0) -> RenderEffects:
        """Random effects for training data; ``strength`` 0 gives none, 1 the default spread."""
        s = float(strength)
        if s <= 0:
            return cls()

        def maybe(p: float) -> bool:
            return bool(rng.random() < min(1.0, p * s))

        wb = np.clip(1 + rng.normal(0, 0.05 * s, 3), 0.8, 1.2)
        return cls(
            blur_sigma=float(rng.uniform(0.3, 1.3) * s) if maybe(0.4) else 0.0,
            motion_blur=float(rng.uniform(2, 6) * s) if maybe(0.12) else 0.0,
            motion_angle=float(rng.uniform(0, math.pi)),
            noise_sigma=float(rng.uniform(0.004, 0.025) * s) if maybe(0.7) else 0.0,
            shot_noise=float(rng.uniform(0.0, 0.02) * s) if maybe(0.4) else 0.0,
            brightness=float(rng.normal(0, 0.04 * s)),
            contrast=float(np.clip(1 + rng.normal(0, 0.1 * s), 0.7, 1.3)),
            saturation=float(np.clip(1 + rng.normal(0, 0.15 * s), 0.6, 1.4)),
            hue_shift=float(rng.normal(0, 4 * s)) if maybe(0.5) else 0.0,
            gamma=float(np.clip(1 + rng.normal(0, 0.1 * s), 0.75, 1.3)),
            white_balance=(float(wb[0]), float(wb[1]), float(wb[2])),
            vignette=float(rng.uniform(0, 0.35) * s) if maybe(0.5) else 0.0,
            jpeg_quality=int(rng.integers(45, 95)) if maybe(0.3) else 0,
            clutter=int(rng.integers(1, 6)) if maybe(0.5) else 0,
            occluders=int(rng.integers(1, 3)) if maybe(0.2) else 0,
            shadow_scale=float(np.clip(rng.uniform(0.6, 1.3), 0, 2)),
        )


@dataclass(frozen=True, eq=False)
class View:
    """One rendered frame and what is where in it.

    ``labels[v, u]`` is 0 for background (table, clutter, occluders) or k >= 1 for the part
    ``parts[k - 1] = (object_id, part_name)`` seen there. ``object_masks`` and ``part_masks`` are
    the visible masks (bool HxW) of every scene object and part, empty when not visible.
    """

    image: np.ndarray
    labels: np.ndarray
    parts: tuple[tuple[int, str], ...]
    object_ids: tuple[int, ...]
    camera: CameraPose
    metres_per_pixel: float
    homography: np.ndarray

    @cached_property
    def _counts(self) -> np.ndarray:
        return np.bincount(self.labels.ravel(), minlength=len(self.parts) + 1)

    @cached_property
    def object_masks(self) -> dict[int, np.ndarray]:
        lut = np.zeros(len(self.parts) + 1, np.int32)
        index = {oid: i + 1 for i, oid in enumerate(self.object_ids)}
        for k, (oid, _) in enumerate(self.parts):
            lut[k + 1] = index[oid]
        omap = lut[self.labels]
        return {oid: omap == i for oid, i in index.items()}

    @cached_property
    def part_masks(self) -> dict[tuple[int, str], np.ndarray]:
        return {p: self.labels == k + 1 for k, p in enumerate(self.parts)}

    def part_pixels(self) -> dict[tuple[int, str], int]:
        """Visible pixel count of every part."""
        return {p: int(self._counts[k + 1]) for k, p in enumerate(self.parts)}

    def visible_pixels(self) -> dict[int, int]:
        """Visible pixel count of every scene object (0 when out of view or covered)."""
        out = dict.fromkeys(self.object_ids, 0)
        for (oid, _), n in self.part_pixels().items():
            out[oid] += n
        return out

    def visible_ids(self, min_pixels: int = 1) -> list[int]:
        return [oid for oid, n in self.visible_pixels().items() if n >= min_pixels]


@dataclass(frozen=True)
class _Ctx:
    hm: np.ndarray
    size: tuple[int, int]
    mpp: float
    light: np.ndarray  # toward the light in image axes (u right, v down, w toward the camera)
    half: np.ndarray
    flat: float
    ambient: float
    intensity: float
    light_rgb: np.ndarray
    shadow: float
    shadow_dir: np.ndarray  # table-frame shift of a shadow per metre of object height
    tan_el: float


def _check_size(size: tuple[int, int]) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (H, W), got {size!r}") from None
    if not (8 <= h <= 4096 and 8 <= w <= 4096):
        raise ValueError(f"size must be (H, W) with 8..4096 pixels each, got {size}")
    return h, w


def _tx(m: np.ndarray, pts: np.ndarray) -> np.ndarray | None:
    p = pts @ m[:, :2].T + m[:, 2]
    w = p[:, 2:3]
    if (w <= 1e-6).any():
        return None
    return p[:, :2] / w


def _fixed(p: np.ndarray) -> np.ndarray:
    return np.round(p * _ONE).astype(np.int32)


def _translate(dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0, dx], [0, 1.0, dy], [0, 0, 1.0]])


def _sprite_level(geom: Geometry, scale: float, mpp: float) -> tuple[np.ndarray, np.ndarray]:
    """The sprite mip level whose texels are about one pixel, and its object->sprite map."""
    levels = _sprite_pyramid(geom)
    ratio = mpp / (TEXEL * scale)
    k = int(np.clip(math.floor(math.log2(max(ratio, 1.0))), 0, len(levels) - 1))
    s = 0.5**k
    return levels[k], np.diag([s, s, 1.0]) @ geom.sprite_from_object


_PYRAMIDS: dict[int, tuple[Geometry, tuple[np.ndarray, ...]]] = {}


def _sprite_pyramid(geom: Geometry) -> tuple[np.ndarray, ...]:
    hit = _PYRAMIDS.get(id(geom))
    if hit is not None and hit[0] is geom:
        return hit[1]
    levels = [geom.sprite]
    while min(levels[-1].shape[:2]) >= 16 and len(levels) < 6:
        levels.append(cv2.pyrDown(levels[-1]))
    if len(_PYRAMIDS) > 1024:
        _PYRAMIDS.clear()
    _PYRAMIDS[id(geom)] = (geom, tuple(levels))
    return tuple(levels)


def _table_image(scene: Scene, c: _Ctx) -> np.ndarray:
    t = scene.table
    h, w = c.size
    pat = table_pattern(t.texture, t.seed % PATTERN_VARIANTS, t.width, t.depth)
    level, texel = pat.level_for(c.mpp)
    th, tw = level.shape[:2]
    flip = (t.seed // PATTERN_VARIANTS) % 4
    sx = -texel if flip & 1 else texel
    sy = -texel if flip & 2 else texel
    ox = -TABLE_MARGIN + ((tw - 1) * texel if flip & 1 else 0.0)
    oy = -TABLE_MARGIN + ((th - 1) * texel if flip & 2 else 0.0)
    world_from_tex = np.array([[sx, 0, ox], [0, sy, oy], [0, 0, 1.0]])
    field = cv2.warpPerspective(
        level, c.hm @ world_from_tex, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT
    )
    mix = np.ascontiguousarray(field[..., 0])
    shade = field[..., 1] * np.float32(c.flat)
    c1 = np.asarray(t.colour, np.float32)
    dc = np.asarray(t.colour2, np.float32) - c1
    img = np.empty((h, w, 3), np.float32)
    for ch in range(3):
        img[..., ch] = (mix * dc[ch] + c1[ch]) * shade
    corners = np.array([[0, 0], [t.width, 0], [t.width, t.depth], [0, t.depth]], float)
    cp = _tx(c.hm, corners)
    on = np.zeros((h, w), np.uint8)
    if cp is not None:
        cv2.fillPoly(on, [_fixed(cp)], 255, cv2.LINE_AA, _SHIFT)
    if on.min() < 255:
        a = on.astype(np.float32) * (1 / 255)
        fshade = 0.7 * c.flat + 0.3 * shade
        for ch in range(3):
            floor = _FLOOR[ch] * fshade
            img[..., ch] = floor + (img[..., ch] - floor) * a
    return img


def _blur_region(a: np.ndarray, sigma: float) -> np.ndarray:
    return cv2.GaussianBlur(a, (0, 0), sigma) if sigma > 0.3 else a


def _draw_shadow(img: np.ndarray, geom: Geometry, obj: SceneObject, c: _Ctx) -> None:
    strength = c.shadow
    if strength <= 0:
        return
    h, w = c.size
    hgt = geom.height * obj.scale
    off = c.shadow_dir * hgt * 0.55
    m_drop = c.hm @ _translate(float(off[0]), float(off[1])) @ obj.transform()
    m_contact = c.hm @ obj.transform()
    drop = [_tx(m_drop, p) for p in geom.silhouette]
    contact = [_tx(m_contact, p) for p in geom.silhouette]
    if any(p is None for p in drop + contact):
        return
    s_drop = max(0.7, (0.08 * hgt / c.tan_el + 0.0012) / c.mpp)
    s_contact = max(0.6, 0.0025 / c.mpp)
    pts = np.concatenate(drop + contact)
    pad = 3 * max(s_drop, s_contact) + 2
    x0 = max(int(math.floor(pts[:, 0].min() - pad)), 0)
    y0 = max(int(math.floor(pts[:, 1].min() - pad)), 0)
    x1 = min(int(math.ceil(pts[:, 0].max() + pad)), w)
    y1 = min(int(math.ceil(pts[:, 1].max() + pad)), h)
    if x1 <= x0 or y1 <= y0:
        return
    o = np.array([x0, y0], float)
    a = np.zeros((y1 - y0, x1 - x0), np.uint8)
    cv2.fillPoly(a, [_fixed(p - o) for p in drop], 255, cv2.LINE_AA, _SHIFT)
    sd = _blur_region(a.astype(np.float32) * (1 / 255), s_drop)
    a[:] = 0
    cv2.fillPoly(a, [_fixed(p - o) for p in contact], 255, cv2.LINE_AA, _SHIFT)
    sc = _blur_region(a.astype(np.float32) * (1 / 255), s_contact)
    s = np.maximum(sd, 0.7 * sc) * strength
    lit_share = 1.0 - c.ambient / max(c.flat, 1e-6)
    img[y0:y1, x0:x1] *= (1.0 - lit_share * s)[..., None]


def _height_field(geom: Geometry, raws: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Height (pixels) and a 0..1 edge profile over the object window, part by part.

    Each part is a dome over its own (unoccluded) edge distance, ``relief`` x its half-width high
    (a hollow when negative). A part lying mostly on top of earlier ones (an apple's stem, a
    pepper's calyx) stands on their surface; one beside them (a knife's handle) replaces it, which
    leaves a natural groove where two parts meet.
    """
    shape = raws[0].shape
    hf = np.zeros(shape, np.float32)
    prof = np.zeros(shape, np.float32)
    cover = np.zeros(shape, np.uint8)
    for part, raw in zip(geom.parts, raws, strict=True):
        d = cv2.distanceTransform(raw, cv2.DIST_L2, cv2.DIST_MASK_5)
        r = float(d.max())
        if r < 0.5:
            continue
        t = np.minimum(d * (1.0 / r), 1.0)
        p = np.sqrt(np.maximum(0.0, t * (2.0 - t)))
        if r > 3.0:
            # The edge distance of a non-circular shape creases along its medial axis (a star
            # on an apple, a ridge along a lemon); blurring the dome irons the creases out.
            p = cv2.GaussianBlur(p, (0, 0), 0.22 * r) * raw
        inside = raw.astype(bool)
        n_in = int(np.count_nonzero(inside))
        on_top = n_in > 0 and np.count_nonzero(cover[inside]) > 0.6 * n_in
        dome = (part.material.relief * r) * p
        if on_top:
            hf[inside] += dome[inside]
        else:
            hf[inside] = dome[inside]
        prof[inside] = p[inside]
        cover |= raw
    return hf, prof


def _draw_object(
    img: np.ndarray, labels: np.ndarray, geom: Geometry, obj: SceneObject, base: int, c: _Ctx
) -> None:
    h, w = c.size
    m = c.hm @ obj.transform()
    pix = []
    for part in geom.parts:
        ps = [_tx(m, p) for p in part.contours]
        if any(p is None for p in ps):
            return  # part of the object is behind the camera: it is out of view
        pix.append(ps)
    allp = np.concatenate([p for ps in pix for p in ps])
    lo, hi = allp.min(0), allp.max(0)
    if hi[0] < -1 or hi[1] < -1 or lo[0] > w or lo[1] > h:
        return
    _draw_shadow(img, geom, obj, c)
    # Work on the object's whole window (up to a margin past the frame) so that shading does not
    # change when the object slides out of view.
    mg = 64
    x0 = max(int(math.floor(lo[0])) - 2, -mg)
    y0 = max(int(math.floor(lo[1])) - 2, -mg)
    x1 = min(int(math.ceil(hi[0])) + 3, w + mg)
    y1 = min(int(math.ceil(hi[1])) + 3, h + mg)
    rw, rh = x1 - x0, y1 - y0
    if rw <= 0 or rh <= 0:
        return
    o = np.array([x0, y0], float)
    lab = np.zeros((rh, rw), np.uint8)
    alpha = np.zeros((rh, rw), np.uint8)
    single = len(geom.parts) == 1
    raws: list[np.ndarray] = []
    tmp = alpha if single else np.zeros((rh, rw), np.uint8)
    for k, ps in enumerate(pix):
        q = [_fixed(p - o) for p in ps]
        cv2.fillPoly(lab, q, k + 1, cv2.LINE_8, _SHIFT)
        raw = np.zeros((rh, rw), np.uint8)
        cv2.fillPoly(raw, q, 1, cv2.LINE_8, _SHIFT)
        raws.append(raw)
        if not single:
            tmp[:] = 0
        cv2.fillPoly(tmp, q, 255, cv2.LINE_AA, _SHIFT)
        if not single:
            np.maximum(alpha, tmp, out=alpha)
    # Intersection with the frame.
    ix0, iy0, ix1, iy1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if ix1 <= ix0 or iy1 <= iy0:
        return
    sub = (slice(iy0 - y0, iy1 - y0), slice(ix0 - x0, ix1 - x0))
    if not lab[sub].any() and not alpha[sub].any():
        return
    # Albedo: the sprite warped by the same map as the polygons.
    spr, smat = _sprite_level(geom, obj.scale, c.mpp)
    warp = _translate(-x0, -y0) @ m @ np.linalg.inv(smat)
    alb = cv2.warpPerspective(
        spr, warp, (rw, rh), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).astype(np.float32)
    alb *= 1 / 255
    hf, prof = _height_field(geom, raws)
    n_parts = len(geom.parts)
    gloss = np.zeros(n_parts + 1, np.float32)
    shin = np.ones(n_parts + 1, np.float32)
    metal = np.zeros(n_parts + 1, np.float32)
    for k, part in enumerate(geom.parts):
        mat = part.material
        gloss[k + 1], shin[k + 1], metal[k + 1] = mat.gloss, mat.shininess, float(mat.metal)
    gx = cv2.Sobel(hf, cv2.CV_32F, 1, 0, ksize=3) * 0.125
    gy = cv2.Sobel(hf, cv2.CV_32F, 0, 1, ksize=3) * 0.125
    np.clip(gx, -3, 3, out=gx)
    np.clip(gy, -3, 3, out=gy)
    inv = 1.0 / np.sqrt(gx * gx + gy * gy + 1.0)  # = n_z
    lu, lv, lw = c.light
    ndotl = (lw - gx * lu - gy * lv) * inv
    diffuse = np.maximum(ndotl, 0.0) * (1.0 / max(lw, 0.05))
    # Steep flanks near the table also catch light bounced off the table top.
    shade = c.ambient + (1.0 - c.ambient) * c.intensity * (diffuse + 0.3 * (1.0 - inv))
    shade *= 0.75 + 0.25 * prof
    hu, hv, hw_ = c.half
    ndoth = np.maximum((hw_ - gx * hu - gy * hv) * inv, 0.0)
    spec = gloss[lab] * np.power(ndoth, shin[lab]) * c.intensity
    met = metal[lab][..., None]
    col = alb * shade[..., None]
    col += spec[..., None] * (met * alb * 1.3 + (1.0 - met) * c.light_rgb)
    # Composite and record labels where visible.
    a = alpha[sub].astype(np.float32)[..., None] * (1 / 255)
    region = img[iy0:iy1, ix0:ix1]
    region += (col[sub] - region) * a
    lsub = lab[sub]
    sel = lsub > 0
    labels[iy0:iy1, ix0:ix1][sel] = lsub[sel].astype(np.int16) + base


def _illumination(scene: Scene, c: _Ctx) -> np.ndarray:
    """Low-frequency brightness across the table toward the light (world-fixed), HxWx3."""
    h, w = c.size
    lt = scene.lighting
    gh, gw = 9, 9
    us, vs = np.meshgrid(np.linspace(0, w - 1, gw), np.linspace(0, h - 1, gh))
    world = unproject(c.hm, np.column_stack([us.ravel(), vs.ravel()]))
    centre = np.array([scene.table.width / 2, scene.table.depth / 2])
    d = np.array([math.cos(lt.azimuth), math.sin(lt.azimuth)])
    g = 1.0 + lt.falloff * np.clip(((world - centre) @ d) / 0.45, -1.5, 1.5)
    g = cv2.resize(g.reshape(gh, gw).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    return g[..., None] * np.asarray(lt.colour, np.float32)


def _blend_box(img: np.ndarray, lay: np.ndarray, rgb: np.ndarray, alpha: float) -> None:
    """Blend a flat colour in through an 8-bit coverage layer, on its bounding box only."""
    x, y, bw, bh = cv2.boundingRect(lay)
    if bw == 0 or bh == 0:
        return
    a = lay[y : y + bh, x : x + bw].astype(np.float32)[..., None] * (alpha / 255)
    region = img[y : y + bh, x : x + bw]
    region += (rgb - region) * a


def _clutter(img: np.ndarray, n: int, rng: np.random.Generator, mpp: float, flat: float) -> None:
    h, w = img.shape[:2]
    for _ in range(n):
        kind = int(rng.integers(0, 4))
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        lay = np.zeros((h, w), np.uint8)
        if kind == 0:  # paper scrap / sticky note
            size = rng.uniform(0.02, 0.06) / mpp
            ang = rng.uniform(0, np.pi)
            box = cv2.boxPoints(((cx, cy), (size, size * rng.uniform(0.5, 1.2)), np.degrees(ang)))
            cv2.fillPoly(lay, [_fixed(box)], 255, cv2.LINE_AA, _SHIFT)
            col = rng.choice([[0.95, 0.95, 0.92], [0.98, 0.92, 0.45], [0.7, 0.85, 0.95]])
            alpha = 0.95
        elif kind == 1:  # crumbs
            for _ in range(int(rng.integers(4, 14))):
                p = (cx + rng.normal(0, 0.01 / mpp), cy + rng.normal(0, 0.01 / mpp))
                r = max(0.6, rng.uniform(0.0008, 0.003) / mpp)
                cv2.circle(
                    lay,
                    (int(p[0] * _ONE), int(p[1] * _ONE)),
                    int(r * _ONE),
                    255,
                    -1,
                    cv2.LINE_AA,
                    _SHIFT,
                )
            col = rng.uniform(0.3, 0.75) * np.array([1.0, 0.85, 0.6])
            alpha = 0.9
        elif kind == 2:  # stain
            r = rng.uniform(0.01, 0.04) / mpp
            cv2.ellipse(
                lay,
                (int(cx), int(cy)),
                (int(r), int(r * rng.uniform(0.5, 1))),
                rng.uniform(0, 180),
                0,
                360,
                255,
                -1,
                cv2.LINE_AA,
            )
            lay = cv2.GaussianBlur(lay, (0, 0), max(0.5, r / 4))
            col = np.array([0.35, 0.25, 0.15])
            alpha = rng.uniform(0.15, 0.35)
        else:  # tape strip
            ln, wd = rng.uniform(0.04, 0.12) / mpp, rng.uniform(0.012, 0.02) / mpp
            box = cv2.boxPoints(((cx, cy), (ln, wd), rng.uniform(0, 180)))
            cv2.fillPoly(lay, [_fixed(box)], 255, cv2.LINE_AA, _SHIFT)
            col = rng.choice([[0.85, 0.8, 0.6], [0.9, 0.9, 0.9], [0.3, 0.5, 0.8]])
            alpha = rng.uniform(0.35, 0.7)
        _blend_box(img, lay, np.asarray(col, np.float32) * flat, alpha)


def _occluders(img: np.ndarray, labels: np.ndarray, n: int, rng: np.random.Generator) -> None:
    h, w = img.shape[:2]
    for _ in range(n):
        lay = np.zeros((h, w), np.uint8)
        if rng.random() < 0.5:  # gripper fingers entering from the bottom edge
            gap = rng.uniform(0.15, 0.4) * w
            fw = rng.uniform(0.06, 0.12) * w
            top = rng.uniform(0.55, 0.85) * h
            cxm = w / 2 + rng.normal(0, 0.05 * w)
            for sgn in (-1, 1):
                xa = cxm + sgn * gap / 2
                box = np.array(
                    [
                        [xa - fw / 2, top],
                        [xa + fw / 2, top],
                        [xa + fw / 2, h + 2],
                        [xa - fw / 2, h + 2],
                    ]
                )
                cv2.fillPoly(lay, [_fixed(box)], 255, cv2.LINE_AA, _SHIFT)
            col = np.full(3, rng.uniform(0.08, 0.3))
        else:  # a random blob from an edge (a hand, a cable, another object)
            edge = int(rng.integers(0, 4))
            r = rng.uniform(0.08, 0.25) * min(h, w)
            t = rng.uniform(0, 1)
            cx, cy = [(t * w, 0), (w, t * h), (t * w, h), (0, t * h)][edge]
            k = int(rng.integers(5, 9))
            ang = np.sort(rng.uniform(0, 2 * np.pi, k))
            rr = r * rng.uniform(0.6, 1.2, k)
            poly = np.column_stack([cx + rr * np.cos(ang), cy + rr * np.sin(ang)])
            cv2.fillPoly(lay, [_fixed(poly)], 255, cv2.LINE_AA, _SHIFT)
            col = rng.uniform(0.05, 0.9, 3)
        _blend_box(img, lay, col.astype(np.float32), 1.0)
        labels[lay > 127] = 0


def _post(img: np.ndarray, e: RenderEffects, rng: np.random.Generator | None) -> np.ndarray:
    h, w = img.shape[:2]
    if e.white_balance != (1.0, 1.0, 1.0):
        img *= np.asarray(e.white_balance, np.float32)
    if e.saturation != 1.0 or e.hue_shift:
        np.clip(img, 0, 1, out=img)
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        if e.hue_shift:
            hsv[..., 0] = (hsv[..., 0] + e.hue_shift) % 360.0
        hsv[..., 1] = np.clip(hsv[..., 1] * e.saturation, 0, 1)
        img = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)
    if e.contrast != 1.0 or e.brightness:
        img = (img - 0.5) * e.contrast + 0.5 + e.brightness
    if e.gamma != 1.0:
        img = np.power(np.clip(img, 0, 1), e.gamma)
    if e.vignette:
        yy = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / (h / 2)
        xx = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / (w / 2)
        r2 = yy[:, None] ** 2 + xx[None, :] ** 2
        img = img * (1 - e.vignette * 0.5 * r2)[..., None]
    if e.motion_blur >= 1.0:
        n = int(round(e.motion_blur)) | 1
        ker = np.zeros((n, n), np.float32)
        c = n // 2
        dx, dy = math.cos(e.motion_angle), math.sin(e.motion_angle)
        for t in np.linspace(-c, c, 2 * n):
            ker[int(round(c + t * dy)), int(round(c + t * dx))] = 1.0
        img = cv2.filter2D(img, -1, ker / ker.sum(), borderType=cv2.BORDER_REFLECT)
    if e.blur_sigma > 0.2:
        img = cv2.GaussianBlur(img, (0, 0), e.blur_sigma)
    if (e.noise_sigma or e.shot_noise) and rng is not None:
        sigma = e.noise_sigma + e.shot_noise * np.sqrt(np.clip(img, 0, 1))
        img = img + rng.standard_normal(img.shape, dtype=np.float32) * sigma
    return img


def _to_uint8(img: np.ndarray) -> np.ndarray:
    return np.clip(img * 255.0 + 0.5, 0, 255).astype(np.uint8)


def render_view(
    scene: Scene,
    camera: CameraPose,
    size: tuple[int, int] = (224, 224),
    *,
    metres_per_pixel: float | None = None,
    fov_deg: float = DEFAULT_FOV_DEG,
    effects: RenderEffects | None = None,
    rng: np.random.Generator | None = None,
) -> View:
    """Render ``scene`` as seen by ``camera`` into an (H, W) RGB image with visible masks.

    The scale comes from ``metres_per_pixel`` (at the principal point) if given, else from
    ``camera.height`` and the horizontal ``fov_deg``. ``effects`` (randomisation) needs ``rng``
    when it has noise, clutter or occluders; without effects the render is a pure function of
    the scene and the camera.
    """
    h, w = _check_size(size)
    if effects is not None and effects.needs_rng and rng is None:
        raise ValueError(
            "these RenderEffects are random (noise, clutter or occluders): pass "
            "rng=np.random.default_rng(seed)"
        )
    hm = homography(camera, (h, w), metres_per_pixel, fov_deg)
    f = focal_px(camera, (h, w), metres_per_pixel, fov_deg)
    mpp = camera.height / f
    lt = scene.lighting
    rt = rotation(camera).T
    lc = rt @ lt.direction()
    light = np.array([lc[0], lc[1], -lc[2]])
    light[2] = max(light[2], 0.05)
    light /= np.linalg.norm(light)
    half = light + np.array([0.0, 0.0, 1.0])
    half /= np.linalg.norm(half)
    flat = lt.ambient + (1 - lt.ambient) * lt.intensity
    shadow_scale = effects.shadow_scale if effects is not None else 1.0
    tan_el = math.tan(lt.elevation)
    c = _Ctx(
        hm=hm,
        size=(h, w),
        mpp=mpp,
        light=light,
        half=half,
        flat=flat,
        ambient=lt.ambient,
        intensity=lt.intensity,
        light_rgb=np.ones(3, np.float32),
        shadow=float(np.clip(lt.shadow * shadow_scale, 0, 1)),
        shadow_dir=-np.array([math.cos(lt.azimuth), math.sin(lt.azimuth)]) / max(tan_el, 0.05),
        tan_el=tan_el,
    )
    img = _table_image(scene, c)
    labels = np.zeros((h, w), np.int16)
    if effects is not None and effects.clutter:
        _clutter(img, effects.clutter, rng, mpp, flat)  # type: ignore[arg-type]
    parts: list[tuple[int, str]] = []
    for obj in scene.objects:
        geom = get_geometry(obj.kind, obj.colour, obj.variant)
        base = len(parts)
        parts.extend((obj.id, p.name) for p in geom.parts)
        _draw_object(img, labels, geom, obj, base, c)
    if effects is not None and effects.occluders:
        _occluders(img, labels, effects.occluders, rng)  # type: ignore[arg-type]
    img *= _illumination(scene, c)
    if effects is not None:
        img = _post(img, effects, rng)
    image = _to_uint8(img)
    if effects is not None and effects.jpeg_quality:
        ok, buf = cv2.imencode(
            ".jpg", image[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, effects.jpeg_quality]
        )
        if ok:
            image = np.ascontiguousarray(cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1])
    return View(
        image=image,
        labels=labels,
        parts=tuple(parts),
        object_ids=tuple(o.id for o in scene.objects),
        camera=camera,
        metres_per_pixel=mpp,
        homography=hm,
    )


def sample_camera(
    rng: np.random.Generator,
    scene: Scene,
    *,
    target: int | None = None,
    height: tuple[float, float] = (0.18, 0.4),
    max_tilt_deg: float = 8.0,
) -> CameraPose:
    """A camera over (near) one object, at a random heading, height and small tilt."""
    if not scene.objects:
        return CameraPose(scene.table.width / 2, scene.table.depth / 2)
    obj = (
        scene.object(target)
        if target is not None
        else scene.objects[int(rng.integers(len(scene.objects)))]
    )
    hgt = float(rng.uniform(*height))
    spread = 0.25 * hgt
    # Keep most of the view on the table: the floor shows at times, not in every frame.
    half = hgt * math.tan(math.radians(DEFAULT_FOV_DEG) / 2)
    mx, my = min(half, scene.table.width / 2), min(half, scene.table.depth / 2)
    x = float(np.clip(obj.x + rng.normal(0, spread), mx, scene.table.width - mx))
    y = float(np.clip(obj.y + rng.normal(0, spread), my, scene.table.depth - my))
    tilt = math.radians(max_tilt_deg)
    return CameraPose(
        x=x,
        y=y,
        heading=float(rng.uniform(-math.pi, math.pi)),
        height=hgt,
        roll=float(np.clip(rng.normal(0, tilt / 2), -tilt, tilt)),
        pitch=float(np.clip(rng.normal(0, tilt / 2), -tilt, tilt)),
    )


def render_sample(
    rng: np.random.Generator,
    size: tuple[int, int] = (224, 224),
    *,
    n_objects: tuple[int, int] = (3, 7),
    kinds: list[str] | None = None,
    effects_strength: float = 1.0,
) -> tuple[View, Scene, CameraPose]:
    """A random training frame: a random scene, a camera looking at part of it, randomised."""
    scene = sample_scene(rng, n_objects, kinds)
    camera = sample_camera(rng, scene)
    effects = RenderEffects.sample(rng, effects_strength)
    view = render_view(scene, camera, size, effects=effects, rng=rng)
    return view, scene, camera
