"""What every servo controller shares: its states, its output, and the guarded step law.

:class:`_ServoCore` checks inputs, counts missing frames, steps back towards the last pose that
saw the target, detects jumps, divergence and stalls, and turns a Jacobian into a clamped joint
step (damped least squares with joints pinned at a limit removed). It is apart from
:mod:`services.servo.controller` because the analytic reference (:mod:`services.servo.analytic`)
runs the very same law with a known J; only the Broyden controller probes and updates J.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from services.servo.config import ControllerConfig

__all__ = ["Command", "ControllerState", "Diagnostics", "dls_solve"]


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
