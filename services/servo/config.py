"""The servo controllers' parameters: :class:`ControllerConfig` and ViSP's :class:`AdaptiveGain`.

Apart from the state machines because both controllers (Broyden UIBVS and the analytic
reference) and the services that build them from flags share one validated parameter set, and
reading or changing a parameter should not mean reading the control law.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

__all__ = ["AdaptiveGain", "ControllerConfig"]


@dataclass(frozen=True)
class AdaptiveGain:
    """ViSP's adaptive gain ``k(|e|) = (k0 - kinf) exp(-k0' |e| / (k0 - kinf)) + kinf``.

    ``at_zero`` = k(0), ``at_infinity`` = k(inf), ``slope_at_zero`` = -dk/d|e| at 0 (per error
    unit, here pixels). As in ViSP the gain is largest near the goal, which shortens the slow
    exponential tail, and smallest far away, where a large error would otherwise command large
    motions (the step clamp bounds those too). Defaults are scaled for pixel errors: the gain
    moves from 0.9 to 0.3 over roughly 10 px.
    """

    at_zero: float = 0.9
    at_infinity: float = 0.3
    slope_at_zero: float = 0.06

    def __post_init__(self) -> None:
        if not (self.at_zero >= self.at_infinity > 0.0):
            raise ValueError(
                f"need at_zero >= at_infinity > 0, got {self.at_zero}, {self.at_infinity}"
            )
        if self.slope_at_zero <= 0.0:
            raise ValueError(f"slope_at_zero must be > 0, got {self.slope_at_zero}")

    def __call__(self, error_norm: float) -> float:
        span = self.at_zero - self.at_infinity
        if span == 0.0:
            return self.at_infinity
        return span * math.exp(-self.slope_at_zero * error_norm / span) + self.at_infinity


@dataclass(frozen=True)
class ControllerConfig:
    """All controller parameters. Angles in radians, errors in the composer's units (pixels,
    with par already weighted to pixels).

    Control law
      ``gain`` 0.5: ``dq = -gain J^+ e``; 0.5 halves the error per step with an exact J and
      leaves margin for J errors. ``adaptive_gain`` (None) replaces it with ViSP's schedule.
      ``damping`` 1e-3: damped least squares with ``mu = damping * sigma_max(J)`` (relative, so
      unit-free); directions with ``sigma << mu`` are suppressed instead of exploding.
      ``max_step`` 0.1 rad: the largest per-joint change per step; the step is scaled (not
      clipped per joint) so its direction is kept.
      ``q_min`` / ``q_max`` (None): joint limits; commands are clamped and joints pinned at a
      limit are removed from the solve so the others do the work.
    Jacobian estimation
      ``probe_angle`` 5 deg: exploratory motion per joint (reversed if the limit is closer).
      ``probe_return`` True: move back after every probe, as the reference practice does, and
      check that the error at the base did not drift between returns (``2n`` steps); a probe
      that loses the target at its end is tried once the other way. False: a
      staircase, each probe starting where the last ended (``n`` steps, each secant measured
      between consecutive frames); it is 2 steps faster, but the view drifts by all ``n``
      probes, and on the bus a drifting view let the composer's blob tracking switch from the
      demo's banana to the lemon beside it, which out and back does not.
      ``broyden_lambda`` 0.05 (paper), ``broyden_eps`` 1e-9. ``broyden_lambda_max`` 1.0 and
      ``broyden_full_step`` 0.05 rad: the step size grows linearly with the measured motion,
      from ``broyden_lambda`` at rest to ``broyden_lambda_max`` for a motion of
      ``broyden_full_step`` or more (a large secant is far above noise, a small one is not);
      ``broyden_lambda_max = broyden_lambda`` is the paper's fixed step.
      ``min_dq_update`` 1e-3 rad, ``min_de_update`` 0.5: skip the Broyden update when the
      measured motion or error change is at noise level (a secant through noise corrupts J).
      ``max_condition`` 1e3 and ``on_ill_conditioned`` "reprobe": a J whose condition number
      exceeds it is not used; "reprobe" re-estimates J by probing, "restore" keeps the last good
      J. ``max_reprobes`` 2 bounds all re-probes (ill-conditioning, divergence, stall); when it is
      spent a bad Broyden update is rejected and other troubles fail.
    Termination
      ``tolerance`` 2.0 and ``converge_steps`` 3: converged when ``|e| <= tolerance`` on that many
      consecutive frames. ``max_missing`` 5 consecutive ``None`` errors -> target_lost.
      ``jump_threshold`` 100.0: ``|de - J dq|`` above it (the error changed in a way the motion
      cannot explain, e.g. the segmentation switched objects) -> target_lost; None disables.
      ``divergence_factor`` 3.0: ``|e|`` above that many times the best since (re)probing (and
      above tolerance) is divergence. ``stall_steps`` 30 / ``stall_improvement`` 0.01: no 1 %
      improvement in that many servo steps is a stall. ``max_steps`` 300 calls in total.
    Recovery
      ``recover_lost`` True: when the target leaves the view while servoing (a Broyden J that
      is wrong near the image border or a joint limit walks it out), step back towards the
      last pose that saw it with the best error, allowing ``recovery_frames`` 15 more missing
      frames, and re-probe J there once it is seen again (if re-probes are left).
      ``max_recoveries`` 2 such returns per run.
    """

    gain: float = 0.5
    adaptive_gain: AdaptiveGain | None = None
    damping: float = 1e-3
    max_step: float = 0.1
    q_min: tuple[float, ...] | None = None
    q_max: tuple[float, ...] | None = None
    probe_angle: float = math.radians(5.0)
    probe_return: bool = True
    broyden_lambda: float = 0.05
    broyden_eps: float = 1e-9
    broyden_lambda_max: float = 1.0
    broyden_full_step: float = 0.05
    min_dq_update: float = 1e-3
    min_de_update: float = 0.5
    max_condition: float = 1e3
    on_ill_conditioned: Literal["reprobe", "restore"] = "reprobe"
    max_reprobes: int = 2
    tolerance: float = 2.0
    converge_steps: int = 3
    max_missing: int = 5
    jump_threshold: float | None = 100.0
    divergence_factor: float = 3.0
    stall_steps: int = 30
    stall_improvement: float = 0.01
    max_steps: int = 300
    recover_lost: bool = True
    max_recoveries: int = 2
    recovery_frames: int = 15

    def __post_init__(self) -> None:
        positive = {
            "gain": self.gain,
            "max_step": self.max_step,
            "probe_angle": self.probe_angle,
            "tolerance": self.tolerance,
            "max_condition": self.max_condition,
        }
        for name, value in positive.items():
            if not (value > 0.0 and math.isfinite(value)):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not 0.0 < self.broyden_lambda <= 1.0:
            raise ValueError(f"broyden_lambda must be in (0, 1], got {self.broyden_lambda}")
        if not self.broyden_lambda <= self.broyden_lambda_max <= 1.0:
            raise ValueError(
                f"broyden_lambda_max must be in [broyden_lambda, 1], got {self.broyden_lambda_max}"
            )
        if not (self.broyden_full_step > 0.0 and math.isfinite(self.broyden_full_step)):
            raise ValueError(f"broyden_full_step must be > 0, got {self.broyden_full_step}")
        if self.damping < 0.0 or self.broyden_eps < 0.0:
            raise ValueError("damping and broyden_eps must be >= 0")
        if self.min_dq_update < 0.0 or self.min_de_update < 0.0:
            raise ValueError("min_dq_update and min_de_update must be >= 0")
        if self.on_ill_conditioned not in ("reprobe", "restore"):
            raise ValueError(
                "on_ill_conditioned must be 'reprobe' or 'restore', "
                f"got {self.on_ill_conditioned!r}"
            )
        for name in ("converge_steps", "max_missing", "stall_steps", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.max_recoveries < 0 or self.recovery_frames < 0:
            raise ValueError(
                f"max_recoveries and recovery_frames must be >= 0, got {self.max_recoveries} "
                f"and {self.recovery_frames}"
            )
        if self.max_reprobes < 0:
            raise ValueError(f"max_reprobes must be >= 0, got {self.max_reprobes}")
        if self.jump_threshold is not None and not self.jump_threshold > 0.0:
            raise ValueError(f"jump_threshold must be > 0 or None, got {self.jump_threshold}")
        if self.divergence_factor <= 1.0:
            raise ValueError(f"divergence_factor must be > 1, got {self.divergence_factor}")
        if not 0.0 <= self.stall_improvement < 1.0:
            raise ValueError(f"stall_improvement must be in [0, 1), got {self.stall_improvement}")
        if self.q_min is not None and self.q_max is not None:
            if len(self.q_min) != len(self.q_max):
                raise ValueError(
                    f"q_min has {len(self.q_min)} joints but q_max has {len(self.q_max)}"
                )
            if any(lo >= hi for lo, hi in zip(self.q_min, self.q_max, strict=True)):
                raise ValueError(f"need q_min < q_max per joint, got {self.q_min}, {self.q_max}")
