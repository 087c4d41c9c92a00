"""Servoing with a known Jacobian: the same guarded step law as the Broyden controller without
probing or updates. It is the yardstick for how fast UIBVS could converge, and the controller to
use when kinematics and camera are calibrated (e.g. in simulation).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from services.servo.broyden import condition_number
from services.servo.controller import Command, ControllerConfig, ControllerState, _ServoCore

__all__ = ["AnalyticController"]


class AnalyticController(_ServoCore):
    """``dq = -k J(q)^+ e`` with ``J = jacobian(q)`` (errors x joints) evaluated every step.

    Shares :class:`ControllerConfig` and :class:`Command` with the UIBVS controller; the
    probing and Broyden fields are unused. It never probes, so troubles that would make UIBVS
    re-probe (divergence, stall) fail directly; an ill-conditioned J is reported in
    ``diagnostics.cond`` and handled by the damped solve.
    """

    def __init__(
        self,
        jacobian: Callable[[np.ndarray], np.ndarray],
        config: ControllerConfig | None = None,
    ) -> None:
        if not callable(jacobian):
            raise TypeError("jacobian must be a callable q -> J (errors x joints)")
        self._jacobian_fn = jacobian
        self._J_prev: np.ndarray | None = None
        super().__init__(config)

    def reset(self) -> None:
        """Start over (the Jacobian function is kept)."""
        self._reset_core()
        self._J_prev = None

    def step(self, error: np.ndarray | None, q: np.ndarray) -> Command:
        """Advance one control period: ``error`` now (None if not found) and measured ``q``."""
        e, qa, decided = self._pre_step(error, q)
        if decided is not None:
            return decided
        assert e is not None
        J = np.asarray(self._jacobian_fn(qa.copy()), dtype=float)
        if J.shape != (e.size, qa.size):
            raise ValueError(
                f"jacobian(q) returned shape {J.shape}, expected ({e.size}, {qa.size}) "
                "(errors x joints)"
            )
        if not np.all(np.isfinite(J)):
            raise ValueError("jacobian(q) returned non-finite values")
        self._take_reacquired()  # back from a recovery: only the servo history restarts
        if self._J_prev is not None:
            jumped = self._jump(self._J_prev, e, qa)
            if jumped is not None:
                return jumped
        self._last_cond = condition_number(J)
        self._J_prev = J
        cmd = self._servo_command(J, e, qa, updated=False)
        assert cmd.state is not ControllerState.PROBING
        return cmd
