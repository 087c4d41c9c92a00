"""The servo's per-robot task lifecycle (pure): gating, states, watchdog, grasp, cancel."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from services.bus.messages import Constraints, JointState, TaskSpec
from services.servo.controller import ControllerConfig
from services.servo.runner import RunnerConfig, TaskRunner, controller_config_from

NS = 1_000_000_000
ROBOT = "arm-1"


class Plant:
    """A linear 'robot': error = A q - b, joints reach each command exactly."""

    def __init__(self) -> None:
        self.A = np.array([[120.0, 10.0, 0.0], [0.0, 90.0, 20.0], [5.0, 0.0, 60.0]])
        self.q = np.zeros(3)
        self.b = np.array([30.0, -20.0, 12.0])
        self.frame = itertools.count()

    def error(self) -> np.ndarray:
        return self.A @ self.q - self.b


def spec(task_id: str = "t1", grasp: bool = False, **kw: object) -> TaskSpec:
    return TaskSpec(
        robot=ROBOT,
        frame_id=0,
        task_id=task_id,
        prompt="the red apple",
        grasp=grasp,
        created_ns=kw.pop("created_ns", 1),
        **kw,  # type: ignore[arg-type]
    )


def observe(
    plant: Plant, now: int, *, found: bool = True, lowered: bool = False, grasped: str | None = None
) -> tuple[JointState, Constraints]:
    fid = next(plant.frame)
    js = JointState(
        robot=ROBOT,
        frame_id=fid,
        stamp_ns=now,
        q=plant.q.copy(),
        dq=np.zeros(3),
        gripper_lowered=lowered,
        grasped=grasped,
    )
    e = plant.error() if found else np.zeros(0)
    c = Constraints(
        robot=ROBOT,
        frame_id=fid,
        source_frame_id=fid,
        source_stamp_ns=now,
        found=found,
        error=e,
        task_id="t1",
        reason="" if found else "target lost: no pixels",
    )
    return js, c


def drive(runner: TaskRunner, plant: Plant, t: int, steps: int = 200) -> tuple[int, list[str]]:
    """Run the loop: each command is executed, then the next frame is observed."""
    states = []
    for _ in range(steps):
        t += 10_000_000
        js, c = observe(plant, t)
        runner.on_joints(js, t)
        out = runner.on_constraints(c, t + 1)
        states += [s.state for s in out.statuses]
        for cmd in out.commands:
            if cmd.q_target.size and not cmd.hold:
                plant.q = cmd.q_target.copy()
        if runner.active is None or (states and states[-1] == "grasping"):
            break
    return t, states


def test_task_goes_from_queued_through_probing_to_succeeded() -> None:
    runner = TaskRunner(ROBOT, itertools.count().__next__)
    plant = Plant()
    first = runner.on_task(spec(), 10)
    assert [s.state for s in first.statuses] == ["queued"]
    _, states = drive(runner, plant, 10)
    assert states[0] == "probing" and "servoing" in states and states[-1] == "succeeded"
    final = runner.status("t1")
    assert final is not None and final.terminal and final.finished_ns is not None
    assert len(final.history) > 3 and final.history[-1, 1] <= 2.0


def test_frames_older_than_the_last_command_are_not_used() -> None:
    runner = TaskRunner(ROBOT, itertools.count().__next__)
    plant = Plant()
    runner.on_task(spec(created_ns=100), 100)
    js, c = observe(plant, 50)  # captured before the task was created: the old episode
    runner.on_joints(js, 60)
    assert runner.on_constraints(c, 150).commands == []
    js, c = observe(plant, 200)
    runner.on_joints(js, 200)
    out = runner.on_constraints(c, 300)
    assert len(out.commands) == 1
    # a frame stamped before that command (still in the pipeline) does not step again
    js, c = observe(plant, 250)
    runner.on_joints(js, 250)
    assert runner.on_constraints(c, 400).commands == []
    js, c = observe(plant, 500)
    runner.on_joints(js, 500)
    assert len(runner.on_constraints(c, 600).commands) == 1


def test_duplicate_start_only_republishes_the_status() -> None:
    runner = TaskRunner(ROBOT, itertools.count().__next__)
    runner.on_task(spec(), 10)
    again = runner.on_task(spec(), 20)
    assert [s.state for s in again.statuses] == ["queued"] and not again.commands
    other = runner.on_task(spec("t2"), 30)
    assert other.statuses[0].state == "failed" and "busy with task t1" in other.statuses[0].reason
    assert runner.active is not None and runner.active.task_id == "t1"


def test_cancel_holds_the_arm_and_is_idempotent() -> None:
    runner = TaskRunner(ROBOT, itertools.count().__next__)
    plant = Plant()
    runner.on_task(spec(), 10)
    js, _ = observe(plant, 20)
    runner.on_joints(js, 20)
    out = runner.on_task(spec(action="cancel"), 30)
    assert out.statuses[0].state == "cancelled" and out.commands[0].hold
    assert runner.active is None
    again = runner.on_task(spec(action="cancel"), 40)
    assert again.statuses[0].state == "cancelled" and not again.commands
    unknown = runner.on_task(spec("t9", action="cancel"), 50)
    assert unknown.statuses[0].state == "cancelled"
    assert "before the servo started" in unknown.statuses[0].reason
    # a start that arrives after its cancel is not started
    late = runner.on_task(spec("t9"), 60)
    assert late.statuses[0].state == "cancelled" and runner.active is None


def test_watchdog_holds_then_fails_when_constraints_stop() -> None:
    cfg = RunnerConfig(stale_hold_s=0.5, stale_fail_s=2.0)
    runner = TaskRunner(ROBOT, itertools.count().__next__, cfg)
    plant = Plant()
    runner.on_task(spec(), 0)
    js, c = observe(plant, 10)
    runner.on_joints(js, 10)
    runner.on_constraints(c, 20)
    assert runner.tick(int(0.3 * NS)).commands == []
    held = runner.tick(int(0.6 * NS))
    assert held.commands and held.commands[0].hold
    assert "stale" in held.statuses[0].reason and held.statuses[0].state == "probing"
    assert runner.tick(int(0.7 * NS)).commands == []  # one hold, not one per tick
    failed = runner.tick(int(2.1 * NS))
    assert failed.statuses[0].state == "failed"
    assert "segmenter" in failed.statuses[0].reason and "composer" in failed.statuses[0].reason


def test_lost_target_fails_with_the_reason() -> None:
    runner = TaskRunner(
        ROBOT, itertools.count().__next__, controller=ControllerConfig(max_missing=2)
    )
    plant = Plant()
    runner.on_task(spec(), 0)
    t = 10
    last = None
    for _ in range(4):
        t += 10
        js, c = observe(plant, t, found=False)
        runner.on_joints(js, t)
        out = runner.on_constraints(c, t + 1)
        last = out.statuses[-1] if out.statuses else last
    assert last is not None and last.state == "failed"
    assert last.reason.startswith("target lost") and "no pixels" in last.reason


def test_grasp_sequence_lower_close_raise() -> None:
    cfg = RunnerConfig(gripper_timeout_s=1.0)
    runner = TaskRunner(ROBOT, itertools.count().__next__, cfg)
    plant = Plant()
    runner.on_task(spec(grasp=True), 0)
    t, states = drive(runner, plant, 10)
    assert states[-1] == "grasping"
    sent = t + 1

    def joints(t: int, **kw: object) -> list[str]:
        js, _ = observe(plant, t, **kw)  # type: ignore[arg-type]
        out = runner.on_joints(js, t)
        return [c.gripper for c in out.commands] + [s.state for s in out.statuses]

    assert joints(sent - 1) == []  # measured before the command: ignored
    assert joints(sent + 10, lowered=True) == ["close", "grasping"]
    assert joints(sent + 20, lowered=True) == []  # closing: nothing held yet
    assert joints(sent + 30, lowered=True, grasped="apple-3") == ["raise", "grasping"]
    assert joints(sent + 40, lowered=False, grasped="apple-3") == ["succeeded"]
    assert "apple-3" in (runner.status("t1").reason or "")  # type: ignore[union-attr]


def test_grasp_step_times_out_with_a_reason() -> None:
    cfg = RunnerConfig(gripper_timeout_s=1.0)
    runner = TaskRunner(ROBOT, itertools.count().__next__, cfg)
    plant = Plant()
    runner.on_task(spec(grasp=True), 0)
    t, _ = drive(runner, plant, 10)
    js, _ = observe(plant, t + 100, lowered=True)
    runner.on_joints(js, t + 100)  # lowered -> close
    out = runner.tick(t + 100 + 2 * NS)
    assert out.statuses[0].state == "failed" and "grasped nothing" in out.statuses[0].reason


def test_task_options_tune_the_controller_and_bad_ones_fail_the_task() -> None:
    cfg = controller_config_from({"max_steps": 7, "probe_angle_deg": 2}, ControllerConfig())
    assert cfg.max_steps == 7 and cfg.probe_angle == pytest.approx(np.radians(2))
    runner = TaskRunner(ROBOT, itertools.count().__next__)
    out = runner.on_task(spec(options={"speed": 3}), 0)
    assert out.statuses[0].state == "failed" and "unknown task option 'speed'" in (
        out.statuses[0].reason
    )
    with pytest.raises(ValueError, match="integer"):
        controller_config_from({"max_steps": 2.5}, ControllerConfig())


def test_a_watchdog_hold_counts_as_the_last_command() -> None:
    """A frame the robot publishes after executing the hold must not pass for the result of a
    command sent before the hold was executed: the next step needs a frame after the hold."""
    cfg = RunnerConfig(stale_hold_s=0.5, stale_fail_s=5.0)
    runner = TaskRunner(ROBOT, itertools.count().__next__, cfg)
    plant = Plant()
    runner.on_task(spec(), 0)
    js, c = observe(plant, 10)
    runner.on_joints(js, 10)
    assert runner.on_constraints(c, 20).commands  # step 1: the first probe
    hold_at = int(0.6 * NS)
    assert runner.tick(hold_at).commands[0].hold
    js, c = observe(plant, hold_at - 1)  # executed the probe, captured before the hold
    runner.on_joints(js, hold_at)
    assert runner.on_constraints(c, hold_at + 1).commands == []
    js, c = observe(plant, hold_at + 10)
    runner.on_joints(js, hold_at + 10)
    assert runner.on_constraints(c, hold_at + 11).commands


def test_a_hold_the_robot_applies_after_the_next_command_was_sent_is_not_its_result() -> None:
    """The CI failure "joint 1 did not move during probing": the watchdog held while a frame of
    the last probe's return was in the pipeline; that frame stepped the controller (the next
    probe went out), then the robot applied the hold late, and the hold's frame, stamped after
    the probe was sent, passed for the probe's result. ``JointState.command_id`` tells them
    apart: only a frame after the probe's own command counts."""
    cfg = RunnerConfig(stale_hold_s=0.5, stale_fail_s=5.0)
    runner = TaskRunner(ROBOT, itertools.count().__next__, cfg)
    plant = Plant()
    applied: list[int | None] = [None]

    def frame(t: int) -> tuple[JointState, Constraints]:
        js, c = observe(plant, t)
        return js.replace(command_id=applied[-1], tracks_commands=True), c

    runner.on_task(spec(), 0)
    js, c = frame(10)
    runner.on_joints(js, 10)
    (probe1,) = runner.on_constraints(c, 20).commands  # probe joint 1 out
    js, c = frame(25)  # captured after the probe went out, before the robot applied it
    runner.on_joints(js, 25)
    assert js.command_id is None and runner.on_constraints(c, 26).commands == []
    plant.q, applied[-1] = probe1.q_target.copy(), probe1.frame_id
    js, c = frame(30)  # the probe's result, on its way through a slow segmenter
    runner.on_joints(js, 30)
    hold_at = int(0.6 * NS)
    (hold,) = runner.tick(hold_at).commands  # the robot is seen after the probe: keep it
    assert hold.hold
    (back,) = runner.on_constraints(c, hold_at + 1).commands  # the pipelined frame counts
    assert not back.hold
    # the robot applies the hold only now, after the return was sent: its frame is stamped
    # after that command, but shows the probe's state, not the return's
    applied.append(hold.frame_id)
    js, c = frame(hold_at + 10)
    runner.on_joints(js, hold_at + 10)
    assert runner.on_constraints(c, hold_at + 11).commands == []
    plant.q, applied[-1] = back.q_target.copy(), back.frame_id
    js, c = frame(hold_at + 20)
    runner.on_joints(js, hold_at + 20)
    (probe2,) = runner.on_constraints(c, hold_at + 21).commands
    assert probe2.q_target[1] != back.q_target[1]  # joint 2's probe: the return was measured


def test_streaming_probes_wait_for_the_motion_and_servoing_takes_every_newer_frame() -> None:
    """``settle_probes`` (a robot streaming at its own rate): a probe is measured only once the
    arm has made the move, even when the robot applied the command late and a frame shows it
    still at rest; while servoing, every newer frame steps, captured after the last command
    or not."""
    cfg = RunnerConfig(settle_probes=True, stale_hold_s=5.0, stale_fail_s=10.0)
    runner = TaskRunner(ROBOT, itertools.count(1).__next__, cfg)
    plant = Plant()
    applied: list[int | None] = [None]
    ms = 1_000_000

    def frame(t: int, dq: float = 0.0) -> tuple[JointState, Constraints]:
        js, c = observe(plant, t)
        js = js.replace(command_id=applied[-1], tracks_commands=True, dq=np.full(3, dq))
        runner.on_joints(js, t)
        return js, c

    runner.on_task(spec(), 0)
    _, c = frame(10 * ms)
    (probe,) = runner.on_constraints(c, 11 * ms).commands
    target = probe.q_target.copy()
    applied.append(probe.frame_id)  # applied 80 ms late; the arm has not started yet
    _, c = frame(91 * ms)
    assert runner.on_constraints(c, 92 * ms).commands == []  # at rest, but only just applied
    plant.q = plant.q + 0.5 * (target - plant.q)  # half way there, moving
    _, c = frame(124 * ms, dq=0.8)
    assert runner.on_constraints(c, 125 * ms).commands == []
    plant.q = target.copy()
    _, c = frame(157 * ms)
    (back,) = runner.on_constraints(c, 158 * ms).commands  # there: the probe is measured
    assert not back.hold
    # probe out and back for each joint, each measured once the arm is there
    t, last = 200 * ms, back
    while runner.status("t1").state == "probing":  # type: ignore[union-attr]
        plant.q, applied[-1] = last.q_target.copy(), last.frame_id
        t += 40 * ms
        _, c = frame(t)
        (last,) = runner.on_constraints(c, t + ms).commands
    assert runner.status("t1").state == "servoing"  # type: ignore[union-attr]
    # servoing: a frame captured before the robot applied the last command still steps
    t += 33 * ms
    _, c = frame(t)
    (step,) = runner.on_constraints(c, t + ms).commands
    assert step.frame_id != last.frame_id and not step.hold
    _, c2 = frame(t)  # the same capture again: not newer, no step
    assert runner.on_constraints(c2.replace(source_stamp_ns=t), t + 2 * ms).commands == []


def test_the_robots_grasp_verdict_decides_the_outcome() -> None:
    """A robot that judges grasps (the sim knows the target) overrides "something is held"."""

    def grasping_runner() -> tuple[TaskRunner, Plant, int]:
        runner = TaskRunner(ROBOT, itertools.count().__next__, RunnerConfig(gripper_timeout_s=1.0))
        plant = Plant()
        runner.on_task(spec(grasp=True), 0)
        t, states = drive(runner, plant, 10)
        assert states[-1] == "grasping"
        return runner, plant, t + 1

    def joints(runner: TaskRunner, plant: Plant, t: int, **kw: object) -> list[str]:
        js, _ = observe(plant, t)
        js = JointState(
            **{**{f: getattr(js, f) for f in ("robot", "frame_id", "stamp_ns", "q")}, **kw}
        )  # type: ignore[arg-type]
        out = runner.on_joints(js, t)
        return [c.gripper for c in out.commands] + [s.state for s in out.statuses]

    # Wrong object: the fingers hold something, the robot says it is not the target.
    runner, plant, sent = grasping_runner()
    assert joints(runner, plant, sent + 10, gripper_lowered=True) == ["close", "grasping"]
    got = joints(
        runner,
        plant,
        sent + 20,
        gripper_lowered=True,
        grasped="mug-1",
        task_id="t1",
        verdict="failed",
        verdict_reason="wrong_object: closed on mug-1, not apple-3",
    )
    assert got == ["none", "failed"]  # a hold, then the failure
    assert "wrong_object" in (runner.status("t1").reason or "")  # type: ignore[union-attr]

    # A verdict about another task is ignored; the success verdict ends the task.
    runner, plant, sent = grasping_runner()
    assert joints(
        runner,
        plant,
        sent + 10,
        gripper_lowered=True,
        task_id="old",
        verdict="failed",
        verdict_reason="x",
    ) == ["close", "grasping"]
    assert joints(
        runner, plant, sent + 20, gripper_lowered=True, grasped="apple-3", task_id="t1"
    ) == ["raise", "grasping"]
    assert joints(
        runner,
        plant,
        sent + 30,
        grasped="apple-3",
        task_id="t1",
        verdict="succeeded",
        verdict_reason="carried apple-3 10 cm",
    ) == ["succeeded"]
    assert "carried apple-3" in (runner.status("t1").reason or "")  # type: ignore[union-attr]


def test_a_vanished_service_fails_the_running_task_after_the_grace() -> None:
    runner = TaskRunner(ROBOT, itertools.count().__next__, RunnerConfig(vanished_fail_s=1.0))
    plant = Plant()
    runner.on_task(spec(), 0)
    js, c = observe(plant, 10)
    runner.on_joints(js, 10)
    runner.on_constraints(c, 20)
    t0 = int(0.05 * NS)
    assert runner.tick(t0, {"segmenter": t0}).statuses == []
    assert all(not s.terminal for s in runner.tick(t0 + int(0.9 * NS), {"segmenter": t0}).statuses)
    out = runner.tick(t0 + int(1.0 * NS), {"segmenter": t0, "composer": t0 + int(0.5 * NS)})
    (st,) = out.statuses
    assert st.state == "failed" and "no live segmenter (for 1.0 s)" in st.reason
    assert "composer" not in st.reason  # gone only 0.5 s
    assert out.commands and out.commands[0].hold
    assert runner.active is None


def test_recent_statuses_cover_the_active_task_and_recent_ends() -> None:
    runner = TaskRunner(ROBOT, itertools.count().__next__)
    runner.on_task(spec("old"), 0)
    runner.on_task(spec("old", action="cancel"), 10)
    runner.on_task(spec("new"), 20 * NS)
    got = {s.task_id: s.state for s in runner.recent_statuses(30 * NS, within_s=600)}
    assert got == {"old": "cancelled", "new": "queued"}
    got = {s.task_id for s in runner.recent_statuses(700 * NS, within_s=600)}
    assert got == {"new"}


def test_missing_services_count_only_services_seen_before() -> None:
    from services.servo.service import MissingServices

    m = MissingServices()
    assert m.update({"segmenter": False, "sim": False}, 1) == {}  # never seen: not missing
    assert m.update({"segmenter": True, "sim": False}, 2) == {}
    assert m.update({"segmenter": False, "sim": False}, 3) == {"segmenter": 3}
    assert m.update({"segmenter": False, "sim": False}, 9) == {"segmenter": 3}  # since 3
    assert m.update({"segmenter": True, "sim": False}, 10) == {}


def test_the_hold_threshold_follows_a_slow_pipeline_within_bounds() -> None:
    cfg = RunnerConfig(stale_hold_s=0.15, hold_factor=2.5, stale_hold_max_s=0.5)
    runner = TaskRunner(ROBOT, itertools.count().__next__, cfg)
    plant = Plant()
    # frames from before the task never count as a step, so the task stays put while the
    # constraints' arrival times are all the threshold sees
    runner.on_task(spec(created_ns=10**18), 0)
    assert runner.hold_after_s() == 0.15
    t = 0
    for period_s, want in ((0.04, 0.15), (0.1, 0.25), (0.4, 0.5)):
        for _ in range(21):
            t += int(period_s * NS)
            js, c = observe(plant, t)
            runner.on_joints(js, t)
            runner.on_constraints(c, t)
        assert runner.hold_after_s() == pytest.approx(want), period_s
    # the task has sent no command yet: the arm is where it was, nothing to hold
    assert not any(cmd.hold for cmd in runner.tick(t + int(0.55 * NS)).commands)
    # once it moved the arm: no fresh constraints for 0.3 s at a 0.4 s pipeline is not held
    # yet; at 0.55 s it is
    runner._last_cmd_ns = t
    assert not any(cmd.hold for cmd in runner.tick(t + int(0.3 * NS)).commands)
    assert any(cmd.hold for cmd in runner.tick(t + int(0.55 * NS)).commands)


def test_no_hold_before_a_tasks_first_command() -> None:
    """A slow first segmentation (the watchdog's threshold passes before the first constraints)
    must not command a hold: the task has not moved the arm, and a hold steps the physics."""
    runner = TaskRunner(ROBOT, itertools.count().__next__, RunnerConfig(stale_hold_s=0.15))
    plant = Plant()
    runner.on_task(spec(), 0)
    js, _ = observe(plant, int(0.01 * NS))
    runner.on_joints(js, int(0.01 * NS))
    out = runner.tick(int(1.0 * NS))
    assert not out.commands
    t, states = drive(runner, plant, int(1.0 * NS))
    assert states[-1] == "succeeded", states


def test_a_restarted_servo_ends_the_task_it_lost_instead_of_ignoring_it() -> None:
    """Constraints keep coming for a task started by a servo that died: the restarted one
    (no state) fails it with a reason, once, so the gateway and the sim learn of its end."""
    import itertools

    import numpy as np

    from services.bus.messages import Constraints
    from services.servo.runner import ORPHAN_FRAMES, TaskRunner

    ids = itertools.count(1)
    runner = TaskRunner("r1", ids.__next__)

    def cons(i: int, task: str) -> Constraints:
        return Constraints(robot="r1", frame_id=i, source_frame_id=i, found=True,
                           error=np.ones(3), task_id=task)  # fmt: skip

    outs = [runner.on_constraints(cons(i, "lost-task"), 10 + i) for i in range(ORPHAN_FRAMES + 5)]
    statuses = [s for o in outs for s in o.statuses]
    assert len(statuses) == 1 and statuses[0].state == "failed"
    assert statuses[0].task_id == "lost-task" and "restarted" in statuses[0].reason
    assert not any(o.commands for o in outs)  # nothing moves the arm for a task it lost
    assert runner.status("lost-task") is not None and runner.active is None
