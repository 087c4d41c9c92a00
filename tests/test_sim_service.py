"""The sim service's robot, driven as the bus drives it, reproduces the in-process loop."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from services.bus.messages import JointCommand, MaskFrame, TaskSpec, TaskStatus
from services.composer.service import ComposerState
from services.servo import UIBVSController
from services.sim.loop import LoopConfig, OracleSegmenter, run_grasp
from services.sim.robot import SimRobot
from services.sim.scenes import load_grasp_scene

pytestmark = pytest.mark.timeout(120)
PROMPT = "grasp the yellow banana"


def drive(robot: SimRobot, max_steps: int = 150, prompt: str = PROMPT) -> tuple[int, str]:
    """What segmenter (oracle), composer and servo do over the bus, in one process.

    The oracle segments ``prompt``, which need not be what the task asked for."""
    cfg = robot.config
    composer = ComposerState(cfg.heuristics, track_target=cfg.track_target)
    composer.on_task(TaskSpec(robot=robot.robot, frame_id=0, task_id="t1", prompt=prompt,
                              constraints=("p2p", "par")))  # fmt: skip
    controller = UIBVSController(cfg.controller_config())
    ids = itertools.count()
    for step in range(1, max_steps + 1):
        fid = next(ids)
        frame = robot.camera_frame(fid)
        prob = robot.oracle_mask(fid, prompt)
        mask = MaskFrame(robot=robot.robot, frame_id=fid, source_frame_id=fid,
                         source_stamp_ns=frame.stamp_ns, prob=prob, prompt=prompt,
                         segmenter="oracle", latency_ms=0.0, task_id="t1")  # fmt: skip
        robot.on_mask(mask)
        comp = composer.compose(mask)
        cmd = controller.step(comp.error, robot.joint_state(fid, frame.stamp_ns).q)
        if cmd.done:
            return step, cmd.state.value
        robot.apply(JointCommand(robot=robot.robot, frame_id=fid, q_target=cmd.q_cmd,
                                 task_id="t1"))  # fmt: skip
    return max_steps, "max_steps"


def gripper(robot: SimRobot, action: str) -> str | None:
    cmd = JointCommand(robot=robot.robot, frame_id=0, q_target=np.zeros(0), gripper=action,  # type: ignore[arg-type]
                       task_id="t1", hold=True)  # fmt: skip
    return robot.apply(cmd)


def test_bus_driven_robot_matches_the_in_process_loop(tmp_path: Path) -> None:
    gscene = load_grasp_scene("seed:5")
    reference = run_grasp(gscene, "banana", OracleSegmenter(), LoopConfig())
    robot = SimRobot("robot-0", gscene, LoopConfig(), out_dir=tmp_path, video=False)
    note = robot.begin_task("t1", PROMPT, True, ("p2p", "par"))
    assert "yellow banana" in note
    steps, state = drive(robot)
    assert state == "converged" and steps == reference.steps
    assert gripper(robot, "lower") == "gripper lowered"
    js = robot.joint_state(1000, 0)
    assert js.gripper_lowered and js.grasped is None
    assert js.task_id == "t1" and js.verdict is None  # not judged yet
    assert "holding" in (gripper(robot, "close") or "")
    assert robot.joint_state(1001, 0).grasped == "banana-2"
    assert "carried it 10 cm" in (gripper(robot, "raise") or "")
    js = robot.joint_state(1002, 0)
    assert not js.gripper_lowered and js.grasped == "banana-2"
    assert js.verdict == "succeeded" and js.task_id == "t1"  # the sim's verdict, on the wire
    status = TaskStatus(robot="robot-0", frame_id=9, task_id="t1", state="succeeded",
                        reason="grasped banana-2 and lifted it", step=steps)  # fmt: skip
    report = robot.on_status(status)
    assert report is not None and report["success"] == reference.success is True
    assert report["reason"] == reference.reason and report["held"] == "banana-2"
    saved = json.loads((tmp_path / "robot-0" / "t1" / "report.json").read_text())
    assert saved["success"] and (tmp_path / "robot-0" / "t1" / "error.png").is_file()
    assert robot.run is None


def test_frames_are_stamped_when_their_state_was_reached() -> None:
    robot = SimRobot("robot-0", load_grasp_scene("seed:5"), LoopConfig(), video=False)
    a = robot.camera_frame(0)
    b = robot.camera_frame(1)  # nothing moved: the same state, the same stamp
    assert a.stamp_ns == b.stamp_ns and np.array_equal(a.image, b.image)
    q = robot.physics.joint_angles()
    robot.apply(JointCommand(robot="robot-0", frame_id=0, q_target=q + [0.05, 0.0, 0.0]))
    c = robot.camera_frame(2)
    assert c.stamp_ns > b.stamp_ns and not np.array_equal(c.image, b.image)
    with pytest.raises(LookupError, match="names no object"):
        robot.oracle_mask(2, "the purple mug")
    assert robot.oracle_mask(2, "the yellow lemon").max() == 255  # the first object is in view


def test_a_grasp_of_the_wrong_object_is_judged_failed_on_the_wire(tmp_path: Path) -> None:
    """The servo cannot see which object it holds; the sim's JointState verdict says so."""
    gscene = load_grasp_scene("seed:0")  # asked for the lemon, the umbrella is in view too
    robot = SimRobot("robot-0", gscene, LoopConfig(), out_dir=tmp_path, video=False)
    robot.begin_task("t1", "grasp the lemon", True, ("p2p", "par"))
    assert robot.run is not None and robot.run.target_id == 3
    wrong = next(o for o in gscene.scene.objects if o.id == 2)
    steps, state = drive(robot, prompt=f"grasp the {wrong.kind.replace('_', ' ')}")
    assert state == "converged"  # on the wrong object, as a bad segmenter would
    gripper(robot, "lower")
    gripper(robot, "close")
    js = robot.joint_state(2000, 0)
    assert js.grasped is not None and js.grasped.startswith(wrong.kind)
    assert js.task_id == "t1" and js.verdict == "failed"
    assert "wrong_object" in js.verdict_reason
