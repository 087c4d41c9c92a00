"""Uncalibrated image-based visual servoing (UIBVS, paper §III-D) as a step-based state machine.

Each call to :meth:`UIBVSController.step` takes the latest error (``None`` = target not found)
and measured joint angles and returns the next absolute joint target. The plant moves between
calls, so every phase that needs a measurement (each exploratory probe, each servo step) is a
state that lasts one or more steps. No clocks, threads or I/O.

States: ``probing`` (estimating J by moving one joint at a time and back) -> ``servoing``
(``dq = -k J^+ e`` with a Broyden update per step) -> ``converged``; or ``target_lost`` (too
many missing frames, or the error jumped in a way J cannot explain) or ``failed`` (step budget,
divergence, no progress, or a J that stays ill-conditioned). Terminal states hold position
until :meth:`reset`.

Probing gives J exact up to curvature and noise, so servoing starts at analytic-Jacobian speed;
the paper's small ``lam = 0.05`` then only slowly tracks how J changes along the path, and the
guards below (re-probe on ill-conditioning, divergence or a stall) cover the cases where that
is too slow.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum
from typing import Literal

import numpy as np

from services.servo.broyden import broyden_update, condition_number, jacobian_from_probes

__all__ = [
    "AdaptiveGain",
    "Command",
    "ControllerConfig",
    "ControllerState",
    "Diagnostics",
    "UIBVSController",
    "dls_solve",
]


class ControllerState(Enum):
    PROBING = "probing"
    SERVOING = "servoing"
    CONVERGED = "converged"
    TARGET_LOST = "target_lost"
    FAILED = "failed"

    @property
    def terminal(self) -> bool:
        return self in (
            ControllerState.CONVERGED,
            ControllerState.TARGET_LOST,
            ControllerState.FAILED,
        )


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
      ``broyden_lambda`` 0.05 (paper), ``broyden_eps`` 1e-9.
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
    broyden_lambda: float = 0.05
    broyden_eps: float = 1e-9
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


@dataclass(frozen=True)
class Diagnostics:
    """Per-step numbers for logs and dashboards; ``None`` where not defined this step."""

    step: int
    servo_steps: int
    error_norm: float | None
    cond: float | None
    gain: float | None
    updated: bool
    reprobes: int
    missing: int


@dataclass(frozen=True)
class Command:
    """The next absolute joint target ``q_cmd`` (``dq = q_cmd - q``), the state and why."""

    q_cmd: np.ndarray
    dq: np.ndarray
    state: ControllerState
    reason: str
    diagnostics: Diagnostics

    @property
    def done(self) -> bool:
        return self.state.terminal


def dls_solve(J: np.ndarray, e: np.ndarray, damping: float) -> np.ndarray:
    """Damped least squares ``argmin |J x - e|^2 + mu^2 |x|^2`` with ``mu = damping * sigma_max``.

    Equals the pseudo-inverse solution ``J^+ e`` when ``damping = 0``; with damping a singular
    value ``s`` is inverted as ``s / (s^2 + mu^2)``, bounded by ``1 / (2 mu)``.
    """
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    if s.size == 0 or s[0] == 0.0:
        return np.zeros(J.shape[1])
    mu2 = (damping * s[0]) ** 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(s > 0.0, s / (s * s + mu2), 0.0) if mu2 > 0 else np.where(s > 0, 1 / s, 0)
    return Vt.T @ (inv * (U.T @ e))


@dataclass
class _Probe:
    base_cmd: np.ndarray
    base_q: np.ndarray
    base_e: np.ndarray
    first_e: np.ndarray
    joint: int = 0
    commanded: list[float] = field(default_factory=list)
    dqs: list[np.ndarray] = field(default_factory=list)
    des: list[np.ndarray] = field(default_factory=list)


class _ServoCore:
    """What both controllers share: input checks, missing frames, the guarded step law."""

    def __init__(self, config: ControllerConfig | None) -> None:
        self.config = config if config is not None else ControllerConfig()
        self._initial_state = ControllerState.SERVOING
        self._reset_core()

    # ------------------------------------------------------------------ bookkeeping

    def _reset_core(self) -> None:
        self._state = self._initial_state
        self._reason = "waiting for the first measurement"
        self._steps = 0
        self._servo_steps = 0
        self._missing = 0
        self._reprobes = 0
        self._n: int | None = None
        self._m: int | None = None
        self._last_cmd: np.ndarray | None = None
        self._last_cond: float | None = None
        self._q_good: np.ndarray | None = None  # a pose that saw the target (the best error)
        self._recovering = False
        self._reacquired = False
        self._recoveries = 0
        self._restart_servo()

    def _restart_servo(self) -> None:
        """Forget the servo history; used when servoing (re)starts from a fresh J."""
        self._e_prev: np.ndarray | None = None
        self._q_prev: np.ndarray | None = None
        self._within = 0
        self._best = math.inf
        self._stall_ref = math.inf
        self._stall_count = 0

    @property
    def state(self) -> ControllerState:
        return self._state

    @property
    def reason(self) -> str:
        return self._reason

    @property
    def steps(self) -> int:
        """Calls to :meth:`step` since the last reset."""
        return self._steps

    def _check(
        self, error: np.ndarray | None, q: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray]:
        qa = np.asarray(q, dtype=float)
        if qa.ndim != 1 or qa.size == 0:
            raise ValueError(
                f"q must be a non-empty 1-D array of joint angles, got shape {qa.shape}"
            )
        if not np.all(np.isfinite(qa)):
            raise ValueError(f"q has non-finite values: {qa}")
        if self._n is None:
            cfg = self.config
            for name, lim in (("q_min", cfg.q_min), ("q_max", cfg.q_max)):
                if lim is not None and len(lim) != qa.size:
                    raise ValueError(f"{name} has {len(lim)} joints but q has {qa.size}")
            self._n = qa.size
        elif qa.size != self._n:
            raise ValueError(f"q has {qa.size} joints but the controller started with {self._n}")
        if error is None:
            return None, qa.copy()
        ea = np.asarray(error, dtype=float)
        if ea.ndim != 1 or ea.size == 0:
            raise ValueError(f"error must be a non-empty 1-D array or None, got shape {ea.shape}")
        if not np.all(np.isfinite(ea)):
            raise ValueError(f"error has non-finite values {ea}; pass None when the target is lost")
        if self._m is None:
            self._m = ea.size
        elif ea.size != self._m:
            raise ValueError(
                f"error has {ea.size} components but the controller started with {self._m}; "
                "call reset() when the task changes"
            )
        return ea.copy(), qa.copy()

    def _limits(self) -> tuple[np.ndarray, np.ndarray]:
        n = self._n or 0
        lo = (
            np.full(n, -np.inf)
            if self.config.q_min is None
            else np.asarray(self.config.q_min, float)
        )
        hi = (
            np.full(n, np.inf)
            if self.config.q_max is None
            else np.asarray(self.config.q_max, float)
        )
        return lo, hi

    def _command(
        self,
        q_cmd: np.ndarray,
        q: np.ndarray,
        *,
        error_norm: float | None = None,
        gain: float | None = None,
        updated: bool = False,
    ) -> Command:
        self._last_cmd = q_cmd.copy()
        diag = Diagnostics(
            step=self._steps,
            servo_steps=self._servo_steps,
            error_norm=error_norm,
            cond=self._last_cond,
            gain=gain,
            updated=updated,
            reprobes=self._reprobes,
            missing=self._missing,
        )
        return Command(q_cmd.copy(), q_cmd - q, self._state, self._reason, diag)

    def _finish(
        self, state: ControllerState, reason: str, q: np.ndarray, e_norm: float | None
    ) -> Command:
        self._state = state
        self._reason = reason
        return self._command(q, q, error_norm=e_norm)

    def _pre_step(
        self, error: np.ndarray | None, q: np.ndarray
    ) -> tuple[np.ndarray | None, np.ndarray, Command | None]:
        """Common head of ``step``: returns a command when the step is decided here."""
        e, qa = self._check(error, q)
        self._steps += 1
        e_norm = None if e is None else float(np.linalg.norm(e))
        if self._state.terminal:
            return e, qa, self._command(qa, qa, error_norm=e_norm)
        if e is None:
            self._missing += 1
            self._within = 0
            recovering = self._recovering or self._start_recovery()
            limit = self.config.max_missing + (self.config.recovery_frames if recovering else 0)
            if self._missing >= limit:
                after = " (after stepping back towards the last pose that saw it)"
                return (
                    e,
                    qa,
                    self._finish(
                        ControllerState.TARGET_LOST,
                        f"target not found in {self._missing} consecutive frames"
                        + (after if recovering else ""),
                        qa,
                        None,
                    ),
                )
            if recovering:
                assert self._q_good is not None
                self._reason = (
                    f"target left the view ({self._missing} frames); returning to the last "
                    f"pose that saw it (recovery {self._recoveries}/{self.config.max_recoveries})"
                )
                return e, qa, self._command(self._toward(self._q_good, qa), qa)
            # keep a probe motion going (it is small and known); stop a servo motion
            hold = self._last_cmd if self._state is ControllerState.PROBING else None
            hold = qa if hold is None else hold
            self._reason = f"target missing ({self._missing}/{self.config.max_missing}); holding"
            return e, qa, self._command(hold, qa)
        self._missing = 0
        if self._recovering:
            self._recovering, self._reacquired = False, True
        if self._steps > self.config.max_steps:
            return (
                e,
                qa,
                self._finish(
                    ControllerState.FAILED,
                    f"no convergence within {self.config.max_steps} steps (|e| = {e_norm:.3g})",
                    qa,
                    e_norm,
                ),
            )
        return e, qa, None

    def _start_recovery(self) -> bool:
        """Begin a return to the last good pose if the target was lost while servoing."""
        cfg = self.config
        if not (
            cfg.recover_lost
            and self._state is ControllerState.SERVOING
            and self._q_good is not None
            and self._recoveries < cfg.max_recoveries
        ):
            return False
        self._recoveries += 1
        self._recovering = True
        return True

    def _toward(self, goal: np.ndarray, q: np.ndarray) -> np.ndarray:
        """One step of at most ``max_step`` per joint from ``q`` towards ``goal``."""
        step = goal - q
        peak = float(np.max(np.abs(step))) if step.size else 0.0
        if peak > self.config.max_step:
            step = step * (self.config.max_step / peak)
        lo, hi = self._limits()
        return np.clip(q + step, lo, hi)

    def _take_reacquired(self) -> bool:
        """True once after the target came back from a recovery."""
        was, self._reacquired = self._reacquired, False
        if was:
            self._restart_servo()  # the history spans the loss; its secants mean nothing
        return was

    def _jump(self, J_prev: np.ndarray, e: np.ndarray, q: np.ndarray) -> Command | None:
        """target_lost when the error change is far from what the last motion predicts."""
        thr = self.config.jump_threshold
        if thr is None or self._e_prev is None or self._q_prev is None:
            return None
        resid = float(np.linalg.norm((e - self._e_prev) - J_prev @ (q - self._q_prev)))
        if resid > thr:
            return self._finish(
                ControllerState.TARGET_LOST,
                f"error jumped: |de - J dq| = {resid:.3g} > {thr:g} "
                "(target switched or mis-segmented?)",
                q,
                float(np.linalg.norm(e)),
            )
        return None

    def _trouble(self, why: str, e: np.ndarray, q: np.ndarray) -> Command:
        """J-quality trouble (divergence, stall, ill-conditioning); the analytic law just fails."""
        return self._finish(ControllerState.FAILED, why, q, float(np.linalg.norm(e)))

    # ------------------------------------------------------------------ the step law

    def _gain(self, e_norm: float) -> float:
        ag = self.config.adaptive_gain
        return self.config.gain if ag is None else ag(e_norm)

    def _solve_step(self, J: np.ndarray, e: np.ndarray, q: np.ndarray, gain: float) -> np.ndarray:
        """``-gain J^+ e`` with joints pinned at a limit (and pushing out) removed, then clamped."""
        cfg = self.config
        lo, hi = self._limits()
        free = np.ones(q.size, dtype=bool)
        dq = np.zeros(q.size)
        for _ in range(q.size):
            Jf = J * free[None, :]
            dq = -gain * dls_solve(Jf, e, cfg.damping)
            dq[~free] = 0.0
            pinned = free & (((q >= hi - 1e-12) & (dq > 0)) | ((q <= lo + 1e-12) & (dq < 0)))
            if not pinned.any():
                break
            free &= ~pinned
        peak = float(np.max(np.abs(dq))) if dq.size else 0.0
        if peak > cfg.max_step:
            dq *= cfg.max_step / peak
        return np.clip(q + dq, lo, hi)

    def _servo_command(
        self, J: np.ndarray, e: np.ndarray, q: np.ndarray, updated: bool, note: str = ""
    ) -> Command:
        cfg = self.config
        e_norm = float(np.linalg.norm(e))
        self._servo_steps += 1
        self._within = self._within + 1 if e_norm <= cfg.tolerance else 0
        if self._within >= cfg.converge_steps:
            return self._finish(
                ControllerState.CONVERGED,
                f"|e| = {e_norm:.3g} <= {cfg.tolerance:g} for {self._within} consecutive steps",
                q,
                e_norm,
            )
        if e_norm > cfg.tolerance and e_norm > cfg.divergence_factor * max(
            self._best, cfg.tolerance
        ):
            return self._trouble(
                f"diverging: |e| = {e_norm:.3g} > {cfg.divergence_factor:g} x "
                f"best {self._best:.3g}",
                e,
                q,
            )
        if e_norm <= self._best:
            self._q_good = q.copy()
        self._best = min(self._best, e_norm)
        if e_norm < (1.0 - cfg.stall_improvement) * self._stall_ref or e_norm <= cfg.tolerance:
            self._stall_ref = e_norm
            self._stall_count = 0
        else:
            self._stall_count += 1
            if self._stall_count >= cfg.stall_steps:
                lo, hi = self._limits()
                at_limit = np.nonzero((q <= lo + 1e-9) | (q >= hi - 1e-9))[0].tolist()
                hint = f"; joints at a limit: {at_limit}" if at_limit else " (local minimum?)"
                return self._trouble(
                    f"no progress: |e| = {e_norm:.3g} has not improved by "
                    f"{100 * cfg.stall_improvement:g}% in {cfg.stall_steps} steps{hint}",
                    e,
                    q,
                )
        gain = self._gain(e_norm)
        q_cmd = self._solve_step(J, e, q, gain)
        self._e_prev, self._q_prev = e, q
        self._state = ControllerState.SERVOING
        self._reason = "servoing" + (f"; {note}" if note else "")
        return self._command(q_cmd, q, error_norm=e_norm, gain=gain, updated=updated)


class UIBVSController(_ServoCore):
    """Broyden UIBVS: probe J, then servo with ``dq = -k J^+ e`` and a rank-one update per step.

    ``initial_jacobian`` (errors x joints) skips the first probing, e.g. a J kept from the last
    run; if it is ill-conditioned the controller probes instead.
    """

    def __init__(
        self, config: ControllerConfig | None = None, *, initial_jacobian: np.ndarray | None = None
    ) -> None:
        self._initial_jacobian = (
            None if initial_jacobian is None else np.array(initial_jacobian, dtype=float)
        )
        if self._initial_jacobian is not None and self._initial_jacobian.ndim != 2:
            raise ValueError(f"initial_jacobian must be 2-D, got {self._initial_jacobian.shape}")
        super().__init__(config)
        self.reset()

    def reset(self, *, keep_jacobian: bool = False) -> None:
        """Start over; ``keep_jacobian`` reuses the current J instead of probing again."""
        J = getattr(self, "_J", None) if keep_jacobian else self._initial_jacobian
        self._initial_state = ControllerState.PROBING if J is None else ControllerState.SERVOING
        self._reset_core()
        self._J: np.ndarray | None = None if J is None else J.copy()
        self._check_initial = J is not None
        self._probe: _Probe | None = None

    @property
    def jacobian(self) -> np.ndarray | None:
        """The current estimate (a copy), None before the first probing finishes."""
        return None if self._J is None else self._J.copy()

    def step(self, error: np.ndarray | None, q: np.ndarray) -> Command:
        """Advance one control period: ``error`` now (None if not found) and measured ``q``."""
        e, qa, decided = self._pre_step(error, q)
        if decided is not None:
            return decided
        assert e is not None
        if self._state is ControllerState.PROBING:
            return self._probe_step(e, qa)
        return self._servo_step(e, qa)

    # ------------------------------------------------------------------ probing

    def _start_probing(self, e: np.ndarray, q: np.ndarray, reason: str) -> Command:
        self._state = ControllerState.PROBING
        self._restart_servo()
        self._probe = _Probe(base_cmd=q.copy(), base_q=q.copy(), base_e=e.copy(), first_e=e.copy())
        return self._probe_command(q, reason)

    def _probe_command(self, q: np.ndarray, reason: str) -> Command:
        p = self._probe
        assert p is not None
        j = p.joint
        lo, hi = self._limits()
        delta = self.config.probe_angle
        room_up, room_down = hi[j] - p.base_cmd[j], p.base_cmd[j] - lo[j]
        if room_up >= delta:
            signed = delta
        elif room_down >= delta:
            signed = -delta
        else:  # less than a probe angle of room either way: use the larger side
            signed = float(room_up) if room_up >= room_down else -float(room_down)
        if abs(signed) < 1e-9:
            return self._finish(
                ControllerState.FAILED, f"joint {j} has no room within its limits to probe", q, None
            )
        target = p.base_cmd.copy()
        target[j] += signed
        p.commanded.append(signed)
        self._reason = (
            f"{reason}; probing joint {j + 1}/{q.size} by {math.degrees(signed):+.2f} deg"
        )
        return self._command(np.clip(target, lo, hi), q, error_norm=float(np.linalg.norm(p.base_e)))

    def _probe_step(self, e: np.ndarray, q: np.ndarray) -> Command:
        p = self._probe
        if p is None:
            return self._start_probing(e, q, "initial probing")
        e_norm = float(np.linalg.norm(e))
        if len(p.dqs) == p.joint:  # this measurement is at the probe position
            p.dqs.append(q - p.base_q)
            p.des.append(e - p.base_e)
            self._reason = f"probing joint {p.joint + 1}/{q.size}: moving back"
            return self._command(p.base_cmd.copy(), q, error_norm=e_norm)
        # this measurement is back at the base: it is the baseline for the next probe
        thr = self.config.jump_threshold
        drift = float(np.linalg.norm(e - p.first_e))
        if thr is not None and drift > thr:
            return self._finish(
                ControllerState.TARGET_LOST,
                f"error changed by {drift:.3g} > {thr:g} between returns to the probe base "
                "(target moved or mis-segmented)",
                q,
                e_norm,
            )
        p.base_q, p.base_e = q.copy(), e.copy()
        p.joint += 1
        if p.joint < q.size:
            return self._probe_command(q, "probing")
        return self._finish_probing(e, q)

    def _finish_probing(self, e: np.ndarray, q: np.ndarray) -> Command:
        p = self._probe
        assert p is not None
        D = np.column_stack(p.dqs)
        for j, commanded in enumerate(p.commanded):
            if abs(D[j, j]) < 0.2 * abs(commanded):
                return self._finish(
                    ControllerState.FAILED,
                    f"joint {j} did not move during probing (commanded {commanded:+.4f} rad, "
                    f"measured {D[j, j]:+.4f} rad): is the arm enabled and tracking commands?",
                    q,
                    float(np.linalg.norm(e)),
                )
        J = jacobian_from_probes(D, np.column_stack(p.des))
        self._probe = None
        self._J = J
        self._last_cond = condition_number(J)
        if self._last_cond > self.config.max_condition:
            return self._trouble(
                f"probed J is ill-conditioned (cond {self._last_cond:.3g} > "
                f"{self.config.max_condition:g}): the constraints are not independently "
                "controllable from this pose",
                e,
                q,
            )
        self._restart_servo()
        return self._servo_command(J, e, q, updated=False, note="J probed")

    # ------------------------------------------------------------------ servoing

    def _trouble(self, why: str, e: np.ndarray, q: np.ndarray) -> Command:
        if self._reprobes < self.config.max_reprobes:
            self._reprobes += 1
            return self._start_probing(
                e, q, f"re-probing ({self._reprobes}/{self.config.max_reprobes}): {why}"
            )
        suffix = f" (after {self._reprobes} re-probes)" if self._reprobes else ""
        return self._finish(ControllerState.FAILED, why + suffix, q, float(np.linalg.norm(e)))

    def _servo_step(self, e: np.ndarray, q: np.ndarray) -> Command:
        cfg = self.config
        J = self._J
        assert J is not None
        if self._m is not None and J.shape != (self._m, q.size):
            raise ValueError(
                f"the Jacobian is {J.shape} but the task has {self._m} errors and {q.size} joints"
            )
        if self._check_initial:
            self._check_initial = False
            self._last_cond = condition_number(J)
            if self._last_cond > cfg.max_condition:
                return self._start_probing(
                    e, q, f"initial J ill-conditioned (cond {self._last_cond:.3g}); probing"
                )
        if self._take_reacquired() and self._reprobes < cfg.max_reprobes:
            return self._trouble("the target left the view; J re-probed where it is seen", e, q)
        jumped = self._jump(J, e, q)
        if jumped is not None:
            return jumped
        updated, note = False, ""
        if self._e_prev is not None and self._q_prev is not None:
            dq, de = q - self._q_prev, e - self._e_prev
            if np.linalg.norm(dq) >= cfg.min_dq_update and np.linalg.norm(de) >= cfg.min_de_update:
                J_new = broyden_update(J, dq, de, cfg.broyden_lambda, cfg.broyden_eps)
                c = condition_number(J_new)
                if c <= cfg.max_condition:
                    self._J, J, updated = J_new, J_new, True
                    self._last_cond = c
                elif cfg.on_ill_conditioned == "reprobe" and self._reprobes < cfg.max_reprobes:
                    return self._trouble(
                        f"Broyden update made J ill-conditioned (cond {c:.3g} > "
                        f"{cfg.max_condition:g})",
                        e,
                        q,
                    )
                else:
                    note = f"rejected a Broyden update (cond {c:.3g}); kept the last good J"
        return self._servo_command(J, e, q, updated, note)
