"""Kinematics of the planar 3R arm: FK/IK round trips, Jacobian, limits, workspace."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.sim.arm import (
    ArmGeometry,
    IKError,
    JointLimitError,
    OutOfReachError,
    forward_kinematics,
    gripper_frame,
    inverse_kinematics,
    is_reachable,
    jacobian,
    joint_positions,
    wrap_angle,
)

GEOM = ArmGeometry()


def joints_within_limits(margin: float = 0.0) -> st.SearchStrategy[np.ndarray]:
    return st.tuples(
        *(
            st.floats(lo + margin, hi - margin, allow_nan=False, allow_infinity=False)
            for lo, hi in GEOM.joint_limits
        )
    ).map(lambda t: np.array(t, dtype=np.float64))


def test_zero_configuration_points_up_the_table() -> None:
    pts = joint_positions(GEOM, [0.0, 0.0, 0.0])
    bx, by, _ = GEOM.base_pose
    l1, l2, l3 = GEOM.link_lengths
    np.testing.assert_allclose(pts[:, 0], bx, atol=1e-12)
    np.testing.assert_allclose(pts[:, 1], [by, by + l1, by + l1 + l2, by + l1 + l2 + l3])
    np.testing.assert_allclose(forward_kinematics(GEOM, [0, 0, 0]), [bx, pts[-1, 1], math.pi / 2])


def test_positive_joint_turns_counter_clockwise() -> None:
    # Shoulder +90 degrees from straight up the table: the arm points to -x.
    x, y, heading = forward_kinematics(GEOM, [math.pi / 2, 0.0, 0.0])
    assert x < GEOM.base_pose[0] - 0.8
    assert y == pytest.approx(GEOM.base_pose[1])
    assert heading == pytest.approx(-math.pi)


@settings(max_examples=200, deadline=None)
@given(joints_within_limits())
def test_fk_ik_round_trip(q: np.ndarray) -> None:
    pose = forward_kinematics(GEOM, q)
    q_any = inverse_kinematics(GEOM, pose, elbow=None, q_ref=q)
    np.testing.assert_allclose(forward_kinematics(GEOM, q_any)[:2], pose[:2], atol=1e-9)
    assert abs(wrap_angle(forward_kinematics(GEOM, q_any)[2] - pose[2])) < 1e-9
    if abs(q[1]) > 1e-4:  # away from the stretched-out singularity the branch is unique
        elbow = "up" if q[1] < 0 else "down"
        np.testing.assert_allclose(inverse_kinematics(GEOM, pose, elbow=elbow), q, atol=1e-7)
        np.testing.assert_allclose(q_any, q, atol=1e-7)


@settings(max_examples=100, deadline=None)
@given(joints_within_limits())
def test_jacobian_matches_finite_differences(q: np.ndarray) -> None:
    eps = 1e-6
    numeric = np.zeros((3, 3))
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = eps
        hi, lo = forward_kinematics(GEOM, q + dq), forward_kinematics(GEOM, q - dq)
        diff = hi - lo
        diff[2] = wrap_angle(diff[2])
        numeric[:, j] = diff / (2 * eps)
    np.testing.assert_allclose(jacobian(GEOM, q), numeric, atol=1e-6)


def test_ik_out_of_reach_raises_with_distances() -> None:
    with pytest.raises(OutOfReachError, match="from the shoulder"):
        inverse_kinematics(GEOM, (2.0, 2.0, 0.0))
    assert not is_reachable(GEOM, (2.0, 2.0, 0.0))


def test_ik_beyond_limits_raises_and_names_the_joint() -> None:
    # Reaching up the table while pointing back at the base needs the wrist folded past 2 rad.
    pose = (0.45, 0.5, -math.pi / 2)
    for elbow in ("up", "down"):
        with pytest.raises(JointLimitError, match="wrist"):
            inverse_kinematics(GEOM, pose, elbow=elbow)
    with pytest.raises(JointLimitError):
        inverse_kinematics(GEOM, pose, elbow=None)
    assert issubclass(JointLimitError, IKError) and issubclass(IKError, ValueError)


def test_elbow_choice_picks_the_sign_of_the_elbow_angle() -> None:
    pose = (0.3, 0.35, math.pi / 2)
    up, down = (inverse_kinematics(GEOM, pose, elbow=e) for e in ("up", "down"))
    assert up[1] < 0 < down[1]
    # elbow-up puts the elbow on the counter-clockwise side of the shoulder->wrist line
    shoulder, elbow_up, wrist = joint_positions(GEOM, up)[:3]
    a, b = wrist - shoulder, elbow_up - shoulder
    assert a[0] * b[1] - a[1] * b[0] > 0


def test_nearest_branch_follows_the_reference() -> None:
    pose = (0.3, 0.35, math.pi / 2)
    down = inverse_kinematics(GEOM, pose, elbow="down")
    np.testing.assert_allclose(inverse_kinematics(GEOM, pose, elbow=None, q_ref=down), down)


def test_workspace_covers_the_table() -> None:
    headings = np.linspace(-math.pi, math.pi, 36, endpoint=False)
    for x in np.linspace(0.0, 0.9, 10):
        for y in np.linspace(0.0, 0.6, 7):
            assert any(is_reachable(GEOM, (x, y, h)) for h in headings), (x, y)
    # The middle of the table is reachable pointing straight up it with either elbow.
    for elbow in ("up", "down"):
        assert is_reachable(GEOM, (0.45, 0.3, math.pi / 2), elbow=elbow)


def test_gripper_frame_maps_approach_axis() -> None:
    q = np.array([0.3, -0.9, 0.4])
    frame = gripper_frame(GEOM, q)
    x, y, h = forward_kinematics(GEOM, q)
    ahead = frame @ np.array([0.1, 0.0, 1.0])
    np.testing.assert_allclose(ahead[:2], [x + 0.1 * math.cos(h), y + 0.1 * math.sin(h)])


def test_geometry_validation() -> None:
    with pytest.raises(ValueError, match="-pi < min < max < pi"):
        ArmGeometry(joint_limits=((-4.0, 0.0), (-1.0, 1.0), (-1.0, 1.0)))
    with pytest.raises(ValueError, match="positive"):
        ArmGeometry(link_lengths=(0.4, 0.0, 0.1))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        forward_kinematics(GEOM, [0.0, 0.0])
    assert GEOM.within_limits([0.0, 0.0, 0.0])
    assert not GEOM.within_limits([0.0, 3.0, 0.0])
    np.testing.assert_allclose(GEOM.clip([5.0, -5.0, 0.1]), [2.1, -2.8, 0.1])
