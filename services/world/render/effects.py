"""Image-level domain randomisation: :class:`RenderEffects`, table clutter, occluders, camera
post-processing (colour, blur, noise, vignette, JPEG).

Apart from the rasteriser because none of it is the world: it only degrades a rendered frame so
that a model trained on it copes with real cameras; without effects a render is a pure function
of the scene and the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import cv2
import numpy as np

from services.world.render.raster import _ONE, _SHIFT, _fixed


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
