"""pymunk arm world: joint servo, limits, determinism, pushing, grasping and carrying."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from services.sim.arm import ArmGeometry, IKError, forward_kinematics, inverse_kinematics
from services.sim.physics import ArmPhysics, GripperError

HOME = (0.45, 0.30, math.pi / 2)  # grasp point mid-table, gripper pointing up the table


def box(width: float, depth: float) -> np.ndarray:
    """Rectangle centred on its frame: ``width`` along x, ``depth`` along y."""
    w, d = width / 2, depth / 2
    return np.array([[-w, -d], [w, -d], [w, d], [-w, d]])


def world_at_home() -> ArmPhysics:
    geom = ArmGeometry()
    return ArmPhysics(geom, q0=inverse_kinematics(geom, HOME, elbow="up"))


def test_starts_at_the_requested_pose_open_and_raised() -> None:
    arm = world_at_home()
    np.testing.assert_allclose(arm.ee_pose(), HOME, atol=1e-9)
    assert arm.finger_opening() == pytest.approx(arm.geometry.gripper.max_opening)
    assert not arm.gripper_lowered and arm.held_object is None


def test_motors_track_commanded_angles() -> None:
    arm = world_at_home()
    for target in ([0.6, -1.2, 0.5], [-0.4, 1.0, -0.8], [1.5, -2.0, 1.2]):
        used = arm.set_joint_targets(target)
        np.testing.assert_array_equal(used, target)
        assert arm.settle(max_time=4.0, tol=1e-3)
        np.testing.assert_allclose(arm.joint_angles(), target, atol=1e-3)
        np.testing.assert_allclose(arm.joint_rates(), 0.0, atol=1e-2)
        # the links stay joined: simulated points agree with forward kinematics
        fk = forward_kinematics(arm.geometry, arm.joint_angles())
        np.testing.assert_allclose(arm.ee_pose()[:2], fk[:2], atol=1e-4)


def test_joint_speed_is_limited() -> None:
    arm = world_at_home()
    arm.set_joint_targets(arm.joint_angles() + np.array([1.0, 0.0, 0.0]))
    peak = 0.0
    for _ in range(100):
        arm.step(0.01)
        peak = max(peak, abs(arm.joint_rates()[0]))
    assert peak <= arm.params.max_joint_speed[0] * 1.05
    assert peak >= arm.params.max_joint_speed[0] * 0.9


def test_joint_limits_hold_when_commanded_and_pushed_beyond() -> None:
    arm = world_at_home()
    lo, hi = arm.geometry.lower, arm.geometry.upper
    used = arm.set_joint_targets([3.0, 3.0, -3.0])
    np.testing.assert_allclose(used, [hi[0], hi[1], lo[2]])
    # every substep, not just the end, must stay inside the limits
    for _ in range(500):
        arm.step(arm.params.substep * 4)
        q = arm.joint_angles()
        assert np.all(q <= hi + 5e-3) and np.all(q >= lo - 5e-3)
    np.testing.assert_allclose(arm.joint_angles(), used, atol=2e-3)
    # a torque far above the motors' must not drive the shoulder through its stop
    for _ in range(300):
        arm.links[0].torque = 200.0
        arm.step(arm.params.substep)
        assert arm.joint_angles()[0] <= hi[0] + 0.01


def run_script() -> dict:
    arm = world_at_home()
    arm.add_object("cube", box(0.04, 0.04), (0.45, 0.30, 0.2), 0.1)
    arm.add_object("pen", box(0.015, 0.12), (0.56, 0.31, 0.1), 0.02)
    arm.lower_gripper()
    arm.close_gripper()
    arm.carry(0.05, 0.06)
    arm.set_joint_targets(arm.joint_angles() + np.array([-0.2, 0.1, 0.3]))
    for _ in range(37):
        arm.step(1.0 / 30.0)
    arm.open_gripper()
    return arm.state()


def test_same_inputs_give_identical_trajectories() -> None:
    first, second = run_script(), run_script()
    assert first == second
    assert first["time"] > 2.0


def test_step_accumulates_fractional_substeps() -> None:
    arm = world_at_home()
    for _ in range(30):
        arm.step(1.0 / 30.0)
    assert arm.time == pytest.approx(1.0)
    with pytest.raises(ValueError, match="dt"):
        arm.step(-0.1)


def sweep_right_finger_through(arm: ArmPhysics) -> np.ndarray:
    """Put a cube just right of the gripper and sweep the gripper 10 cm to the right."""
    start = arm.object_pose("cube").copy()
    result = arm.carry(0.10, 0.0, speed=0.1)
    assert result.reached
    return arm.object_pose("cube") - start


def test_lowered_finger_pushes_while_raised_gripper_passes_over() -> None:
    raised = world_at_home()
    raised.add_object("cube", box(0.03, 0.03), (0.55, 0.30, 0.0), 0.1)
    moved = sweep_right_finger_through(raised)
    np.testing.assert_allclose(moved, 0.0, atol=1e-12)

    lowered = world_at_home()
    lowered.add_object("cube", box(0.03, 0.03), (0.55, 0.30, 0.0), 0.1)
    lowered.lower_gripper()
    moved = sweep_right_finger_through(lowered)
    assert moved[0] > 0.03  # shoved along with the finger
    # once the finger backs off, table friction holds the cube where it was left
    assert lowered.carry(-0.03, 0.0).reached
    rest = lowered.object_pose("cube").copy()
    lowered.step(0.5)
    np.testing.assert_allclose(lowered.object_pose("cube"), rest, atol=1e-9)


def test_grasp_and_carry_10cm_without_slipping() -> None:
    arm = world_at_home()
    arm.add_object("cube", box(0.04, 0.04), (0.452, 0.305, 0.05), 0.1)
    arm.lower_gripper()
    result = arm.close_gripper()
    assert result.grasped and result.object_id == "cube"
    assert result.left_contacts == ("cube",) and result.right_contacts == ("cube",)
    assert 0.035 < result.opening < 0.05
    assert arm.state()["gripper"]["held"] == "cube"

    ref = arm.relative_pose("cube")
    start = arm.object_pose("cube").copy()
    moved = arm.carry(0.0, 0.10)  # 10 cm up the table, dragged over it (lowered)
    assert moved.reached and moved.held == "cube"
    assert moved.max_slip_m < 0.005
    assert arm.object_follows("cube", ref, tol_m=0.005)
    shift = arm.object_pose("cube")[:2] - start[:2]
    assert np.linalg.norm(shift) == pytest.approx(0.10, abs=0.005)

    arm.raise_gripper()  # lifted: carry sideways over the table
    moved = arm.carry(-0.10, 0.0)
    assert moved.reached and moved.max_slip_m < 0.005
    assert arm.object_follows("cube", ref, tol_m=0.005)

    arm.lower_gripper()
    assert arm.open_gripper() == "cube"
    assert arm.held_object is None
    assert arm.finger_opening() == pytest.approx(arm.geometry.gripper.max_opening, abs=1e-3)
    placed = arm.object_pose("cube").copy()
    arm.raise_gripper()
    arm.carry(0.0, -0.1)
    np.testing.assert_allclose(arm.object_pose("cube"), placed, atol=1e-9)  # left behind


def test_lifted_object_passes_over_others() -> None:
    arm = world_at_home()
    arm.add_object("cube", box(0.04, 0.04), (0.45, 0.30, 0.0), 0.1)
    arm.add_object("obstacle", box(0.04, 0.04), (0.45, 0.40, 0.0), 0.1)
    arm.lower_gripper()
    assert arm.close_gripper().object_id == "cube"
    arm.raise_gripper()
    before = arm.object_pose("obstacle").copy()
    assert arm.carry(0.0, 0.10).reached  # the held cube now sits on top of the obstacle
    np.testing.assert_allclose(arm.object_pose("obstacle"), before, atol=1e-12)
    with pytest.raises(GripperError, match="obstacle"):
        arm.lower_gripper()
    with pytest.raises(GripperError, match="obstacle"):
        arm.open_gripper()
    assert arm.held_object == "cube"


def test_closing_on_nothing_reports_nothing_grasped() -> None:
    arm = world_at_home()
    arm.add_object("far", box(0.04, 0.04), (0.2, 0.2, 0.0), 0.1)
    arm.lower_gripper()
    result = arm.close_gripper()
    assert not result.grasped and result.reason == "closed on nothing"
    assert result.opening < 1e-3
    raised = world_at_home()
    raised.add_object("cube", box(0.04, 0.04), (0.45, 0.30, 0.0), 0.1)
    result = raised.close_gripper()  # the object is between the fingers, but they pass over
    assert not result.grasped and "raised" in result.reason


def test_one_finger_contact_is_not_a_grasp() -> None:
    arm = world_at_home()
    # A heavy block in the left half of the gap (the left pad is on the -x side when the
    # gripper points up the table): the left finger stops on it, the right one closes past.
    arm.add_object("block", box(0.02, 0.03), (0.43, 0.30, 0.0), 20.0)
    arm.lower_gripper()
    result = arm.close_gripper()
    assert not result.grasped
    assert result.left_contacts == ("block",) and result.right_contacts == ()
    assert result.reason == "touched 'block' with the left finger only"


def test_lowering_onto_an_object_is_refused() -> None:
    arm = world_at_home()
    # straddles the right pad (at x ~ 0.49..0.50)
    arm.add_object("cube", box(0.03, 0.03), (0.50, 0.30, 0.0), 0.1)
    assert arm.gripper_blockers() == ("cube",)
    with pytest.raises(GripperError, match="cube"):
        arm.lower_gripper()
    assert not arm.gripper_lowered


def test_objects_validate_and_support_several_parts() -> None:
    arm = world_at_home()
    ell = [box(0.10, 0.02), [[0.03, 0.01], [0.05, 0.01], [0.05, 0.07]]]  # ragged parts
    arm.add_object("ell", ell, (0.2, 0.2, 0.3), 0.2)
    np.testing.assert_allclose(arm.object_pose("ell"), (0.2, 0.2, 0.3))
    assert arm.object_ids == ("ell",)
    with pytest.raises(ValueError, match="already exists"):
        arm.add_object("ell", box(0.02, 0.02), (0.8, 0.5, 0.0), 0.1)
    with pytest.raises(ValueError, match="overlaps"):
        arm.add_object("clash", box(0.05, 0.05), (0.21, 0.2, 0.0), 0.1)
    with pytest.raises(ValueError, match="degenerate"):
        arm.add_object("flat", [[0, 0], [0.1, 0], [0.2, 0]], (0.8, 0.5, 0.0), 0.1)
    with pytest.raises(KeyError, match="no object 'nope'"):
        arm.object_pose("nope")
    arm.remove_object("ell")
    assert arm.object_ids == ()


def test_unreachable_path_raises_before_moving() -> None:
    arm = world_at_home()
    q_before = arm.joint_angles()
    with pytest.raises(IKError):
        arm.move_ee((0.45, 1.5, math.pi / 2))
    np.testing.assert_array_equal(arm.joint_angles(), q_before)


def test_state_is_a_json_snapshot_for_rendering() -> None:
    arm = world_at_home()
    arm.add_object("cube", box(0.04, 0.04), (0.2, 0.2, 0.0), 0.1)
    state = json.loads(json.dumps(arm.state()))
    assert set(state) >= {"time", "joint_angles", "joint_positions", "ee_pose", "gripper"}
    np.testing.assert_allclose(state["ee_pose"], HOME, atol=1e-9)
    np.testing.assert_allclose(state["joint_positions"][-1], HOME[:2], atol=1e-9)
    left, right = (np.array(f) for f in state["gripper"]["fingers"])
    gap = right[:, 0].min() - left[:, 0].max()  # pointing +y: left pad at -x, right at +x
    assert gap == pytest.approx(arm.geometry.gripper.max_opening, abs=1e-9)
    cube = np.array(state["objects"]["cube"]["parts"][0])
    np.testing.assert_allclose(cube.mean(axis=0), (0.2, 0.2), atol=1e-12)
    assert state["objects"]["cube"]["held"] is False


def test_teleport_sets_pose_and_refuses_landing_on_objects() -> None:
    arm = world_at_home()
    q = inverse_kinematics(arm.geometry, (0.3, 0.4, 2.0), elbow="down")
    arm.teleport(q)
    np.testing.assert_allclose(arm.ee_pose(), (0.3, 0.4, 2.0), atol=1e-9)
    arm.add_object("cube", box(0.04, 0.04), (0.45, 0.30, 0.0), 0.1)
    arm.lower_gripper()
    # at HOME the pads straddle the 4 cm cube; a 2 cm opening would put them on it
    with pytest.raises(GripperError, match="cube"):
        arm.teleport(inverse_kinematics(arm.geometry, HOME, elbow="up"), opening=0.02)
    np.testing.assert_allclose(arm.ee_pose(), (0.3, 0.4, 2.0), atol=1e-9)
