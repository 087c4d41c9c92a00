"""Builders of the food group: apple, pepper, lemon, banana, carrot.

Organic outlines (radial wobble, arcs and tapered ribbons) painted with streaks, spots, pores
and veins; one module per family so each reads on its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from services.world.shapes.build import Material, _Build, _c, _smooth
from services.world.shapes.outline import _normals, capped_ribbon, ellipse, radial, rotate
from services.world.textures import fbm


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


BUILDERS: dict[str, Callable[[_Build], None]] = {
    "apple": _apple,
    "pepper": _pepper,
    "lemon": _lemon,
    "carrot": _carrot,
    "banana": _banana,
}
