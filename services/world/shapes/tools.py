"""Builders of the tool group: knife, mug, spoon, hammer, scissors, spatula.

Mostly ribbons and rounded boxes, painted with the shared steel and wood finishes; one module
per family so each reads on its own.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.world.shapes.build import Material, _Build, _c, _paint_steel, _paint_wood, _smooth
from services.world.shapes.outline import capped_ribbon, circle, ellipse, ribbon, rounded_box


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


BUILDERS: dict[str, Callable[[_Build], None]] = {
    "knife": _knife,
    "mug": _mug,
    "spoon": _spoon,
    "hammer": _hammer,
    "scissors": _scissors,
    "spatula": _spatula,
}
