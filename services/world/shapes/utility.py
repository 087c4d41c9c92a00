"""Builders of the utility and marker groups: tennis ball, umbrella, marker.

The odd ones out (a seamed sphere, a folded canopy with a J handle, a printed pen); one module
per family so each reads on its own.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.world.shapes.build import Material, _Build, _c, _paint_steel, _paint_wood
from services.world.shapes.outline import capped_ribbon, circle, ribbon, rounded_box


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


BUILDERS: dict[str, Callable[[_Build], None]] = {
    "tennis_ball": _tennis_ball,
    "umbrella": _umbrella,
    "marker": _marker,
}
