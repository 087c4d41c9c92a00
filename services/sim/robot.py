"""One simulated robot of the sim service: the in-process loop's physics, camera and grasp task
(:mod:`services.sim.loop`, :mod:`services.sim.task`), driven by bus commands instead of a local
controller. No Zenoh here; :mod:`services.sim.service` wires it to the bus.

Timing is the in-process loop's: simulated time advances only when the robot acts, by
``LoopConfig.control_period`` per joint command (and by what a gripper action takes), so a
command sequence gives the same trajectory whatever the wall-clock rate of the bus. The frame
published after a command shows the arm where that command left it, and every frame is
stamped with when the state it shows was reached (:attr:`SimRobot.state_ns`).

Each task is an episode, as a run of the in-process loop: on a task's start the scene is reset
and the arm placed at the start pose drawn for the task's target (or the scene's ``q0``), with
the target found from the task's prompt (:func:`resolve_target`). The target is needed only to
judge the grasp (:class:`~services.sim.task.GraspTask`) and to draw that start pose: the model
alone decides, from the prompt, what the arm servos to.

Gripper actions map to the grasp task's phases: ``lower`` (the servo converged), ``close``,
then ``raise``, which lifts and carries the held object 10 cm (the planar table's stand-in for
a lift, as the in-process loop does), checking for slip. ``JointState.grasped`` names the held
object ``<kind>-<id>``.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.bus.messages import CameraFrame, JointCommand, JointState, MaskFrame, TaskStatus
from services.composer.constraints import Composition
from services.sim.arm import IKError
from services.sim.camera_rig import EyeInHandCamera
from services.sim.loop import (
    Frame,
    GraspRun,
    LoopConfig,
    StepRecord,
    _carry_directions,
    build_physics,
    sync_scene,
)
from services.sim.oracle import FrameCache
from services.sim.physics import GripperError
from services.sim.scenes import GraspScene, _rng_for, sample_start_pose
from services.sim.task import GraspTask, Phase
from services.world.catalogue import KINDS
from services.world.render import View
from services.world.scene import Scene

__all__ = ["Capture", "SimRobot", "TaskRun", "resolve_target"]

log = logging.getLogger("promptservo.sim")


def _words(text: str) -> str:
    return " " + " ".join(re.findall(r"[a-z]+", text.lower())) + " "


def resolve_target(scene: Scene, prompt: str) -> tuple[int | None, str]:
    """The scene object a prompt names, by the world's vocabulary: a noun of its kind (or a
    synonym) and, to tell same-kind objects apart, its colour. ``(None, why)`` when no object or
    several match."""
    text = _words(prompt)
    named = []
    for obj in scene.objects:
        kind = KINDS[obj.kind]
        if any(f" {n.lower()} " in text for n in kind.nouns):
            named.append(obj)
    if not named:
        kinds = ", ".join(f"{o.colour} {KINDS[o.kind].noun}" for o in scene.objects)
        return None, f"the prompt {prompt!r} names no object of this scene ({kinds})"
    if len(named) > 1:
        coloured = [o for o in named if f" {o.colour} " in text]
        named = coloured or named
    if len(named) > 1:
        ids = ", ".join(f"{o.colour} {o.kind} (id {o.id})" for o in named)
        return None, f"the prompt {prompt!r} matches several objects: {ids}"
    obj = named[0]
    return obj.id, f"target: the {obj.colour} {KINDS[obj.kind].noun} (id {obj.id})"


@dataclass(frozen=True)
class Capture:
    """One rendered state: what a camera frame showed, kept for the oracle and the video."""

    view: View
    scene: Scene
    physics_state: dict[str, Any]
    footprint: NDArray[np.float64]
    q: NDArray[np.float64]
    ee_pose: NDArray[np.float64]


@dataclass
class TaskRun:
    """What the sim records of one task: its target, grasp verdict, video frames and steps."""

    task_id: str
    prompt: str
    target_id: int | None
    target_note: str
    grasp: bool
    constraints: tuple[str, ...]
    q0: tuple[float, ...]
    grasp_task: GraspTask | None
    composer: Any
    recorder: Any = None
    records: list[StepRecord] = field(default_factory=list)
    states: list[dict[str, Any]] = field(default_factory=list)
    state: str = "queued"
    segmenter: str = ""
    t0: float = field(default_factory=time.perf_counter)
    sim_t0: float = 0.0
    out_dir: Path | None = None


class SimRobot:
    """A planar arm over its grasp scene, with an eye-in-hand camera."""

    def __init__(
        self,
        robot: str,
        gscene: GraspScene,
        config: LoopConfig | None = None,
        out_dir: Path | None = None,
        size: tuple[int, int] = (224, 224),
        video: bool = True,
        cache: int = 64,
    ) -> None:
        self.robot = robot
        self.gscene = gscene
        self.config = config if config is not None else LoopConfig()
        self.out_dir = out_dir
        self.video = video
        self.camera = EyeInHandCamera(
            self.config.mount, size, self.config.heuristics, self.config.noise_sigma
        )
        self.frames: FrameCache[Capture] = FrameCache(cache)
        self.names = {str(o.id): f"{o.kind}-{o.id}" for o in gscene.scene.objects}
        self.run: TaskRun | None = None
        self.state_ns = time.time_ns()
        """When the robot reached the state it is in (``stamp_ns`` of the frames showing it)."""
        self._reset(gscene.scene.objects[0].id if gscene.scene.objects else None)

    # ------------------------------------------------------------------ episodes

    def _reset(self, target_id: int | None) -> tuple[float, ...]:
        g = self.config.geometry
        scene = self.gscene.scene
        if self.gscene.q0 is not None:
            q0 = np.asarray(self.gscene.q0, dtype=np.float64)
        elif target_id is not None:
            q0 = sample_start_pose(
                scene, target_id, g, self.camera, _rng_for(self.gscene.seed, 1, target_id)
            )
        else:
            q0 = self.physics.joint_angles()
        self.scene = scene
        self.physics = build_physics(scene, q0, g)
        seed_tid = -1 if target_id is None else target_id
        self._noise = (
            _rng_for(self.gscene.seed, 2, seed_tid) if self.config.noise_sigma > 0 else None
        )
        self._capture: Capture | None = None
        self.state_ns = time.time_ns()
        return tuple(float(v) for v in q0)

    def begin_task(
        self, task_id: str, prompt: str, grasp: bool, constraints: tuple[str, ...]
    ) -> str:
        """A new episode for a task; returns a log line naming the target (or why none)."""
        from services.composer.service import ComposerState

        if self.run is not None:
            self.finish(None)
        tid, note = resolve_target(self.gscene.scene, prompt)
        if tid is None and self.gscene.q0 is None:
            q0 = tuple(float(v) for v in self.physics.joint_angles())
        else:
            q0 = self._reset(tid)
        names = constraints or self.config.task.constraints
        run = TaskRun(
            task_id=task_id,
            prompt=prompt,
            target_id=tid,
            target_note=note,
            grasp=grasp,
            constraints=tuple(names),
            q0=q0,
            grasp_task=GraspTask(str(tid), self.config.task) if tid is not None else None,
            composer=ComposerState(self.config.heuristics, track_target=self.config.track_target),
            sim_t0=self.physics.time,
        )
        if self.out_dir is not None:
            run.out_dir = self.out_dir / self.robot / task_id
            run.out_dir.mkdir(parents=True, exist_ok=True)
            if self.video:
                from services.sim.recording import VideoRecorder

                run.recorder = VideoRecorder(run.out_dir / "video.mp4")
        from services.bus.messages import TaskSpec

        run.composer.on_task(
            TaskSpec(
                robot=self.robot,
                frame_id=0,
                task_id=task_id,
                prompt=prompt,
                constraints=run.constraints,
            )  # fmt: skip
        )
        self.run = run
        self.state_ns = time.time_ns()  # a new episode, even where nothing was reset
        return note

    # ------------------------------------------------------------------ sensing

    def capture(self) -> Capture:
        """The current state, rendered only when something moved since the last render."""
        if self._capture is None:
            self.scene = sync_scene(self.scene, self.physics)
            ee = self.physics.ee_pose()
            self._capture = Capture(
                view=self.camera.render(self.scene, ee, self._noise),
                scene=self.scene,
                physics_state=self.physics.state(),
                footprint=self.camera.footprint(ee),
                q=self.physics.joint_angles(),
                ee_pose=ee,
            )
        return self._capture

    def joint_state(self, frame_id: int, stamp_ns: int) -> JointState:
        p = self.physics
        held = p.held_object
        return JointState(
            robot=self.robot,
            frame_id=frame_id,
            stamp_ns=stamp_ns,
            q=p.joint_angles(),
            dq=p.joint_rates(),
            ee_pose=p.ee_pose(),
            gripper_opening=float(p.finger_opening()),
            gripper_lowered=bool(p.gripper_lowered),
            grasped=None if held is None else self.names.get(held, held),
            **self._verdict_fields(),
        )

    def _verdict_fields(self) -> dict[str, Any]:
        """The active task's id and, once the grasp task has an outcome, its verdict."""
        run = self.run
        if run is None:
            return {}
        task = run.grasp_task
        out: dict[str, Any] = {"task_id": run.task_id}
        if run.grasp and task is not None and task.outcome is not None:
            o = task.outcome
            out["verdict"] = "succeeded" if o.success else "failed"
            out["verdict_reason"] = o.reason if o.success else f"{o.failure}: {o.reason}"
        return out

    def camera_frame(self, frame_id: int, encoding: str = "raw") -> CameraFrame:
        """The camera's view, stamped with :attr:`state_ns`: a re-published view of an unchanged
        state keeps the stamp of when that state was reached, so a consumer can tell that it
        predates a command it sent (see :mod:`services.servo.runner`)."""
        stamp_ns = self.state_ns
        cap = self.capture()
        self.frames.put(frame_id, cap)
        pose = self.camera.pose(cap.ee_pose)
        return CameraFrame(
            robot=self.robot,
            frame_id=frame_id,
            stamp_ns=stamp_ns,
            image=cap.view.image,
            encoding=encoding,  # type: ignore[arg-type]
            camera={
                "name": "eye-in-hand",
                "pose": pose.to_dict(),
                "fov_deg": self.camera.mount.fov_deg,
            },
        )

    def oracle_mask(self, frame_id: int, prompt: str) -> NDArray[np.uint8]:
        """The true visible mask (0/255) of the object ``prompt`` names, in frame ``frame_id``."""
        cap = self.frames.get(frame_id)
        if cap is None:
            have = self.frames.ids()
            span = f"{have[0]}..{have[-1]}" if have else "none"
            raise LookupError(f"{self.robot} frame {frame_id} is no longer cached (have {span})")
        tid, note = resolve_target(self.gscene.scene, prompt)
        if tid is None:
            raise LookupError(note)
        mask = cap.view.object_masks.get(tid)
        if mask is None:
            return np.zeros(cap.view.labels.shape, np.uint8)
        return (mask > 0).astype(np.uint8) * 255

    # ------------------------------------------------------------------ acting

    def apply(self, cmd: JointCommand) -> str | None:
        """Execute one command; returns a line worth logging (gripper actions, refusals)."""
        p = self.physics
        period = self.config.control_period
        note: str | None = None
        if cmd.gripper != "none":
            note = self._gripper(cmd.gripper)
            self._capture = None
            self.state_ns = time.time_ns()
            self._record_still(f"{cmd.gripper}: {note}")
        elif cmd.hold:
            p.set_joint_targets(p.joint_angles())
            p.step(period)
        elif cmd.q_target.size:
            if cmd.q_target.shape != (3,):
                return f"ignored a command with {cmd.q_target.size} joints (this arm has 3)"
            if self.run is not None and cmd.task_id not in (None, self.run.task_id):
                return f"ignored a joint command of task {cmd.task_id} (active: {self.run.task_id})"
            p.set_joint_targets(cmd.q_target)
            p.step(period)
        self._capture = None
        self.state_ns = time.time_ns()
        return note

    def _gripper(self, action: str) -> str:
        p = self.physics
        run = self.run
        task = run.grasp_task if run is not None else None
        try:
            if action == "lower":
                blockers = tuple(self.names.get(b, b) for b in p.gripper_blockers())
                if task is not None and task.phase is Phase.SERVO:
                    task.servo_ended("converged", "the servo converged and lowers the gripper")
                if task is not None and task.phase is Phase.LOWER:
                    task.lowered(blockers)
                if blockers:
                    return f"refused to lower: the fingers would land on {', '.join(blockers)}"
                p.lower_gripper()
                return "gripper lowered"
            if action == "close":
                result = p.close_gripper()
                if task is not None and task.phase is Phase.CLOSE:
                    task.closed(result.object_id, result.reason)
                return f"gripper closed: {result.reason}"
            if action == "raise":
                return self._lift_and_carry(task)
            if action == "open":
                released = p.open_gripper()
                return f"gripper opened (released {released})" if released else "gripper opened"
        except GripperError as exc:
            return f"{action} refused: {exc}"
        return f"unknown gripper action {action!r}"

    def _lift_and_carry(self, task: GraspTask | None) -> str:
        p = self.physics
        held = p.held_object
        ref = p.relative_pose(held) if held is not None else None
        p.raise_gripper()
        if task is not None and task.phase is Phase.LIFT:
            task.lifted()
        if held is None or ref is None:
            return "gripper raised (holding nothing)"
        move = None
        errors = []
        dist = self.config.task.carry_distance
        for dx, dy in _carry_directions(p, dist, self.scene):
            try:
                move = p.carry(dx, dy)
                break
            except IKError as exc:
                errors.append(str(exc))
        if move is None:
            if task is not None and task.phase is Phase.CARRY:
                task.no_carry_path(errors[-1] if errors else "no direction tried")
            return f"lifted {self.names.get(held, held)} but found no carry path"
        slip_m, slip_rad = move.max_slip_m, move.max_slip_rad
        if p.held_object == held:
            now = p.relative_pose(held)
            slip_m = max(slip_m, float(np.hypot(*(now[:2] - ref[:2]))))
            d = (now[2] - ref[2] + math.pi) % (2 * math.pi) - math.pi
            slip_rad = max(slip_rad, abs(float(d)))
        if task is not None and task.phase is Phase.CARRY:
            task.carried(p.held_object, slip_m, slip_rad)
        return (
            f"lifted {self.names.get(held, held)} and carried it {100 * dist:g} cm "
            f"(slip {1000 * slip_m:.1f} mm)"
        )

    # ------------------------------------------------------------------ recording

    def _record_still(self, title: str) -> None:
        """A video frame of the current state without a mask (the grasp phases)."""
        run = self.run
        if run is None or run.recorder is None:
            return
        cap = self.capture()
        run.recorder.add(
            Frame(
                step=len(run.records),
                title=f"{self.robot} {title}"[:64],
                view=cap.view,
                prob=None,
                composition=None,
                physics_state=cap.physics_state,
                camera_footprint=cap.footprint,
                target_id=run.target_id if run.target_id is not None else -1,
                scene=cap.scene,
            )
        )

    def on_mask(self, mask: MaskFrame) -> None:
        """Record a mask of the active task: one video frame and one step of the error plot."""
        run = self.run
        if run is None or mask.task_id != run.task_id:
            return
        cap = self.frames.get(mask.source_frame_id)
        if cap is None:
            return
        comp: Composition = run.composer.compose(mask)
        run.segmenter = mask.segmenter
        step = len(run.records) + 1
        err = None if comp.error is None else float(np.linalg.norm(comp.error))
        run.records.append(
            StepRecord(
                step=step,
                state=run.state,
                reason="",
                q=tuple(float(v) for v in cap.q),
                q_cmd=tuple(float(v) for v in cap.q),
                ee_pose=tuple(float(v) for v in cap.ee_pose),  # type: ignore[arg-type]
                found=comp.found,
                labels=comp.labels,
                raw=None if comp.raw is None else tuple(float(v) for v in comp.raw),
                error_norm=err,
                error_px=comp.error_px,
                par_deg=comp.par_deg,
            )
        )
        if run.recorder is not None:
            run.recorder.add(
                Frame(
                    step=step,
                    title=f"{self.robot} frame {mask.source_frame_id}: {run.state}",
                    view=cap.view,
                    prob=mask.prob.astype(np.float32) / 255.0,
                    composition=comp,
                    physics_state=cap.physics_state,
                    camera_footprint=cap.footprint,
                    target_id=run.target_id if run.target_id is not None else -1,
                    scene=cap.scene,
                )
            )

    def on_status(self, status: TaskStatus) -> dict[str, Any] | None:
        """Track the servo's view of the active task; at its end, the run's report."""
        run = self.run
        if run is None or status.task_id != run.task_id:
            return None
        if status.state != run.state:
            run.state = status.state
            run.states.append(
                {"step": len(run.records), "state": status.state, "reason": status.reason}
            )
        if status.terminal:
            return self.finish(status)
        return None

    def verdict(self, status: TaskStatus | None) -> tuple[bool, str | None, str]:
        """``(success, failure, reason)``: the grasp task's when it ran to an end, else the
        servo's (a task without grasp succeeds when the servo converged)."""
        run = self.run
        assert run is not None
        task = run.grasp_task
        if run.grasp and task is not None and task.outcome is not None:
            o = task.outcome
            return o.success, o.failure, o.reason
        if status is None:
            return False, "interrupted", "the sim stopped (or a new task began) before its end"
        if run.grasp and task is None:
            return False, "unjudged", f"{status.state}: {status.reason}; {run.target_note}"
        if not run.grasp and status.state == "succeeded":
            return True, None, status.reason
        return False, status.state, status.reason

    def finish(self, status: TaskStatus | None) -> dict[str, Any]:
        """Close the active task's recording: video, error plot and ``report.json``."""
        run = self.run
        assert run is not None
        success, failure, reason = self.verdict(status)
        held = self.physics.held_object
        obj = self.gscene.scene.object(run.target_id) if run.target_id is not None else None
        last = next((r for r in reversed(run.records) if r.found), None)
        extra = {}
        if "image_size" in {f.name for f in dataclasses.fields(GraspRun)}:
            extra["image_size"] = self.camera.size
        graspr = GraspRun(
            **extra,
            success=success,
            reason=reason,
            failure=failure,
            steps=status.step if status is not None else len(run.records),
            converged_at=None,
            final_error_px=None if last is None else last.error_px,
            final_par_deg=None if last is None else last.par_deg,
            grasped=held is not None and held == str(run.target_id),
            held=None if held is None else self.names.get(held, held),
            target={} if obj is None else {"id": obj.id, "kind": obj.kind, "colour": obj.colour},
            prompt=run.prompt,
            segmenter=run.segmenter or "bus",
            controller="broyden (servo service)",
            constraints=run.constraints,
            constraints_requested=run.constraints,
            scene={
                "source": self.gscene.source,
                "seed": self.gscene.seed,
                "objects": len(self.gscene.scene.objects),
            },
            q0=run.q0,
            records=run.records,
            states=run.states,
            sim_time_s=self.physics.time - run.sim_t0,
            wall_s=time.perf_counter() - run.t0,
            notes=[run.target_note],
        )
        report = graspr.to_json()
        report["robot"] = self.robot
        report["task_id"] = run.task_id
        report["servo"] = None if status is None else {
            "state": status.state, "reason": status.reason, "step": status.step,
            "history": status.history.tolist(),
        }  # fmt: skip
        files: dict[str, str] = {}
        if run.recorder is not None:
            run.recorder.close()
            if run.recorder.frames:
                files["video"] = str(run.recorder.path)
        if run.out_dir is not None:
            if run.records:
                from services.sim.recording import plot_errors

                if not graspr.target:
                    graspr.target = {"kind": "unresolved target"}
                files["plot"] = str(plot_errors(graspr, run.out_dir / "error.png"))
            report["files"] = files
            path = run.out_dir / "report.json"
            path.write_text(json.dumps(report, indent=2, default=str) + "\n", encoding="utf-8")
            files["report"] = str(path)
        report["files"] = files
        self.run = None
        return report
