"""One simulated robot, the plant of Algorithm 1: a planar arm with an eye-in-hand camera over
its grasp scene, driven by :class:`~services.bus.messages.JointCommand` s and seen through
:class:`~services.bus.messages.CameraFrame` s and :class:`~services.bus.messages.JointState` s.

The same class serves the sim service (over the bus, on the wall clock) and the in-process
harness (:mod:`services.sim.loop`, on simulated time): only ``clock_ns`` differs. No Zenoh.

Each task is an episode: the scene is reset and the arm placed at the scene's start pose,
which is drawn from the scene seed alone (:func:`~services.sim.scenes.sample_grasp_scene`),
never from the prompt. The prompt's referent is resolved (``--target``, or the world's grammar)
only to *judge* the run at its end (:mod:`services.sim.verdict`) and for the oracle; the robot's
own grasp judge (:class:`~services.sim.task.GraspTask`) knows only what the fingers hold.

Gripper actions map to the grasp task's phases: ``lower`` (the servo converged), ``close``,
then ``raise``, which lifts and carries the held object 10 cm (the planar table's stand-in for
a lift), checking for slip. ``JointState.grasped`` names the held object ``<kind>-<id>``.
The video and error plot are drawn from the :class:`~services.bus.messages.Constraints` the
servo received (:meth:`SimRobot.on_constraints`), not from a re-composition of the mask.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from services.bus.messages import CameraFrame, Constraints, JointCommand, JointState, TaskStatus
from services.composer.wire import from_message
from services.sim.arm import IKError
from services.sim.camera_rig import EyeInHandCamera
from services.sim.episode import Frame, GraspRun, LoopConfig, StepRecord
from services.sim.oracle import FrameCache
from services.sim.physics import ArmPhysics, GripperError
from services.sim.scenes import MASSES, GraspScene, _rng_for, sample_view_pose
from services.sim.task import GraspTask, Phase
from services.sim.verdict import Verdict, judge
from services.world.referent import Resolution, object_label, resolve_referent
from services.world.render import View
from services.world.scene import Scene, SceneError, SceneObject
from services.world.shapes import get_geometry

__all__ = ["Capture", "SimRobot", "TaskRun", "build_physics", "sync_scene"]

log = logging.getLogger("promptservo.sim")


def build_physics(scene: Scene, q0: NDArray[np.float64], geometry: Any) -> ArmPhysics:
    """The arm at ``q0`` with every scene object as a body shaped like its collision outline.

    Bodies are named by the object id (as a string) and placed in the object's own frame, so a
    body's pose *is* the scene object's pose (see :func:`sync_scene`).
    """
    physics = ArmPhysics(geometry, q0=q0)
    for obj in scene.objects:
        local = get_geometry(obj.kind, obj.colour, obj.variant).footprint() * obj.scale
        try:
            physics.add_object(
                str(obj.id), local, (obj.x, obj.y, obj.theta), MASSES.get(obj.kind, 0.15)
            )
        except ValueError as exc:
            raise SceneError(f"object {obj.id} ({obj.kind}): {exc}") from None
    return physics


def sync_scene(scene: Scene, physics: ArmPhysics) -> Scene:
    """The scene with every object moved to its physics pose (renderer and physics agree)."""
    objs = []
    changed = False
    for obj in scene.objects:
        x, y, th = (float(v) for v in physics.object_pose(str(obj.id)))
        if (x, y, th) != (obj.x, obj.y, obj.theta):
            changed = True
            obj = SceneObject(obj.id, obj.kind, obj.colour, x, y, th, obj.scale, obj.variant)
        objs.append(obj)
    if not changed:
        return scene
    try:
        return Scene(table=scene.table, lighting=scene.lighting, objects=tuple(objs))
    except SceneError:
        return scene  # an object beyond the table edge (carried over it): keep the last view


def carry_directions(
    physics: ArmPhysics, distance: float, scene: Scene
) -> list[tuple[float, float]]:
    """Carry vectors to try: toward the table's middle first, then back toward the base, then
    the other ways round (the first the arm can follow is used)."""
    x, y, h = (float(v) for v in physics.ee_pose())
    mid = np.array([scene.table.width / 2, scene.table.depth / 2]) - (x, y)
    n = float(np.linalg.norm(mid))
    dirs = []
    if n > 1e-6:
        dirs.append(mid / n)
    back = np.array([-math.cos(h), -math.sin(h)])
    dirs += [back, -back, np.array([-back[1], back[0]]), np.array([back[1], -back[0]])]
    return [(float(d[0] * distance), float(d[1] * distance)) for d in dirs]


@dataclass(frozen=True)
class Capture:
    """One rendered state: what a camera frame showed, kept for the oracle and the video.

    ``physics_state`` (the top view's snapshot) is taken only while a task records video:
    at 30 Hz for several robots it was a tenth of the sim's time, for frames nobody drew."""

    view: View
    scene: Scene
    physics_state: dict[str, Any] | None
    footprint: NDArray[np.float64]
    q: NDArray[np.float64]
    ee_pose: NDArray[np.float64]


@dataclass
class TaskRun:
    """What the sim records of one task: its referent, grasp judge, video frames and steps."""

    task_id: str
    prompt: str
    resolution: Resolution
    grasp: bool
    constraints: tuple[str, ...]
    q0: tuple[float, ...]
    grasp_task: GraspTask
    recorder: Any = None
    records: list[StepRecord] = field(default_factory=list)
    states: list[dict[str, Any]] = field(default_factory=list)
    state: str = "queued"
    segmenter: str = ""
    converged_at: int | None = None
    used_constraints: tuple[str, ...] = ()
    t0: float = field(default_factory=time.perf_counter)
    sim_t0: float = 0.0
    renders0: tuple[int, int, int] = (0, 0, 0)
    """The camera's (cut, exact, bakes) counts when the task began."""
    out_dir: Path | None = None

    @property
    def referent_id(self) -> int | None:
        return self.resolution.object_id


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
        clock_ns: Callable[[], int] = time.time_ns,
        controller_name: str = "broyden (servo service)",
    ) -> None:
        self.robot = robot
        self.gscene = gscene
        self.config = config if config is not None else LoopConfig()
        self.out_dir = out_dir
        self.video = video
        self.clock_ns = clock_ns
        self.controller_name = controller_name
        self.camera = EyeInHandCamera(
            self.config.mount,
            size,
            self.config.heuristics,
            self.config.noise_sigma,
            exact=self.config.exact_render,
        )
        self.frames: FrameCache[Capture] = FrameCache(cache)
        self.names = {str(o.id): object_label(o) for o in gscene.scene.objects}
        self.run: TaskRun | None = None
        self.command_id: int | None = None
        """``frame_id`` of the last command applied (``JointState.command_id``)."""
        g = self.config.geometry
        if gscene.q0 is not None:
            q0 = np.asarray(gscene.q0, dtype=np.float64)
        else:
            q0 = sample_view_pose(gscene.scene, g, self.camera, _rng_for(gscene.seed, 1))
        self.q0: tuple[float, ...] = tuple(float(v) for v in q0)
        """The start pose of every episode: the scene's, never the prompt's."""
        self._reset()

    # ------------------------------------------------------------------ episodes

    def _reset(self) -> None:
        self.scene = self.gscene.scene
        self.camera.prime(self.scene)
        self.physics = build_physics(self.scene, np.asarray(self.q0), self.config.geometry)
        self._noise = _rng_for(self.gscene.seed, 2) if self.config.noise_sigma > 0 else None
        self._capture: Capture | None = None
        self._moved_sig = self._pose_signature()
        self._resting = False
        self.state_ns = self.clock_ns()
        """When the robot reached the state it is in (``stamp_ns`` of the frames showing it)."""

    def start_positions(self) -> dict[int, tuple[float, float]]:
        """Image positions of the objects' centres in the start view (for left/right prompts)."""
        from services.sim.arm import forward_kinematics

        pose = forward_kinematics(self.config.geometry, np.asarray(self.q0))
        pts = self.camera.project(pose, [[o.x, o.y] for o in self.gscene.scene.objects])
        return {o.id: (float(p[0]), float(p[1])) for o, p in zip(self.gscene.scene.objects, pts,
                                                                   strict=True)}  # fmt: skip

    def resolve(self, prompt: str, target: int | None = None) -> Resolution:
        """The prompt's referent: ``target`` when given (``--target``), else the world's grammar
        over the scene, with left/right taken in the start view."""
        if target is not None:
            obj = self.gscene.scene.object(target)
            return Resolution("resolved", obj.id, (obj.id,), f"{object_label(obj)}, given")
        return resolve_referent(self.gscene.scene, prompt, positions=self.start_positions())

    def begin_task(
        self,
        task_id: str,
        prompt: str,
        grasp: bool,
        constraints: tuple[str, ...],
        target: int | None = None,
    ) -> str:
        """A new episode for a task; returns a log line naming the referent (or why none)."""
        if self.run is not None:
            self.finish(None)
        self._reset()
        resolution = self.resolve(prompt, target)
        run = TaskRun(
            task_id=task_id,
            prompt=prompt,
            resolution=resolution,
            grasp=grasp,
            constraints=tuple(constraints or self.config.task.constraints),
            q0=self.q0,
            grasp_task=GraspTask(self.config.task, dict(self.names)),
            sim_t0=self.physics.time,
            renders0=self.camera.render_counts(),
        )
        if self.out_dir is not None:
            run.out_dir = self.out_dir / self.robot / task_id
            run.out_dir.mkdir(parents=True, exist_ok=True)
            if self.video:
                from services.sim.recording import VideoRecorder

                run.recorder = VideoRecorder(run.out_dir / "video.mp4")
        self.run = run
        return f"referent {resolution.status}: {resolution.reason}"

    # ------------------------------------------------------------------ sensing

    def capture(self) -> Capture:
        """The current state, rendered only when something moved since the last render."""
        if self._capture is None:
            self.scene = sync_scene(self.scene, self.physics)
            ee = self.physics.ee_pose()
            self._capture = Capture(
                view=self.camera.render(self.scene, ee, self._noise),
                scene=self.scene,
                physics_state=self.physics.state() if self._recording else None,
                footprint=self.camera.footprint(ee),
                q=self.physics.joint_angles(),
                ee_pose=ee,
            )
        return self._capture

    @property
    def _recording(self) -> bool:
        return self.run is not None and self.run.recorder is not None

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
            command_id=self.command_id,
            tracks_commands=True,
            **self._verdict_fields(),
        )

    def _verdict_fields(self) -> dict[str, Any]:
        """The active task's id, its referent when known and, once the grasp judge has an
        outcome, its verdict (what the servo ends the task with)."""
        run = self.run
        if run is None:
            return {}
        out: dict[str, Any] = {"task_id": run.task_id}
        if run.referent_id is not None:
            out["referent"] = self.names[str(run.referent_id)]
        task = run.grasp_task
        if run.grasp and task.outcome is not None:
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
        """The true visible mask (0/255) of the prompt's referent in frame ``frame_id``: the
        active task's referent for its own prompt, else what the grammar resolves. An empty
        mask when the referent is absent, unknown or out of view (the truth of "nothing the
        words single out" is nothing); ``LookupError`` when the frame is no longer cached."""
        cap = self.frames.get(frame_id)
        if cap is None:
            have = self.frames.ids()
            span = f"{have[0]}..{have[-1]}" if have else "none"
            raise LookupError(f"{self.robot} frame {frame_id} is no longer cached (have {span})")
        run = self.run
        res = run.resolution if run is not None and run.prompt == prompt else self.resolve(prompt)
        mask = None if res.object_id is None else cap.view.object_masks.get(res.object_id)
        if mask is None:
            return np.zeros(cap.view.labels.shape, np.uint8)
        return (mask > 0).astype(np.uint8) * 255

    # ------------------------------------------------------------------ acting

    def advance(self, dt: float) -> None:
        """Free-running: ``dt`` seconds of physics toward the targets the commands set.

        Every frame after it is a new measurement (``state_ns`` is now), but the view is
        rendered again only when something in it moved: an idle robot costs no renders."""
        if dt <= 0:
            return
        self.state_ns = self.clock_ns()
        if self.run is None and self._resting:
            return  # idle and nothing moving: no physics to run until a command comes
        t0 = self.physics.time
        self.physics.step(dt)
        if self.physics.time == t0:
            return  # less than a substep so far (it carries to the next call): nothing moved
        sig, last = self._pose_signature(), self._moved_sig
        moved = last.shape != sig.shape or float(np.max(np.abs(sig - last))) > 1e-7
        self._resting = not moved
        if moved:
            self._moved_sig = sig
            self._capture = None

    def _pose_signature(self) -> np.ndarray:
        """What the view depends on: joints, fingers, objects (to tell if anything moved)."""
        p = self.physics
        poses = [p.object_pose(i) for i in p.object_ids]
        return np.concatenate([p.joint_angles(), [p.finger_opening()], *poses])

    def apply(self, cmd: JointCommand, advance: bool = True) -> str | None:
        """Execute one command; returns a line worth logging (gripper actions, refusals).

        ``advance``: lockstep, one ``control_period`` of physics follows each joint command;
        free-running (False), the command only sets the targets :meth:`advance` moves to."""
        p = self.physics
        period = self.config.control_period
        note: str | None = None
        if self.run is not None and cmd.task_id not in (None, self.run.task_id):
            return f"ignored a command of task {cmd.task_id} (active: {self.run.task_id})"
        if cmd.q_target.size and not cmd.hold and cmd.gripper == "none":
            if cmd.q_target.shape != (3,):
                return f"ignored a command with {cmd.q_target.size} joints (this arm has 3)"
            if not np.all(np.isfinite(cmd.q_target)):
                return f"ignored a command with non-finite joint targets {cmd.q_target.tolist()}"
        self.command_id = cmd.frame_id
        self._resting = False
        if cmd.gripper != "none":
            note = self._gripper(cmd.gripper)
            self._capture = None
            self.state_ns = self.clock_ns()
            self._record_still(f"{cmd.gripper}: {note}")
            return note
        if cmd.hold:
            p.set_joint_targets(p.joint_angles())
        elif cmd.q_target.size:
            p.set_joint_targets(cmd.q_target)
        if advance and (cmd.hold or cmd.q_target.size):
            p.step(period)
        self._capture = None
        self.state_ns = self.clock_ns()
        return note

    def _gripper(self, action: str) -> str:
        p = self.physics
        run = self.run
        task = run.grasp_task if run is not None else None
        try:
            if action == "lower":
                blockers = tuple(p.gripper_blockers())
                if task is not None and task.phase is Phase.SERVO:
                    task.servo_ended("converged", "the servo converged and lowers the gripper")
                if task is not None and task.phase is Phase.LOWER:
                    task.lowered(blockers)
                if blockers:
                    names = ", ".join(self.names.get(b, b) for b in blockers)
                    return f"refused to lower: the fingers would land on {names}"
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
        for dx, dy in carry_directions(p, dist, self.scene):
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

    def _frame(self, cap: Capture, title: str, prob: Any, comp: Any) -> Frame:
        run = self.run
        return Frame(
            step=0 if run is None else len(run.records),
            title=title,
            view=cap.view,
            prob=prob,
            composition=comp,
            # None only for a capture taken before a recorder was attached; a cached capture
            # is dropped whenever anything moves, so the state now is the state it showed.
            physics_state=cap.physics_state or self.physics.state(),
            camera_footprint=cap.footprint,
            referent_id=None if run is None else run.referent_id,
            scene=cap.scene,
            prompt="" if run is None else run.prompt,
        )

    def _record_still(self, title: str) -> None:
        """A video frame of the current state without constraints (the grasp phases)."""
        run = self.run
        if run is None or run.recorder is None:
            return
        run.recorder.add(self._frame(self.capture(), f"{self.robot} {title}"[:64], None, None))

    def on_constraints(self, c: Constraints, prob: NDArray[np.uint8] | None = None) -> None:
        """Record the constraints of the active task as the servo received them: one step of
        the error plot and one video frame (with the mask, when the caller has it)."""
        run = self.run
        if run is None or c.task_id != run.task_id:
            return
        cap = self.frames.get(c.source_frame_id)
        if cap is None:
            return
        if c.found and not run.used_constraints:
            run.used_constraints = tuple(c.constraints)
        raw = None if c.raw is None else tuple(float(v) for v in c.raw)
        par = None
        if raw is not None and "par" in c.labels:
            par = float(np.degrees(np.arcsin(np.clip(raw[c.labels.index("par")], -1, 1))))
        step = len(run.records) + 1
        run.records.append(
            StepRecord(
                step=step,
                state=run.state,
                reason=c.reason,
                q=tuple(float(v) for v in cap.q),
                q_cmd=tuple(float(v) for v in cap.q),
                ee_pose=tuple(float(v) for v in cap.ee_pose),  # type: ignore[arg-type]
                found=c.found,
                labels=tuple(c.labels),
                raw=raw,
                error_norm=float(np.linalg.norm(c.error)) if c.found else None,
                error_px=c.error_px,
                par_deg=par,
            )
        )
        if run.recorder is not None:
            comp = from_message(c, cap.view.image.shape[:2])
            p = None if prob is None else prob.astype(np.float32) / 255.0
            title = f"{self.robot} frame {c.source_frame_id}: {run.state}"
            run.recorder.add(self._frame(cap, title, p, comp))

    def on_status(self, status: TaskStatus) -> bool:
        """Track the servo's view of the active task; True when it ended (then :meth:`finish`
        writes the report)."""
        run = self.run
        if run is None or status.task_id != run.task_id:
            return False
        converged = status.state == "grasping" or (status.state == "succeeded" and not run.grasp)
        if converged and run.converged_at is None:
            run.converged_at = status.step
        if status.state != run.state:
            run.state = status.state
            run.states.append(
                {"step": len(run.records), "state": status.state, "reason": status.reason}
            )
        return status.terminal

    def _judgement(self, status: TaskStatus | None) -> tuple[bool, str | None, str]:
        """``(success, failure, reason)``: the grasp judge's when it ran to an end, else the
        servo's (a task without grasp succeeds when the servo converged)."""
        run = self.run
        assert run is not None
        task = run.grasp_task
        if status is not None and task.phase is Phase.SERVO and status.state == "failed":
            # the servo gave up before any grasp: the judge names why, as the robot sees it
            lost = status.reason.startswith("target lost")
            g = self.config.geometry
            q = self.physics.joint_angles()
            at_limit = bool(np.any(q <= g.lower + 2e-3) or np.any(q >= g.upper - 2e-3))
            why = status.reason.removeprefix("target lost: ")
            task.servo_ended("target_lost" if lost else "failed", why, at_limit)
        o = task.outcome
        if run.grasp and o is not None:
            return o.success, o.failure, o.reason
        if status is None:
            return False, "interrupted", "the sim stopped (or a new task began) before its end"
        if not run.grasp and status.state == "succeeded":
            return True, None, status.reason
        return False, status.state, status.reason

    def verdict(self, status: TaskStatus | None) -> Verdict:
        """The honest verdict of the active task: the robot's judgement against the referent."""
        run = self.run
        assert run is not None
        success, failure, reason = self._judgement(status)
        held = self.physics.held_object
        res = run.resolution
        return judge(
            success,
            failure,
            reason,
            grasp=run.grasp,
            grasped=None if held is None else self.names.get(held, held),
            referent=None if res.object_id is None else self.names[str(res.object_id)],
            resolution=res,
        )

    def result(self, status: TaskStatus | None, wall_s: float | None = None) -> GraspRun:
        """The active task's :class:`GraspRun`."""
        run = self.run
        assert run is not None
        v = self.verdict(status)
        last = next((r for r in reversed(run.records) if r.found), None)
        return GraspRun(
            success=v.success,
            reason=v.reason,
            failure=v.failure,
            verdict=v,
            steps=status.step if status is not None else len(run.records),
            converged_at=run.converged_at,
            final_error_px=None if last is None else last.error_px,
            final_par_deg=None if last is None else last.par_deg,
            prompt=run.prompt,
            segmenter=run.segmenter or "bus",
            image_size=self.camera.size,
            controller=self.controller_name,
            constraints=run.used_constraints or run.constraints,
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
            wall_s=time.perf_counter() - run.t0 if wall_s is None else wall_s,
            notes=[f"referent: {run.resolution.reason}", self._render_note(run)],
        )

    def _render_note(self, run: TaskRun) -> str:
        cut, exact, bakes = (
            a - b for a, b in zip(self.camera.render_counts(), run.renders0, strict=True)
        )
        if self.camera.planes is None:
            return f"camera: {exact} frames rendered exactly (no baked plane for this camera)"
        return (
            f"camera: {cut} frames cut from the baked plane, {exact} rendered exactly, "
            f"{bakes} bakes"
        )

    def finish(self, status: TaskStatus | None) -> dict[str, Any]:
        """Close the active task's recording: video, error plot and ``report.json``."""
        run = self.run
        assert run is not None
        graspr = self.result(status)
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

                files["plot"] = str(plot_errors(graspr, run.out_dir / "error.png"))
            path = run.out_dir / "report.json"
            report["files"] = files
            path.write_text(json.dumps(report, indent=2, default=str) + "\n", encoding="utf-8")
            files["report"] = str(path)
        report["files"] = files
        self.run = None
        return report
