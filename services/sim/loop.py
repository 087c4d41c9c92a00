"""The closed grasp loop in one process (paper Alg. 1 on the simulated arm).

Every control period: render the eye-in-hand view -> segment it (the oracle's ground-truth
visible mask of the target, or a checkpoint with a prompt) -> compose the constraints ->
``controller.step(error, q)`` -> joint targets -> advance the physics by the control period ->
copy the physics poses back into the rendered scene. When the controller converges the grasp
task takes over (:mod:`services.sim.task`): lower, close, check the held object, lift, carry
10 cm, check for slip.

Everything runs on simulated time with seeded randomness, so a scene, target and configuration
give the same trajectory and result on every run; only the wall-clock fields differ.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from services.composer.constraints import Composition, Heuristics, compose
from services.servo import AnalyticController, ControllerConfig, UIBVSController
from services.sim.arm import ArmGeometry, IKError
from services.sim.camera_rig import CameraMount, EyeInHandCamera
from services.sim.image_model import TargetModel, analytic_jacobian
from services.sim.physics import ArmPhysics
from services.sim.scenes import MASSES, GraspScene, _rng_for, sample_start_pose
from services.sim.task import GraspTask, Phase, TaskConfig, select_constraints
from services.world.prompts import prompt_for_target
from services.world.render import View
from services.world.scene import Scene, SceneError, SceneObject
from services.world.shapes import get_geometry

__all__ = [
    "Frame",
    "FrameSink",
    "GraspRun",
    "LoopConfig",
    "ModelSegmenter",
    "OracleSegmenter",
    "SegmentFn",
    "StepRecord",
    "build_physics",
    "run_grasp",
    "sync_scene",
]

ControllerName = Literal["broyden", "analytic"]


class SegmentFn(Protocol):
    """What the loop needs from a segmenter: a name, its input size, and view -> probability."""

    name: str
    size: tuple[int, int]

    def __call__(self, view: View, target: SceneObject, prompt: str) -> NDArray[np.float32]: ...


class OracleSegmenter:
    """Ground truth: the target's visible mask as a probability map (ignores the prompt)."""

    name = "oracle"

    def __init__(self, size: tuple[int, int] = (224, 224)) -> None:
        self.size = (int(size[0]), int(size[1]))

    def __call__(self, view: View, target: SceneObject, prompt: str) -> NDArray[np.float32]:
        mask = view.object_masks.get(target.id)
        if mask is None:
            return np.zeros(view.labels.shape, np.float32)
        return mask.astype(np.float32)


class ModelSegmenter:
    """A :class:`~services.segmenter.inference.Segmenter` answering the prompt per frame."""

    def __init__(self, segmenter: Any, name: str) -> None:
        self.segmenter = segmenter
        self.name = name
        self.size = tuple(int(v) for v in segmenter.size)

    def __call__(self, view: View, target: SceneObject, prompt: str) -> NDArray[np.float32]:
        return self.segmenter.predict(view.image, prompt)[0]


@dataclass(frozen=True)
class LoopConfig:
    """How the loop runs. ``control_period`` (s of simulated time per command; the paper sent
    commands at 1 Hz, 0.3 s lets the joint servos (10/s gain) reach ~95 % of each step);
    ``max_steps`` controller calls in all (the last one reports the give-up); ``tolerance`` on
    the weighted error norm (px, par weighted by W/4: 2 px is ~3 mm at the grasp point and
    ~2 degrees); ``noise_sigma`` camera sensor noise (0..1 image units)."""

    task: TaskConfig = field(default_factory=TaskConfig)
    controller: ControllerName = "broyden"
    control_period: float = 0.3
    max_steps: int = 150
    tolerance: float = 2.0
    gain: float = 0.5
    noise_sigma: float = 0.0
    mount: CameraMount = field(default_factory=CameraMount)
    heuristics: Heuristics = field(default_factory=Heuristics)
    largest_component: bool = False
    track_target: bool = True
    """Follow one mask blob: the largest at first, then the one nearest the last principal
    point (as the composer service does by default; ``--no-track`` there)."""
    geometry: ArmGeometry = field(default_factory=ArmGeometry)

    def __post_init__(self) -> None:
        if self.controller not in ("broyden", "analytic"):
            raise ValueError(f"controller must be 'broyden' or 'analytic', got {self.controller!r}")
        if not 0.01 <= self.control_period <= 5.0:
            raise ValueError(f"control_period must be in [0.01, 5] s, got {self.control_period}")
        if self.max_steps < 2:
            raise ValueError(f"max_steps must be >= 2, got {self.max_steps}")
        if not self.noise_sigma >= 0:
            raise ValueError(f"noise_sigma must be >= 0, got {self.noise_sigma}")

    def controller_config(self) -> ControllerConfig:
        g = self.geometry
        return ControllerConfig(
            gain=self.gain,
            tolerance=self.tolerance,
            max_steps=self.max_steps - 1,  # the controller reports the give-up one call later
            q_min=tuple(float(v) for v in g.lower),
            q_max=tuple(float(v) for v in g.upper),
        )


@dataclass(frozen=True)
class StepRecord:
    """One control step: what was seen and commanded."""

    step: int
    state: str
    reason: str
    q: tuple[float, ...]
    q_cmd: tuple[float, ...]
    ee_pose: tuple[float, float, float]
    found: bool
    labels: tuple[str, ...]
    raw: tuple[float, ...] | None
    error_norm: float | None
    error_px: float | None
    par_deg: float | None

    def to_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "state": self.state,
            "q": list(self.q),
            "ee_pose": list(self.ee_pose),
            "found": self.found,
            "raw": None if self.raw is None else dict(zip(self.labels, self.raw, strict=True)),
            "error_norm": self.error_norm,
            "error_px": self.error_px,
            "par_deg": self.par_deg,
        }


@dataclass(frozen=True)
class Frame:
    """What a recorder gets per step (and per grasp phase, with ``composition`` None)."""

    step: int
    title: str
    view: View
    prob: NDArray[np.float32] | None
    composition: Composition | None
    physics_state: dict[str, Any]
    camera_footprint: NDArray[np.float64]
    target_id: int
    scene: Scene


class FrameSink(Protocol):
    def add(self, frame: Frame) -> None: ...


@dataclass
class GraspRun:
    """Everything a run produced; :meth:`to_json` is what ``sim run --json`` prints."""

    success: bool
    reason: str
    failure: str | None
    steps: int
    converged_at: int | None
    final_error_px: float | None
    final_par_deg: float | None
    grasped: bool
    held: str | None
    target: dict[str, Any]
    prompt: str
    segmenter: str
    image_size: tuple[int, int]
    controller: str
    constraints: tuple[str, ...]
    constraints_requested: tuple[str, ...]
    scene: dict[str, Any]
    q0: tuple[float, ...]
    records: list[StepRecord]
    states: list[dict[str, Any]]
    sim_time_s: float
    wall_s: float
    notes: list[str] = field(default_factory=list)

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else float("inf")

    def to_json(self, trajectory: bool = False) -> dict[str, Any]:
        """JSON-ready summary; ``trajectory`` adds every step's record."""
        out: dict[str, Any] = {
            "success": self.success,
            "reason": self.reason,
            "failure": self.failure,
            "steps": self.steps,
            "converged_at": self.converged_at,
            "final_error_px": self.final_error_px,
            "final_par_deg": self.final_par_deg,
            "grasped": self.grasped,
            "held": self.held,
            "target": self.target,
            "prompt": self.prompt,
            "segmenter": self.segmenter,
            "image_size": list(self.image_size),
            "controller": self.controller,
            "constraints": list(self.constraints),
            "constraints_requested": list(self.constraints_requested),
            "scene": self.scene,
            "q0": list(self.q0),
            "states": self.states,
            "notes": self.notes,
            "sim_time_s": self.sim_time_s,
            "wall_s": self.wall_s,
            "steps_per_s": self.steps_per_s,
        }
        if trajectory:
            out["trajectory"] = [r.to_dict() for r in self.records]
        return out


# -------------------------------------------------------------------------------- helpers


def build_physics(scene: Scene, q0: NDArray[np.float64], geometry: ArmGeometry) -> ArmPhysics:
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


def _resolve_target(gscene: GraspScene, target: str | int) -> int:
    if isinstance(target, int) and not isinstance(target, bool):
        gscene.scene.object(target)
        return target
    return gscene.target_id(str(target))


def _at_limit(geometry: ArmGeometry, q: NDArray[np.float64], tol: float = 2e-3) -> bool:
    return bool(np.any(q <= geometry.lower + tol) or np.any(q >= geometry.upper - tol))


# -------------------------------------------------------------------------------- the loop


def run_grasp(
    gscene: GraspScene,
    target: str | int,
    segmenter: SegmentFn,
    config: LoopConfig | None = None,
    *,
    prompt: str | None = None,
    sink: FrameSink | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> GraspRun:
    """Servo to ``target`` (a kind, or an object id) in ``gscene`` and try to grasp it."""
    cfg = config if config is not None else LoopConfig()
    wall0 = clock()
    geom = cfg.geometry
    tid = _resolve_target(gscene, target)
    scene = gscene.scene
    obj = scene.object(tid)
    prompt_text = prompt if prompt is not None else prompt_for_target(obj.kind, obj.colour)
    camera = EyeInHandCamera(cfg.mount, segmenter.size, cfg.heuristics, cfg.noise_sigma)
    if gscene.q0 is not None:
        q0 = np.asarray(gscene.q0, dtype=np.float64)
    else:
        q0 = sample_start_pose(scene, tid, geom, camera, _rng_for(gscene.seed, 1, tid))
    physics = build_physics(scene, q0, geom)
    noise_rng = _rng_for(gscene.seed, 2, tid) if cfg.noise_sigma > 0 else None
    key = str(tid)
    labels = {str(o.id): f"{o.kind} (id {o.id})" for o in scene.objects}
    task = GraspTask(key, cfg.task, labels)
    notes: list[str] = []

    def look() -> tuple[View, NDArray[np.float32]]:
        view = camera.render(scene, physics.ee_pose(), noise_rng)
        return view, segmenter(view, scene.object(tid), prompt_text)

    def comp_of(
        prob: NDArray[np.float32], names: tuple[str, ...], prev: Any, point: Any = None
    ) -> Composition:
        return compose(
            prob,
            names,
            cfg.heuristics,
            largest_component=cfg.largest_component or cfg.track_target,
            previous_direction=prev,
            previous_point=point if cfg.track_target else None,
        )

    def emit(step: int, title: str, view: View, prob: Any, comp: Composition | None) -> None:
        if sink is None:
            return
        sink.add(
            Frame(
                step=step,
                title=title,
                view=view,
                prob=prob,
                composition=comp,
                physics_state=physics.state(),
                camera_footprint=camera.footprint(physics.ee_pose()),
                target_id=tid,
                scene=scene,
            )
        )

    # First look decides whether the target is round (line constraints dropped).
    view, prob = look()
    first = comp_of(prob, cfg.task.constraints, None)
    elong = first.features.elongation if first.features is not None else None
    names, note = select_constraints(cfg.task.constraints, elong, cfg.task.round_elongation)
    if note:
        notes.append(note)

    ctrl_cfg = cfg.controller_config()
    if cfg.controller == "analytic":
        model = TargetModel(obj, camera, names, cfg.heuristics)
        controller: UIBVSController | AnalyticController = AnalyticController(
            analytic_jacobian(geom, model), ctrl_cfg
        )
    else:
        model = None
        controller = UIBVSController(ctrl_cfg)

    records: list[StepRecord] = []
    states: list[dict[str, Any]] = []
    prev_dir = prev_pt = None
    last_state = None
    converged_at = None
    step = 0
    cmd = None
    while True:
        comp = comp_of(prob, names, prev_dir, prev_pt)
        if comp.features is not None:
            prev_dir, prev_pt = comp.features.direction, comp.features.point
        q = physics.joint_angles()
        if model is not None:
            model.target = scene.object(tid)
        cmd = controller.step(comp.error, q)
        step += 1
        state = cmd.state.value
        if state != last_state:
            states.append({"step": step, "state": state, "reason": cmd.reason})
            last_state = state
        records.append(
            StepRecord(
                step=step,
                state=state,
                reason=cmd.reason,
                q=tuple(float(v) for v in q),
                q_cmd=tuple(float(v) for v in cmd.q_cmd),
                ee_pose=tuple(float(v) for v in physics.ee_pose()),  # type: ignore[arg-type]
                found=comp.found,
                labels=comp.labels,
                raw=None if comp.raw is None else tuple(float(v) for v in comp.raw),
                error_norm=cmd.diagnostics.error_norm,
                error_px=comp.error_px,
                par_deg=comp.par_deg,
            )
        )
        emit(step, f"step {step}: {state}", view, prob, comp)
        if cmd.done:
            break
        physics.set_joint_targets(cmd.q_cmd)
        physics.step(cfg.control_period)
        scene = sync_scene(scene, physics)
        view, prob = look()

    assert cmd is not None
    if cmd.state.value == "converged":
        converged_at = step
    task.servo_ended(cmd.state.value, cmd.reason, _at_limit(geom, physics.joint_angles()))
    grasped = False
    ref = None
    if task.phase is Phase.LOWER:
        blockers = physics.gripper_blockers()
        task.lowered(blockers)
        if task.phase is Phase.CLOSE:
            physics.lower_gripper()
    if task.phase is Phase.CLOSE:
        result = physics.close_gripper()
        scene = sync_scene(scene, physics)
        task.closed(result.object_id, result.reason)
        grasped = result.object_id == key
        if sink is not None:
            emit(step, f"closed: {result.reason}", look()[0], None, None)
    if task.phase is Phase.LIFT:
        ref = physics.relative_pose(key)
        physics.raise_gripper()
        task.lifted()
    if task.phase is Phase.CARRY:
        assert ref is not None
        move = None
        errors = []
        for dx, dy in _carry_directions(physics, cfg.task.carry_distance, scene):
            try:
                move = physics.carry(dx, dy)
                break
            except IKError as exc:
                errors.append(str(exc))
        scene = sync_scene(scene, physics)
        if move is None:
            task.no_carry_path(errors[-1] if errors else "no direction tried")
        else:
            held = physics.held_object
            slip_m, slip_rad = move.max_slip_m, move.max_slip_rad
            if held == key:
                now = physics.relative_pose(key)
                slip_m = max(slip_m, float(np.hypot(*(now[:2] - ref[:2]))))
                d = (now[2] - ref[2] + math.pi) % (2 * math.pi) - math.pi
                slip_rad = max(slip_rad, abs(float(d)))
            task.carried(held, slip_m, slip_rad)
        if sink is not None:
            emit(step, f"carried: {task.phase.value}", look()[0], None, None)
    for phase, note_text in task.history[1:]:
        states.append({"step": step, "state": phase, "reason": note_text})

    outcome = task.outcome
    assert outcome is not None
    last = next((r for r in reversed(records) if r.found), None)
    return GraspRun(
        success=outcome.success,
        reason=outcome.reason,
        failure=outcome.failure,
        steps=step,
        converged_at=converged_at,
        final_error_px=None if last is None else last.error_px,
        final_par_deg=None if last is None else last.par_deg,
        grasped=grasped,
        held=physics.held_object,
        target={"id": tid, "kind": obj.kind, "colour": obj.colour},
        prompt=prompt_text,
        segmenter=segmenter.name,
        image_size=camera.size,
        controller=cfg.controller,
        constraints=names,
        constraints_requested=cfg.task.constraints,
        scene={"source": gscene.source, "seed": gscene.seed, "objects": len(scene.objects)},
        q0=tuple(float(v) for v in q0),
        records=records,
        states=states,
        sim_time_s=physics.time,
        wall_s=clock() - wall0,
        notes=notes,
    )


def _carry_directions(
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
