"""What a grasp episode is run with and what it leaves: the loop's configuration, one record per
control step, the frames a recorder draws, and the run's result. Plain data, shared by the
in-process harness (:mod:`services.sim.loop`) and the sim service's robots
(:mod:`services.sim.robot`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from services.composer.constraints import Composition, Heuristics
from services.servo import ControllerConfig
from services.sim.arm import ArmGeometry
from services.sim.camera_rig import CameraMount
from services.sim.task import TaskConfig
from services.sim.verdict import Verdict
from services.world.render import View
from services.world.scene import Scene

__all__ = ["ControllerName", "Frame", "FrameSink", "GraspRun", "LoopConfig", "StepRecord"]

ControllerName = Literal["broyden", "analytic"]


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
    pipeline_period: float = 0.05
    """Simulated wall time of one camera-to-command exchange, which the servo's watchdog and
    timeouts count (the bus's loop takes 40-70 ms a step here). It must stay below the
    watchdog's 0.15 s, as on the bus: with the control period in its place the watchdog held
    the arm after the first probe, which the bus never does."""
    max_steps: int = 150
    tolerance: float = 2.0
    gain: float = 0.5
    noise_sigma: float = 0.0
    exact_render: bool = False
    """Draw every camera frame from scratch instead of cutting it from the baked table plane
    (:class:`~services.sim.camera_rig.EyeInHandCamera`); the two differ by one resampling."""
    mount: CameraMount = field(default_factory=CameraMount)
    heuristics: Heuristics = field(default_factory=Heuristics)
    track_target: bool = True
    """Follow one mask blob: the largest at first, then the one nearest the last principal
    point (as the composer service does by default; ``--no-track`` there)."""
    geometry: ArmGeometry = field(default_factory=ArmGeometry)
    probe_return: bool = True
    """Broyden's probing: out and back per joint (the reference practice; default) or a
    staircase; see :class:`services.servo.ControllerConfig`."""
    broyden_lambda_max: float = 1.0
    """The Broyden step size for large motions; 0.05 is the paper's fixed step."""

    def __post_init__(self) -> None:
        if self.controller not in ("broyden", "analytic"):
            raise ValueError(f"controller must be 'broyden' or 'analytic', got {self.controller!r}")
        if not 0.001 <= self.pipeline_period <= 5.0:
            raise ValueError(f"pipeline_period must be in [0.001, 5] s, got {self.pipeline_period}")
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
            probe_return=self.probe_return,
            broyden_lambda_max=self.broyden_lambda_max,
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
    referent_id: int | None
    """The prompt's referent, marked in the top view when known."""
    scene: Scene
    prompt: str = ""
    """What the task asked for, written on the camera panel."""


class FrameSink(Protocol):
    def add(self, frame: Frame) -> None: ...


@dataclass
class GraspRun:
    """Everything a run produced; :meth:`to_json` is what ``sim run --json`` prints.

    ``success`` is the robot's own judgement (an object grasped and carried; see
    :mod:`services.sim.task`), ``verdict`` compares what was grasped with the prompt's referent
    (:mod:`services.sim.verdict`): ``verdict.correct`` is the honest figure.
    """

    success: bool
    reason: str
    failure: str | None
    verdict: Verdict
    steps: int
    converged_at: int | None
    final_error_px: float | None
    final_par_deg: float | None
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
    def correct(self) -> bool | None:
        return self.verdict.correct

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.wall_s if self.wall_s > 0 else float("inf")

    def to_json(self, trajectory: bool = False) -> dict[str, Any]:
        """JSON-ready summary; ``trajectory`` adds every step's record."""
        out: dict[str, Any] = {
            "success": self.success,
            "correct": self.verdict.correct,
            "reason": self.reason,
            "failure": self.failure,
            **self.verdict.to_json(),
            "steps": self.steps,
            "converged_at": self.converged_at,
            "final_error_px": self.final_error_px,
            "final_par_deg": self.final_par_deg,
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
