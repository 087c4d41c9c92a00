"""PCA features from probability maps: principal point/line, robustness, sign convention."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.composer.features import (
    Features,
    TargetNotFound,
    canonical_direction,
    extract_features,
)

H, W = 160, 200


def ellipse_map(cx: float, cy: float, a: int, b: int, angle_deg: float) -> np.ndarray:
    img = np.zeros((H, W), np.uint8)
    cv2.ellipse(img, ((cx, cy), (2 * a, 2 * b), angle_deg), 255, -1)
    return img.astype(np.float32) / 255.0


def rect_map(cx: float, cy: float, length: float, width: float, angle_deg: float) -> np.ndarray:
    img = np.zeros((H, W), np.uint8)
    box = cv2.boxPoints(((cx, cy), (length, width), angle_deg))
    cv2.fillPoly(img, [np.round(box).astype(np.int32)], 255)
    return img.astype(np.float32) / 255.0


def axis_angle_error_deg(d: np.ndarray, angle_deg: float) -> float:
    """Angle between axis ``d`` and the axis at ``angle_deg`` (image coords), modulo 180."""
    ref = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    return math.degrees(math.acos(min(1.0, abs(float(d @ ref)))))


@settings(max_examples=40, deadline=None)
@given(
    cx=st.floats(70, 130),
    cy=st.floats(60, 100),
    a=st.integers(25, 45),
    ratio=st.floats(0.2, 0.6),
    angle=st.floats(0, 180),
)
def test_pca_recovers_an_ellipse(cx: float, cy: float, a: int, ratio: float, angle: float) -> None:
    b = max(4, round(a * ratio))
    f = extract_features(ellipse_map(cx, cy, a, b, angle))
    assert isinstance(f, Features)
    np.testing.assert_allclose(f.point, [cx, cy], atol=0.6)
    assert axis_angle_error_deg(f.direction, angle) < 1.5
    # a filled ellipse's variance along a semi-axis s is s^2 / 4 (the raster adds ~half a pixel)
    assert f.eigenvalues[0] == pytest.approx((a + 0.5) ** 2 / 4, rel=0.06)
    assert f.eigenvalues[1] == pytest.approx((b + 0.5) ** 2 / 4, rel=0.2)
    assert f.eigenvalues[0] >= f.eigenvalues[1]
    np.testing.assert_allclose(np.linalg.norm(f.direction), 1.0)
    assert abs(float(f.direction @ f.minor_direction)) < 1e-12
    # the principal line passes through the point along the direction
    assert abs(float(f.line @ f.point_h)) < 1e-9
    assert abs(float(f.line @ np.append(f.point + 10 * f.direction, 1.0))) < 1e-9
    assert abs(float(f.minor_line @ np.append(f.point + 10 * f.minor_direction, 1.0))) < 1e-9


@settings(max_examples=30, deadline=None)
@given(angle=st.floats(0, 180), length=st.floats(60, 110), width=st.floats(8, 20))
def test_pca_recovers_a_rotated_rectangle(angle: float, length: float, width: float) -> None:
    f = extract_features(rect_map(100.0, 80.0, length, width, angle))
    assert isinstance(f, Features)
    np.testing.assert_allclose(f.point, [100.0, 80.0], atol=0.8)
    assert axis_angle_error_deg(f.direction, angle) < 2.0
    assert f.eigenvalues[0] == pytest.approx(length**2 / 12, rel=0.1)
    assert f.elongation > 2.0


def test_direction_sign_points_up_or_follows_the_previous_frame() -> None:
    for angle in (10.0, 80.0, 100.0, 170.0):
        f = extract_features(rect_map(100, 80, 90, 12, angle))
        assert isinstance(f, Features)
        assert f.direction[1] < 0.0  # up the image
    horizontal = extract_features(rect_map(100, 80, 90, 12, 0.0))
    assert isinstance(horizontal, Features) and horizontal.direction[0] > 0.0
    down = np.array([0.2, 1.0])
    f = extract_features(rect_map(100, 80, 90, 12, 60.0), previous_direction=down)
    assert isinstance(f, Features) and float(f.direction @ down) > 0.0
    np.testing.assert_allclose(canonical_direction(np.array([0.0, 3.0])), [0.0, -1.0])


def test_empty_and_tiny_masks_are_not_found_with_a_reason() -> None:
    empty = extract_features(np.zeros((H, W)))
    assert isinstance(empty, TargetNotFound)
    assert empty.reason == "no pixels above 0.5" and empty.support == 0
    tiny = np.zeros((H, W))
    tiny[50:53, 60:64] = 0.9  # 12 pixels
    result = extract_features(tiny)
    assert isinstance(result, TargetNotFound)
    assert result.reason == "only 12 pixels above 0.5 (need 50)" and result.support == 12
    assert isinstance(extract_features(tiny, min_support=10), Features)
    # the threshold is strict, as in the paper (M > 0.5)
    assert isinstance(extract_features(np.full((H, W), 0.5)), TargetNotFound)


def test_largest_component_ignores_a_small_blob() -> None:
    m = ellipse_map(60.0, 80.0, 35, 10, 30.0)
    main_area = int((m > 0.5).sum())
    m[10:20, 170:190] = 1.0  # a 200-pixel false positive far away
    plain = extract_features(m)
    robust = extract_features(m, largest_component=True)
    assert isinstance(plain, Features) and isinstance(robust, Features)
    assert np.linalg.norm(plain.point - [60, 80]) > 5.0  # dragged by the blob
    np.testing.assert_allclose(robust.point, [60, 80], atol=0.6)
    assert robust.support == main_area
    assert axis_angle_error_deg(robust.direction, 30.0) < 1.5
    # min_support applies to the kept component
    specks = np.zeros((H, W))
    specks[10:15, 10:15] = 1.0
    specks[100:106, 100:106] = 1.0
    lost = extract_features(specks, largest_component=True)
    assert isinstance(lost, TargetNotFound)
    assert lost.reason == "only 36 pixels above 0.5 in the largest component (need 50)"


def test_previous_point_tracks_the_blob_it_came_from() -> None:
    """A segmenter that lights up a bigger second object must not pull the servo over to it."""
    m = ellipse_map(60.0, 80.0, 20, 8, 30.0)  # the target, smaller
    m = np.maximum(m, ellipse_map(140.0, 110.0, 32, 12, -20.0))  # a bigger distractor
    big = extract_features(m, largest_component=True)
    kept = extract_features(m, largest_component=True, previous_point=np.array([64.0, 84.0]))
    assert isinstance(big, Features) and isinstance(kept, Features)
    np.testing.assert_allclose(big.point, [140, 110], atol=0.6)  # the largest blob
    np.testing.assert_allclose(kept.point, [60, 80], atol=0.6)  # the one it was tracking
    # A blob below min_support is never the tracked one, however near.
    m[75:79, 60:64] = 1.0
    near_speck = extract_features(m, largest_component=True, previous_point=np.array([61.0, 77.0]))
    assert isinstance(near_speck, Features) and near_speck.support > 50


def test_soft_probabilities_and_custom_threshold() -> None:
    m = ellipse_map(100.0, 80.0, 40, 12, 45.0) * 0.7
    assert isinstance(extract_features(m), Features)
    assert isinstance(extract_features(m, threshold=0.8), TargetNotFound)


def test_elongation_of_disc_and_line() -> None:
    disc = extract_features(ellipse_map(100, 80, 30, 30, 0.0))
    assert isinstance(disc, Features) and disc.elongation < 1.03
    line = np.zeros((H, W))
    line[80, 20:180] = 1.0
    f = extract_features(line)
    assert isinstance(f, Features) and math.isinf(f.elongation)
    np.testing.assert_allclose(f.direction, [1.0, 0.0])


def test_bad_inputs_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="2-D"):
        extract_features(np.zeros((4, 4, 3)))
    with pytest.raises(ValueError, match="NaN"):
        extract_features(np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match="min_support"):
        extract_features(np.zeros((4, 4)), min_support=0)
