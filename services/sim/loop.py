"""Algorithm 1 in one process: the very cores the services run, wired by plain calls on
simulated time (what ``promptservo sim run`` and ``sim batch`` drive).

One exchange per camera period mirrors the bus pipeline message for message:

    plant (:class:`~services.sim.robot.SimRobot`) --CameraFrame, JointState-->
    segmenter (oracle or model) --MaskFrame--> composer (:class:`ComposerCore`) --Constraints-->
    servo (:class:`~services.servo.runner.TaskRunner`) --JointCommand--> plant

with the same message types, the same constraint choice and target tracking, the same task
lifecycle, probing, Broyden update and grasp sequence as the segmenter, composer, servo and sim
services; only the transport is a function call and the clock is the simulation's. The plant's
grasp judge and the honest verdict (:mod:`services.sim.verdict`) decide the result; the prompt's
referent is never shown to the robot: it starts from the scene's own pose, and the oracle
segmenter is the only part that reads the referent (it *is* the ground truth).

Everything is seeded, so a scene, prompt and configuration give the same trajectory and result
on every run; only the wall-clock fields differ.
"""

from __future__ import annotations

import itertools
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from services.bus.messages import CameraFrame, TaskSpec, TaskStatus
from services.composer.tracking import ComposerCore
from services.composer.wire import to_message
from services.segmenter.masks import Presence, mask_frame, predict_judged
from services.servo import AnalyticController, ControllerConfig
from services.servo.controller import Command
from services.servo.runner import Outputs, RunnerConfig, TaskRunner
from services.sim.episode import (
    ControllerName,
    Frame,
    FrameSink,
    GraspRun,
    LoopConfig,
    StepRecord,
)
from services.sim.image_model import TargetModel, analytic_jacobian
from services.sim.robot import SimRobot, build_physics, sync_scene
from services.sim.scenes import GraspScene
from services.world.prompts import prompt_for_target

__all__ = [
    "ControllerName",
    "Frame",
    "FrameSink",
    "GraspRun",
    "GroundTruth",
    "LoopConfig",
    "ModelSegmenter",
    "OracleSegmenter",
    "SegmentFn",
    "SimClock",
    "StepRecord",
    "build_physics",
    "run_grasp",
    "sync_scene",
]

ROBOT = "sim-0"


class GroundTruth(Protocol):
    """The plant's true visible mask (0/255) of a prompt's referent in one of its frames."""

    def __call__(self, frame_id: int, prompt: str) -> NDArray[np.uint8]: ...


Segmented = NDArray[np.float32] | tuple[NDArray[np.float32], Presence | None]
"""A probability map, or a map and the model's presence judgement (it travels on the mask)."""


class SegmentFn(Protocol):
    """What the loop needs from a segmenter: a name, its input size, and frame -> probability
    (:data:`Segmented`). ``truth`` is offered to every segmenter; only the oracle reads it."""

    name: str
    size: tuple[int, int]

    def __call__(self, frame: CameraFrame, prompt: str, truth: GroundTruth) -> Segmented: ...


class OracleSegmenter:
    """Ground truth: the referent's visible mask (empty when it is absent, out of view, or
    the prompt's referent is unknown)."""

    name = "oracle"

    def __init__(self, size: tuple[int, int] = (224, 224)) -> None:
        self.size = (int(size[0]), int(size[1]))

    def __call__(self, frame: CameraFrame, prompt: str, truth: GroundTruth) -> NDArray[np.float32]:
        try:
            return truth(frame.frame_id, prompt).astype(np.float32) / 255.0
        except LookupError:
            return np.zeros(frame.shape, np.float32)


class ModelSegmenter:
    """A :class:`~services.segmenter.inference.Segmenter` answering the prompt per frame, with
    its presence judgement when the model has a presence head."""

    def __init__(self, segmenter: Any, name: str) -> None:
        self.segmenter = segmenter
        self.name = name
        self.size = tuple(int(v) for v in segmenter.size)

    def __call__(
        self, frame: CameraFrame, prompt: str, truth: GroundTruth
    ) -> tuple[NDArray[np.float32], Presence | None]:
        (prob,), (presence,) = predict_judged(self.segmenter, [frame.image], [prompt])
        return prob, presence


@dataclass
class SimClock:
    """Simulated time in ns: one camera period per exchange, 1 us per message delivered (so
    every stamp a consumer compares is strictly later than the one before)."""

    ns: int = 1_000_000_000

    def now_ns(self) -> int:
        return self.ns

    def advance(self, seconds: float) -> int:
        self.ns += max(1, int(round(seconds * 1e9)))
        return self.ns


class _AnalyticStepper:
    """The analytic-Jacobian reference controller behind the runner's controller interface.
    It is built at its first step, once the composer has chosen the constraints, and reads the
    referent's current pose from the plant (a reference may know the truth; the Broyden
    controller does not)."""

    def __init__(
        self, cfg: ControllerConfig, plant: SimRobot, composer: ComposerCore, target: int
    ) -> None:
        self.cfg, self.plant, self.composer, self.target = cfg, plant, composer, target
        self._ctrl: AnalyticController | None = None
        self._model: TargetModel | None = None

    def step(self, error: np.ndarray | None, q: np.ndarray) -> Command:
        if self._ctrl is None:
            names = self.composer.constraints_of(self.plant.robot)
            names = names or self.plant.config.task.constraints
            obj = self.plant.scene.object(self.target)
            self._model = TargetModel(obj, self.plant.camera, names, self.plant.config.heuristics)
            jac = analytic_jacobian(self.plant.config.geometry, self._model)
            self._ctrl = AnalyticController(jac, self.cfg)
        assert self._model is not None
        self._model.target = self.plant.scene.object(self.target)
        return self._ctrl.step(error, q)


def _instance_id(name: str) -> str:
    """A valid bus instance id for a segmenter's display name (a checkpoint path, say)."""
    tail = re.sub(r"[^A-Za-z0-9_.-]+", "-", name.rstrip("/").rsplit("/", 1)[-1]).strip("-.")
    return (tail or "segmenter")[:64]


def _target_id(gscene: GraspScene, target: str | int) -> int:
    if isinstance(target, int) and not isinstance(target, bool):
        gscene.scene.object(target)
        return target
    return gscene.target_id(str(target))


def run_grasp(
    gscene: GraspScene,
    segmenter: SegmentFn,
    config: LoopConfig | None = None,
    *,
    prompt: str | None = None,
    target: str | int | None = None,
    grasp: bool = True,
    sink: FrameSink | None = None,
    clock: Callable[[], float] = time.perf_counter,
) -> GraspRun:
    """Run one task on ``gscene`` through the services' cores and judge it honestly.

    ``prompt`` is what the segmenter reads (default: the catalogue prompt for ``target``).
    ``target`` (a kind or an object id) states the referent for the verdict; without it the
    world's grammar resolves the prompt. Neither moves the start pose.
    """
    cfg = config if config is not None else LoopConfig()
    wall0 = clock()
    tid = None if target is None else _target_id(gscene, target)
    if prompt is None:
        if tid is None:
            raise ValueError("give a prompt, or a target to word the prompt for")
        obj = gscene.scene.object(tid)
        prompt = prompt_for_target(obj.kind, obj.colour)
    sim = SimClock()
    plant = SimRobot(
        ROBOT, gscene, cfg, size=segmenter.size, video=False, clock_ns=sim.now_ns,
        controller_name=cfg.controller,
    )  # fmt: skip
    composer = ComposerCore(cfg.heuristics, track_target=cfg.track_target)
    ids = itertools.count(1)
    factory = None
    if cfg.controller == "analytic":
        if tid is None:
            raise ValueError("the analytic reference controller needs the referent: give target")
        factory = lambda c: _AnalyticStepper(c, plant, composer, tid)  # noqa: E731
    runner = TaskRunner(
        ROBOT, ids.__next__, RunnerConfig(), cfg.controller_config(), controller_factory=factory
    )
    spec = TaskSpec(
        robot=ROBOT,
        frame_id=next(ids),
        stamp_ns=sim.now_ns(),
        task_id=f"sim-{gscene.seed}",
        prompt=prompt,
        constraints=cfg.task.constraints,
        grasp=grasp,
        created_ns=sim.now_ns(),
    )
    sim.advance(1e-6)
    plant.begin_task(spec.task_id, prompt, grasp, cfg.task.constraints, target=tid)
    assert plant.run is not None
    plant.run.segmenter = segmenter.name
    plant.run.recorder = sink
    composer.on_task(spec)
    instance = _instance_id(segmenter.name)
    final: list[TaskStatus] = []

    def deliver(out: Outputs) -> None:
        for cmd in out.commands:
            sim.advance(1e-6)
            plant.apply(cmd)
        for st in out.statuses:
            if plant.on_status(st):
                final.append(st)

    deliver(runner.on_task(spec, sim.now_ns()))
    # every controller call takes one exchange, the grasp a few more, timeouts a few periods
    limit = cfg.max_steps + 10 + int(30 / cfg.pipeline_period)
    for _ in range(limit):
        if final:
            break
        fid = next(ids)
        frame = plant.camera_frame(fid)
        js = plant.joint_state(fid, frame.stamp_ns)
        deliver(runner.on_joints(js, sim.advance(1e-6)))
        active = runner.active
        if not final and active is not None and runner.status(active.task_id) is not None:
            state = runner.status(active.task_id).state  # type: ignore[union-attr]
            if state in ("queued", "probing", "servoing"):
                out = segmenter(frame, prompt, plant.oracle_mask)
                prob, presence = out if isinstance(out, tuple) else (out, None)
                mask = mask_frame(
                    frame, prob, prompt=prompt, segmenter=instance, frame_id=next(ids),
                    done_ns=sim.advance(1e-6), task_id=spec.task_id, encoding="raw",
                    presence=presence,
                )  # fmt: skip
                comp = composer.compose(mask)
                cons = to_message(mask, comp, next(ids), sim.advance(1e-6))
                plant.on_constraints(cons, mask.prob)
                deliver(runner.on_constraints(cons, sim.advance(1e-6)))
        deliver(runner.tick(sim.advance(cfg.pipeline_period)))
    status = final[0] if final else None
    result = plant.result(status, wall_s=clock() - wall0)
    result.notes += [n.text for n in composer.drain_notes()]
    return result
