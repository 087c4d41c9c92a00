"""The rasteriser: the table and each object drawn straight into camera pixels, shaded and lit.

Each part's polygons go through ``homography @ object_transform``, the albedo sprite (at the
mip level whose texels are about a pixel) is warped by the same map, and shading, drop shadows
and anti-aliased edges are computed on the object's pixel window. Apart from the view assembly
(:mod:`services.world.render`) and the image effects (:mod:`~services.world.render.effects`)
because this is the physically meant image; the rest decides what goes in it and degrades it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from services.world.camera import unproject
from services.world.scene import Scene, SceneObject
from services.world.shapes import TEXEL, Geometry
from services.world.textures import PATTERN_VARIANTS, TABLE_MARGIN, table_pattern

_SHIFT = 4
_ONE = float(1 << _SHIFT)
_FLOOR = np.array([0.2, 0.2, 0.22], np.float32)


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
