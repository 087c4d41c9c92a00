"""Uncalibrated image-based visual servoing (UIBVS, paper §III-D) as a step-based state machine.

Each call to :meth:`UIBVSController.step` takes the latest error (``None`` = target not found)
and measured joint angles and returns the next absolute joint target. The plant moves between
calls, so every phase that needs a measurement (each exploratory probe, each servo step) is a
state that lasts one or more steps. No clocks, threads or I/O.

States: ``probing`` (estimating J by moving one joint at a time and back, or with
``probe_return=False`` as a staircase, each probe starting where the last ended) -> ``servoing``
(``dq = -k J^+ e`` with a Broyden update per step) -> ``converged``; or ``target_lost`` (too
many missing frames, or the error jumped in a way J cannot explain) or ``failed`` (step budget,
divergence, no progress, or a J that stays ill-conditioned). Terminal states hold position
until :meth:`reset`.

Probing gives J exact up to curvature and noise (a secant over 5 degrees), so servoing starts
near analytic-Jacobian speed. The update's step grows with the motion (``step_lambda``): a large
step's secant is taken nearly whole, which corrects the probed J along the path at once, while
small steps near the goal, where noise dominates, only nudge it by the paper's ``lam = 0.05``.
The guards below (re-probe on ill-conditioning, divergence or a stall) cover the cases where
that is not enough.

This module holds the UIBVS-specific part, probing and the Broyden update; the guarded step
law both controllers share is in :mod:`services.servo.core` and the parameters are in
:mod:`services.servo.config`. Their public names (and ``_ServoCore``, which
:mod:`services.servo.analytic` builds on) are re-exported here, so imports from
``services.servo.controller`` keep working.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from services.servo.broyden import (
    broyden_update,
    condition_number,
    jacobian_from_probes,
    step_lambda,
)
from services.servo.config import AdaptiveGain, ControllerConfig
from services.servo.core import Command, ControllerState, Diagnostics, _ServoCore, dls_solve

__all__ = [
    "AdaptiveGain",
    "Command",
    "ControllerConfig",
    "ControllerState",
    "Diagnostics",
    "UIBVSController",
    "dls_solve",
]


@dataclass
class _Probe:
    base_cmd: np.ndarray
    base_q: np.ndarray
    base_e: np.ndarray
    first_e: np.ndarray
    joint: int = 0
    target: np.ndarray | None = None
    reversed: set[int] = field(default_factory=set)
    commanded: list[float] = field(default_factory=list)
    dqs: list[np.ndarray] = field(default_factory=list)
    des: list[np.ndarray] = field(default_factory=list)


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
            if e is None and self._state is ControllerState.PROBING:
                return self._probe_other_way(qa) or decided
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
        p.target = np.clip(target, lo, hi)
        self._reason = (
            f"{reason}; probing joint {j + 1}/{q.size} by {math.degrees(signed):+.2f} deg"
        )
        return self._command(p.target.copy(), q, error_norm=float(np.linalg.norm(p.base_e)))

    def _probe_other_way(self, q: np.ndarray) -> Command | None:
        """A probe that took the target out of view is tried once the other way.

        The secant is still measured from the last pose that saw the target (the probe base),
        so nothing measured is lost; only the one step spent out of view. Out-and-back probing
        does so only where the probe's own measurement is missing (not on the way back): held
        at the probe's end, where the map had just gone, the task used to end "target lost"
        while the target sat in view at the base pose.
        """
        p = self._probe
        if p is None or p.target is None or p.joint in p.reversed:
            return None
        if self.config.probe_return and (
            len(p.dqs) != p.joint  # lost on the way back
            or np.linalg.norm(q - p.target) >= np.linalg.norm(q - p.base_q)  # not there yet
        ):
            return None
        j = p.joint
        lo, hi = self._limits()
        signed = -p.commanded[j]
        if not lo[j] <= p.base_cmd[j] + signed <= hi[j]:
            return None
        p.reversed.add(j)
        p.commanded[j] = signed
        p.target = p.base_cmd.copy()
        p.target[j] += signed
        self._reason = (
            f"the target left the view while probing joint {j + 1}/{q.size}: probing it by "
            f"{math.degrees(signed):+.2f} deg instead"
        )
        return self._command(p.target.copy(), q, error_norm=None)

    def _probe_step(self, e: np.ndarray, q: np.ndarray) -> Command:
        p = self._probe
        if p is None:
            return self._start_probing(e, q, "initial probing")
        e_norm = float(np.linalg.norm(e))
        if not self.config.probe_return:  # staircase: this probe's end is the next one's base
            assert p.target is not None
            p.dqs.append(q - p.base_q)
            p.des.append(e - p.base_e)
            p.base_cmd, p.base_q, p.base_e = p.target.copy(), q.copy(), e.copy()
            p.joint += 1
            if p.joint < q.size:
                return self._probe_command(q, "probing")
            return self._finish_probing(e, q)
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
            moved = float(np.linalg.norm(dq))
            if moved >= cfg.min_dq_update and np.linalg.norm(de) >= cfg.min_de_update:
                lam = step_lambda(
                    moved, cfg.broyden_lambda, cfg.broyden_lambda_max, cfg.broyden_full_step
                )
                J_new = broyden_update(J, dq, de, lam, cfg.broyden_eps)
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
