"""Procedural noise and table surfaces (numpy + OpenCV), cached so a frame only warps them.

Everything is seeded from stable hashes (never Python's salted ``hash``), so a texture depends only
on its key. Table patterns are grayscale fields in the table's metric frame; colours are applied
per frame after warping, so a new table colour costs nothing and a handful of cached pattern
variants serve thousands of randomised scenes.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

TABLE_TEXTURES: tuple[str, ...] = ("wood", "cloth", "plain", "checker", "granite")
#: Distinct cached patterns per table texture; a table's seed picks one (and a flip of it).
PATTERN_VARIANTS = 6
#: Texel size of the finest table pattern level (m) and the floor margin around the table (m).
TABLE_TEXEL = 0.001
TABLE_MARGIN = 0.35


def stable_seed(*parts: object) -> int:
    """A 32-bit seed from a key, stable across processes (``hash()`` of str is salted)."""
    return zlib.crc32("|".join(map(str, parts)).encode())


def value_noise(
    shape: tuple[int, int], cell: float, rng: np.random.Generator, anisotropy: float = 1.0
) -> np.ndarray:
    """Smooth noise, zero mean and unit-ish std, with features about ``cell`` pixels across.

    ``anisotropy`` > 1 stretches features along x (wood grain, banana streaks).
    """
    h, w = shape
    cx = max(cell * anisotropy, 1.0)
    cy = max(cell, 1.0)
    gh, gw = int(np.ceil(h / cy)) + 3, int(np.ceil(w / cx)) + 3
    grid = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(grid, (int(gw * cx), int(gh * cy)), interpolation=cv2.INTER_CUBIC)
    return np.ascontiguousarray(big[:h, :w])


def fbm(
    shape: tuple[int, int],
    cell: float,
    rng: np.random.Generator,
    octaves: int = 4,
    gain: float = 0.5,
    anisotropy: float = 1.0,
) -> np.ndarray:
    """Fractal noise: octaves of :func:`value_noise`, normalised to zero mean and unit std."""
    out = np.zeros(shape, np.float32)
    amp = 1.0
    for i in range(octaves):
        c = cell / (2**i)
        if c < 0.75:
            break
        out += amp * value_noise(shape, c, rng, anisotropy)
        amp *= gain
    out -= out.mean()
    std = float(out.std())
    return out / std if std > 1e-8 else out


@dataclass(frozen=True)
class TablePattern:
    """A table surface in the table frame: ``field[..., 0]`` mixes the two table colours
    (0 = first, 1 = second), ``field[..., 1]`` is a brightness factor around 1.

    ``levels`` is a mip pyramid (texel sizes ``TABLE_TEXEL * 2**k``) so far-away views do not
    alias. Texel (0, 0) sits at table point (-TABLE_MARGIN, -TABLE_MARGIN).
    """

    levels: tuple[np.ndarray, ...]

    def level_for(self, metres_per_pixel: float) -> tuple[np.ndarray, float]:
        """The coarsest level still finer than the view (and its texel size in metres)."""
        k = 0
        while k + 1 < len(self.levels) and TABLE_TEXEL * 2 ** (k + 1) <= metres_per_pixel:
            k += 1
        return self.levels[k], TABLE_TEXEL * 2**k


def _wood(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    yy = np.arange(h, dtype=np.float32)[:, None]
    plank_w = rng.uniform(90, 150)
    off = rng.uniform(0, plank_w)
    plank = np.floor((yy + off) / plank_w)
    n_planks = int(plank.max()) + 2
    tint = rng.normal(0, 0.08, n_planks).astype(np.float32)
    phase = rng.uniform(0, 1000, n_planks).astype(np.float32)
    pi = plank.astype(np.int64).ravel()
    warp = fbm((h, w), 160, rng, octaves=3, anisotropy=6.0)
    local = yy + phase[pi][:, None] + 9.0 * warp
    rings = 0.5 + 0.5 * np.sin(local * (2 * np.pi / rng.uniform(9, 16)))
    rings = rings**3
    grain = fbm((h, w), 6, rng, octaves=3, anisotropy=25.0)
    t = 0.25 + 0.45 * rings + 0.12 * grain + tint[pi][:, None]
    # Plank seams: thin dark grooves between planks.
    pos = (yy + off) % plank_w
    seam = np.minimum(pos, plank_w - pos)
    shade = 1.0 - 0.35 * np.exp(-(seam**2) / 2.0) + 0.03 * fbm((h, w), 40, rng, octaves=2)
    return np.clip(t, 0, 1), np.broadcast_to(shade, (h, w))


def _cloth(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cell = rng.uniform(14, 28)
    gingham = rng.random() < 0.6
    fuzz = fbm((h, w), 2, rng, octaves=2)
    folds = fbm((h, w), 260, rng, octaves=3)
    if gingham:
        sx = ((xx // cell) % 2).astype(np.float32)
        sy = ((yy // cell) % 2).astype(np.float32)
        t = 0.5 * (sx + sy)
        soft = cv2.GaussianBlur(t, (0, 0), 0.8)
        t = np.clip(soft + 0.04 * fuzz, 0, 1)
    else:
        t = np.clip(0.15 + 0.08 * folds + 0.05 * fuzz, 0, 1)
    weave = 0.5 + 0.5 * np.sin(xx * 2.1) * np.sin(yy * 2.1)
    shade = 1.0 + 0.04 * weave + 0.05 * fuzz + 0.06 * folds
    return t, shade


def _plain(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    low = fbm((h, w), 220, rng, octaves=3)
    fine = fbm((h, w), 3, rng, octaves=2)
    t = np.clip(0.3 + 0.12 * low, 0, 1)
    shade = 1.0 + 0.025 * fine + 0.03 * low
    return t, shade


def _checker(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cell = rng.uniform(35, 70)
    t = (((xx // cell) + (yy // cell)) % 2).astype(np.float32)
    t = cv2.GaussianBlur(t, (0, 0), 0.7)
    wear = fbm((h, w), 120, rng, octaves=3)
    shade = 1.0 + 0.04 * wear + 0.02 * fbm((h, w), 3, rng, octaves=2)
    return np.clip(t + 0.05 * wear, 0, 1), shade


def _granite(h: int, w: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    speck = fbm((h, w), 2.5, rng, octaves=2)
    blot = fbm((h, w), 18, rng, octaves=3)
    t = np.clip(0.45 + 0.08 * blot + 0.3 * np.tanh(1.5 * speck), 0, 1)
    t[speck > 1.9] = 1.0
    t[speck < -2.1] = 0.0
    shade = 1.0 + 0.03 * fbm((h, w), 200, rng, octaves=2)
    return t, shade


_PATTERNS = {
    "wood": _wood,
    "cloth": _cloth,
    "plain": _plain,
    "checker": _checker,
    "granite": _granite,
}


@lru_cache(maxsize=len(TABLE_TEXTURES) * PATTERN_VARIANTS)
def table_pattern(texture: str, variant: int, width: float, depth: float) -> TablePattern:
    """The cached pattern ``variant`` of a table ``texture`` covering the table and its margin."""
    if texture not in _PATTERNS:
        raise KeyError(f"unknown table texture {texture!r}; valid: {', '.join(TABLE_TEXTURES)}")
    rng = np.random.default_rng(stable_seed("table", texture, variant))
    w = int(np.ceil((width + 2 * TABLE_MARGIN) / TABLE_TEXEL))
    h = int(np.ceil((depth + 2 * TABLE_MARGIN) / TABLE_TEXEL))
    t, shade = _PATTERNS[texture](h, w, rng)
    base = np.dstack([t, shade]).astype(np.float32)
    levels = [base]
    while min(levels[-1].shape[:2]) > 64 and len(levels) < 5:
        levels.append(cv2.pyrDown(levels[-1]))
    for lv in levels:
        lv.setflags(write=False)
    return TablePattern(tuple(levels))
