"""The sim's robot (the plant) as the bus drives it: episodes from the scene's own start pose,
frames stamped when their state was reached, the oracle, the grasp judged by the robot and
the verdict against the referent, and recordings that survive prompts about nothing."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from services.bus.messages import JointCommand, TaskStatus
from services.sim.loop import LoopConfig, OracleSegmenter, run_grasp
from services.sim.robot import SimRobot
from services.sim.scenes import load_grasp_scene

pytestmark = pytest.mark.timeout(300)
SCENE = "seed:8"  # in view: a green apple, a yellow lemon, a yellow pepper; three more out of view


def gripper(robot: SimRobot, action: str) -> str | None:
    cmd = JointCommand(robot=robot.robot, frame_id=0, q_target=np.zeros(0), gripper=action,  # type: ignore[arg-type]
                       task_id="t1", hold=True)  # fmt: skip
    return robot.apply(cmd)


def test_frames_are_stamped_when_their_state_was_reached() -> None:
    robot = SimRobot("robot-0", load_grasp_scene(SCENE), LoopConfig(), video=False)
    a = robot.camera_frame(0)
    b = robot.camera_frame(1)  # nothing moved: the same state, the same stamp
    assert a.stamp_ns == b.stamp_ns and np.array_equal(a.image, b.image)
    q = robot.physics.joint_angles()
    robot.apply(JointCommand(robot="robot-0", frame_id=0, q_target=q + [0.05, 0.0, 0.0]))
    c = robot.camera_frame(2)
    assert c.stamp_ns > b.stamp_ns and not np.array_equal(c.image, b.image)
    assert robot.oracle_mask(2, "the laptop").max() == 0  # unknown: nothing is the truth
    assert robot.oracle_mask(2, "the purple mug").max() == 0  # absent: an empty mask
    with pytest.raises(LookupError, match="no longer cached"):
        robot.oracle_mask(999, "the yellow lemon")
    assert robot.oracle_mask(2, "the yellow lemon").max() == 255


def test_free_running_the_arm_moves_with_the_clock_and_reports_the_command_it_follows() -> None:
    """``sim --camera-rate``: a command only sets targets; :meth:`SimRobot.advance` moves the
    arm on the clock. Each state says which command it follows; an idle view is not redrawn."""
    t = [1_000]
    robot = SimRobot("robot-0", load_grasp_scene(SCENE), LoopConfig(), video=False,
                     clock_ns=lambda: t[0])  # fmt: skip
    js = robot.joint_state(0, robot.state_ns)
    assert js.tracks_commands and js.command_id is None  # no command applied yet
    first = robot.capture()
    t[0] += 10
    robot.advance(0.05)  # nothing commanded: nothing moves, the render is kept
    assert robot.capture() is first and robot.state_ns == t[0]
    q0 = robot.physics.joint_angles()
    robot.apply(JointCommand(robot="robot-0", frame_id=7, q_target=q0 + [0.1, 0.0, 0.0]),
                advance=False)  # fmt: skip
    assert np.allclose(robot.physics.joint_angles(), q0)  # no physics in apply
    assert robot.joint_state(1, t[0]).command_id == 7
    moved = []
    for _ in range(20):  # 0.4 s: the joint servo (kp 10/s) closes most of the gap
        t[0] += 20_000_000
        robot.advance(0.02)
        moved.append(float(robot.physics.joint_angles()[0] - q0[0]))
    assert 0 < moved[0] < moved[5] < moved[-1] and 0.08 < moved[-1] <= 0.1 + 1e-6
    assert robot.capture() is not first and robot.state_ns == t[0]


def test_a_non_finite_or_malformed_command_is_refused_not_applied() -> None:
    from services.bus.messages import ContractError

    robot = SimRobot("robot-0", load_grasp_scene(SCENE), LoopConfig(), video=False)
    q = robot.physics.joint_angles()
    for bad in ([np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0]):  # never even a message
        with pytest.raises(ContractError, match="finite"):
            JointCommand(robot="robot-0", frame_id=0, q_target=np.array(bad))
    note = robot.apply(JointCommand(robot="robot-0", frame_id=0, q_target=np.zeros(2)))
    assert note is not None and "ignored" in note
    assert np.array_equal(robot.physics.joint_angles(), q)


def test_the_grasp_and_the_verdict_reach_the_wire_and_the_report(tmp_path: Path) -> None:
    gscene = load_grasp_scene(SCENE)
    reference = run_grasp(gscene, OracleSegmenter(), LoopConfig(), prompt="the yellow lemon")
    assert reference.correct is True, reference.reason
    robot = SimRobot("robot-0", gscene, LoopConfig(), out_dir=tmp_path, video=False)
    note = robot.begin_task("t1", "the yellow lemon", True, ("p2p", "par"))
    assert "resolved" in note and "lemon" in note
    assert robot.joint_state(1, 0).referent == "lemon-1"
    # put the gripper over the lemon as the servo left it in the reference run
    q_end = reference.records[-1].q
    robot.apply(JointCommand(robot="robot-0", frame_id=0, q_target=np.array(q_end), task_id="t1"))
    assert gripper(robot, "lower") == "gripper lowered"
    js = robot.joint_state(1000, 0)
    assert js.gripper_lowered and js.grasped is None
    assert js.task_id == "t1" and js.verdict is None  # not judged yet
    assert "holding" in (gripper(robot, "close") or "")
    assert robot.joint_state(1001, 0).grasped == "lemon-1"
    assert "carried it 10 cm" in (gripper(robot, "raise") or "")
    js = robot.joint_state(1002, 0)
    assert js.verdict == "succeeded" and js.grasped == "lemon-1"  # the robot's own judgement
    status = TaskStatus(robot="robot-0", frame_id=9, task_id="t1", state="succeeded",
                        reason="grasped lemon-1 and lifted it", step=3)  # fmt: skip
    assert robot.on_status(status)
    report = robot.finish(status)
    assert report["success"] and report["correct"] is True and report["grasped"] == "lemon-1"
    saved = json.loads((tmp_path / "robot-0" / "t1" / "report.json").read_text())
    assert saved["correct"] is True and saved["referent"] == "lemon-1"
    assert robot.run is None


@pytest.mark.parametrize(
    "prompt", ["0", "the apple and the banana", "香蕉をつかんで", "the laptop"]
)
def test_a_prompt_about_nothing_records_a_clear_end(tmp_path: Path, prompt: str) -> None:
    """The recording (video, plot, report) works whatever the prompt names: no referent, many
    referents, non-ASCII, a word the world does not know."""
    robot = SimRobot("robot-0", load_grasp_scene(SCENE), LoopConfig(), out_dir=tmp_path)
    note = robot.begin_task("t1", prompt, True, ("p2p", "par"))
    assert note.startswith("referent ")
    frame = robot.camera_frame(1)
    from services.bus.messages import Constraints

    lost = Constraints(robot="robot-0", frame_id=2, source_frame_id=1,
                       source_stamp_ns=frame.stamp_ns, task_id="t1", found=False,
                       error=np.zeros(0), reason="target lost: no pixels above 0.5",
                       constraints=("p2p", "par"), labels=("p2p.x", "p2p.y", "par"),
                       image_shape=(224, 224))  # fmt: skip
    robot.on_constraints(lost, np.zeros((224, 224), np.uint8))
    gripper(robot, "lower")  # a gripper action records a still frame too
    status = TaskStatus(robot="robot-0", frame_id=3, task_id="t1", state="failed",
                        reason="target lost", step=1)  # fmt: skip
    assert robot.on_status(status)
    report = robot.finish(status)
    assert report["success"] is False and report["grasped"] is None
    assert report["referent_status"] in ("unknown", "absent") and report["correct"] is not False
    assert Path(report["files"]["video"]).stat().st_size > 1000
    assert Path(report["files"]["plot"]).is_file()
