"""Geometric constraints: zero exactly when the geometry holds, in pixels / sines when normalised,
stacked by compose(), and drawn by the overlay."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from services.composer import (
    CONSTRAINTS,
    Composition,
    Heuristics,
    TargetNotFound,
    compose,
    compose_features,
    draw_overlay,
)
from services.composer.constraints import (
    foot_of_perpendicular,
    line_direction,
    line_through,
    line_to_line,
    line_to_line_raw,
    line_to_line_sum_raw,
    normalize_line,
    parallel,
    parallel_raw,
    point_to_line,
    point_to_line_raw,
    point_to_point,
)

coord = st.floats(-500, 500, allow_nan=False)
point = st.tuples(coord, coord).map(np.array)
offset = st.floats(0.5, 200).flatmap(lambda d: st.sampled_from([d, -d]))
angle = st.floats(-math.pi, math.pi)


def rot(v: np.ndarray, theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Signed distance of p from line a->b by the 2-D cross product (independent formula)."""
    d = b - a
    return float((d[0] * (p[1] - a[1]) - d[1] * (p[0] - a[0])) / np.linalg.norm(d))


# --------------------------------------------------------------------------- single constraints


@given(f1=point, f2=point)
def test_p2p_is_zero_iff_points_coincide(f1: np.ndarray, f2: np.ndarray) -> None:
    np.testing.assert_allclose(point_to_point(f1, f1), 0.0, atol=0)
    np.testing.assert_allclose(point_to_point(f1, f2), f2 - f1, atol=1e-9)
    # homogeneous scale does not matter
    np.testing.assert_allclose(point_to_point(3 * np.append(f1, 1), f2), f2 - f1, atol=1e-9)


@given(f2=point, f3=point, t=st.floats(-2, 3), d=offset)
def test_p2l_zero_on_the_line_and_pixel_distance_off_it(
    f2: np.ndarray, f3: np.ndarray, t: float, d: float
) -> None:
    assume(np.linalg.norm(f3 - f2) > 1.0)
    line = line_through(f2, f3)
    on = f2 + t * (f3 - f2)
    assert abs(point_to_line(on, line)) < 1e-6
    n = normalize_line(line)[:2]
    off = on + d * n
    assert point_to_line(off, line) == pytest.approx(d, abs=1e-6)
    assert point_to_line(off, line) == pytest.approx(distance(off, f2, f3), abs=1e-6)
    # unnormalised = normalised * |(a, b)| = normalised * |f3 - f2|
    raw = point_to_line_raw(off, f2, f3)
    assert raw == pytest.approx(d * np.linalg.norm(f3 - f2), rel=1e-6, abs=1e-4)
    assert np.linalg.norm(foot_of_perpendicular(off, line) - on) < 1e-6


@given(f3=point, f4=point, s1=st.floats(-2, 2), s2=st.floats(-2, 2), d=offset)
def test_l2l_zero_iff_both_points_on_the_line(
    f3: np.ndarray, f4: np.ndarray, s1: float, s2: float, d: float
) -> None:
    assume(np.linalg.norm(f4 - f3) > 1.0)
    l34 = line_through(f3, f4)
    f1, f2 = f3 + s1 * (f4 - f3), f3 + s2 * (f4 - f3)
    np.testing.assert_allclose(line_to_line(f1, f2, l34), 0.0, atol=1e-6)
    n = normalize_line(l34)[:2]
    e = line_to_line(f1 + d * n, f2, l34)
    np.testing.assert_allclose(e, [d, 0.0], atol=1e-6)
    raw = line_to_line_raw(f1 + d * n, f2, f3, f4)
    np.testing.assert_allclose(raw, e * np.linalg.norm(f4 - f3), rtol=1e-6, atol=1e-4)


def test_l2l_sum_form_cancels_where_the_vector_does_not() -> None:
    f3, f4 = np.array([0.0, 0.0]), np.array([0.0, 10.0])  # the line x = 0
    f1, f2 = np.array([-5.0, 0.0]), np.array([5.0, 10.0])  # crosses it at its midpoint
    assert line_to_line_sum_raw(f1, f2, f3, f4) == 0.0
    np.testing.assert_allclose(line_to_line(f1, f2, line_through(f3, f4)), [5.0, -5.0])


@given(p=point, q=point, theta=angle, shift=point, scale=st.floats(0.1, 10))
def test_par_is_the_signed_sine_with_the_180_degree_ambiguity_removed(
    p: np.ndarray, q: np.ndarray, theta: float, shift: np.ndarray, scale: float
) -> None:
    assume(np.linalg.norm(q - p) > 1.0)
    d = q - p
    l12 = line_through(p, q)
    f3 = p + shift
    f4 = f3 + scale * rot(d, theta)
    l34 = line_through(f3, f4)
    wrapped = (theta + math.pi / 2) % math.pi - math.pi / 2  # [-90, 90)
    expected = math.sin(wrapped)
    if abs(abs(wrapped) - math.pi / 2) < 1e-6:
        expected = 1.0  # exactly perpendicular maps to +90
    assert parallel(l12, l34) == pytest.approx(expected, abs=1e-7)
    # either line's orientation (point order) does not matter
    assert parallel(l12, -l34) == pytest.approx(parallel(l12, l34), abs=1e-12)
    assert parallel(line_through(q, p), l34) == pytest.approx(parallel(l12, l34), abs=1e-7)
    # the raw form scales with both lengths and keeps the orientation-dependent sign
    raw = parallel_raw(p, q, f3, f4)
    norm = np.linalg.norm(d) * np.linalg.norm(f4 - f3)
    assert raw / norm == pytest.approx(math.sin(theta), abs=1e-6)
    assert parallel_raw(p, q, f4, f3) == pytest.approx(-raw, rel=1e-9, abs=1e-6)


@given(p=point, q=point, shift=point, k=st.floats(-5, 5))
def test_par_zero_for_parallel_and_antiparallel_lines(
    p: np.ndarray, q: np.ndarray, shift: np.ndarray, k: float
) -> None:
    assume(np.linalg.norm(q - p) > 1.0 and abs(k) > 0.1)
    l12 = line_through(p, q)
    l34 = line_through(p + shift, p + shift + k * (q - p))
    assert abs(parallel(l12, l34)) < 1e-9
    tilted = line_through(p + shift, p + shift + k * rot(q - p, 0.05))
    assert abs(parallel(l12, tilted)) == pytest.approx(math.sin(0.05), rel=1e-6)


def test_par_sign_is_clockwise_positive_on_screen() -> None:
    up = line_through((100, 150), (100, 50))
    leaning_right = line_through((100, 150), (110, 50))  # top to the right
    assert parallel(up, leaning_right) > 0
    assert parallel(up, line_through((100, 150), (90, 50))) < 0
    np.testing.assert_allclose(line_direction(up), [0.0, -1.0])


def test_degenerate_geometry_raises() -> None:
    with pytest.raises(ValueError, match="degenerate"):
        normalize_line(line_through((1, 2), (1, 2)))
    with pytest.raises(ValueError, match="infinity"):
        point_to_point(np.array([1.0, 0.0, 0.0]), (0, 0))


# --------------------------------------------------------------------------- composition

H, W = 240, 320


def bar(cx: float, cy: float, angle_from_vertical_deg: float, length: float = 140) -> np.ndarray:
    """A probability map of a 12 px wide bar; positive angles lean its top to the right."""
    t = math.radians(angle_from_vertical_deg)
    d = np.array([math.sin(t), -math.cos(t)])  # along the bar, pointing up
    ys, xs = np.mgrid[0:H, 0:W]
    rx, ry = xs - cx, ys - cy
    along = rx * d[0] + ry * d[1]
    across = -rx * d[1] + ry * d[0]
    return ((np.abs(along) <= length / 2) & (np.abs(across) <= 6)).astype(np.float32)


def test_labels_weights_and_stacking() -> None:
    c = compose(bar(160, 120, 0), ["p2p", "par"])
    assert c.found and c.reason == ""
    assert c.labels == ("p2p.x", "p2p.y", "par")
    assert c.error is not None and c.raw is not None and c.error.shape == (3,)
    np.testing.assert_allclose(c.weights, [1.0, 1.0, W / 4])
    np.testing.assert_allclose(c.error, c.raw * c.weights)
    every = compose(bar(160, 120, 0), list(CONSTRAINTS))
    assert every.labels == ("p2p.x", "p2p.y", "p2l", "l2l.f1", "l2l.f2", "par")
    np.testing.assert_array_equal(every.pixel_components, [1, 1, 1, 1, 1, 0])
    weighted = compose(
        bar(160, 120, 0), ["p2l", "par"], Heuristics(par_scale_px=10.0, weights={"p2l": 2.0})
    )
    np.testing.assert_allclose(weighted.weights, [2.0, 10.0])


def test_aligned_target_gives_zero_errors() -> None:
    # a vertical bar on the centre line through the end-effector point (W/2, 4H/5)
    c = compose(bar(W / 2, 4 * H / 5 - 20, 0), ["p2l", "l2l", "par"])
    assert c.found
    assert c.raw is not None
    np.testing.assert_allclose(c.raw, 0.0, atol=0.6)
    centred = compose(bar(W / 2, 4 * H / 5, 90, length=60), ["p2p"])
    assert centred.raw is not None
    np.testing.assert_allclose(centred.raw, 0.0, atol=0.6)


@settings(max_examples=20, deadline=None)
@given(dx=st.floats(-60, 60), tilt=st.floats(-40, 40))
def test_errors_track_offset_and_tilt(dx: float, tilt: float) -> None:
    cx, cy = W / 2 + dx, 120.0
    c = compose(bar(cx, cy, tilt), ["p2p", "p2l", "l2l", "par"])
    assert c.found and c.raw is not None and c.features is not None
    v = c.values
    assert v["p2p.x"] == pytest.approx(dx, abs=1.0)
    assert v["p2p.y"] == pytest.approx(cy - 4 * H / 5, abs=1.0)
    assert v["par"] == pytest.approx(math.sin(math.radians(tilt)), abs=0.02)
    assert c.par_deg == pytest.approx(tilt, abs=1.2)
    # p2l and l2l are pixel distances from the principal line (independent formula)
    p, d = c.features.point, c.features.direction
    ee = np.array([W / 2, 4 * H / 5])
    assert v["p2l"] == pytest.approx(distance(ee, p, p + d), abs=1e-6)
    for label, y in (("l2l.f1", H / 5), ("l2l.f2", 4 * H / 5)):
        assert v[label] == pytest.approx(distance(np.array([W / 2, y]), p, p + d), abs=1e-6)
    assert c.error_px == pytest.approx(np.linalg.norm(c.raw[:5]))


def test_unknown_and_duplicate_constraints_raise() -> None:
    with pytest.raises(
        ValueError,
        match=r"unknown constraint\(s\) \['p2x'\]; valid: \['p2p', 'p2l', 'l2l', 'par'\]",
    ):
        compose(bar(160, 120, 0), ["p2p", "p2x"])
    with pytest.raises(ValueError, match="duplicates"):
        compose(bar(160, 120, 0), ["par", "par"])
    with pytest.raises(ValueError, match="at least one"):
        compose(bar(160, 120, 0), [])
    with pytest.raises(ValueError, match="unknown constraint weights"):
        Heuristics(weights={"angle": 1.0})
    assert compose(bar(160, 120, 0), "par").labels == ("par",)


def test_not_found_is_explicit() -> None:
    c = compose(np.zeros((H, W)), ["p2p", "par"])
    assert not c.found and c.error is None and c.raw is None
    assert c.reason == "no pixels above 0.5"
    assert c.error_px is None and c.par_deg is None and c.values == {}
    assert c.labels == ("p2p.x", "p2p.y", "par")
    assert "ee" in c.keypoints.points and "ee_line" in c.keypoints.lines
    direct = compose_features(TargetNotFound("camera dropped"), ["p2p"], (H, W))
    assert direct.reason == "camera dropped"


def test_round_blob_refuses_line_constraints_but_not_p2p() -> None:
    disc = np.zeros((H, W), np.float32)
    cv2.circle(disc, (160, 120), 30, 1.0, -1)
    line_task = compose(disc, ["p2p", "par"])
    assert not line_task.found and "axis ratio" in line_task.reason
    assert compose(disc, ["p2p"]).found
    assert compose(disc, ["par"], Heuristics(min_line_elongation=1.0)).found


def test_only_par_has_no_pixel_norm() -> None:
    c = compose(bar(160, 120, 10), ["par"])
    assert c.found and c.error_px is None
    assert c.par_deg == pytest.approx(10.0, abs=1.0)


def test_previous_direction_keeps_line_signs_continuous() -> None:
    near_horizontal = bar(160, 120, 89.0)
    first = compose(near_horizontal, ["p2l"])
    assert first.features is not None
    flipped = compose(bar(160, 120, 91.0), ["p2l"], previous_direction=first.features.direction)
    plain = compose(bar(160, 120, 91.0), ["p2l"])
    assert first.raw is not None and flipped.raw is not None and plain.raw is not None
    assert np.sign(flipped.raw[0]) == np.sign(first.raw[0])  # continuous through horizontal
    assert np.sign(plain.raw[0]) == -np.sign(first.raw[0])  # the "up" convention flips there


# --------------------------------------------------------------------------- overlay


def test_overlay_draws_without_touching_the_input() -> None:
    rgb = np.full((H, W, 3), 30, np.uint8)
    prob = bar(200, 100, 20)
    c = compose(prob, ["p2p", "par"])
    before = rgb.copy()
    out = draw_overlay(rgb, prob, c)
    np.testing.assert_array_equal(rgb, before)
    assert out.shape == rgb.shape and out.dtype == np.uint8
    changed = np.any(out != rgb, axis=2)
    assert changed[prob > 0.5].mean() > 0.9  # the mask is tinted
    ee = (int(W / 2), int(4 * H / 5))
    assert changed[ee[1], ee[0]]  # the end-effector marker
    assert c.features is not None
    px, py = np.round(c.features.point).astype(int)
    assert tuple(out[py, px]) == (255, 0, 255)  # the principal point
    lost = draw_overlay(rgb, None, compose(np.zeros((H, W)), ["p2p"]))
    assert np.any(lost != rgb)
    with pytest.raises(ValueError, match="does not match"):
        draw_overlay(rgb, np.zeros((10, 10)), c)
    with pytest.raises(ValueError, match="made for"):
        draw_overlay(np.zeros((10, 10, 3), np.uint8), None, c)
    assert isinstance(c, Composition)
