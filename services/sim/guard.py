"""What the simulated arm refuses to do: a pure check of each joint command before it is applied.

A command the plant cannot carry out (a non-finite or out-of-limits joint target, the wrong
number of joints, an unknown gripper action) is refused with a reason instead of being applied:
a NaN target would poison the physics state, and an exception on the command path would stop
every robot the sim serves. The bus contract already refuses non-finite joint arrays on decode;
this guard holds for in-process callers too and adds what only the arm knows (its joint count
and limits).

Pure: numpy only; no I/O.
"""

from __future__ import annotations

from typing import Final

import numpy as np
from numpy.typing import ArrayLike

from services.bus.messages import GRIPPER_ACTIONS, JointCommand

__all__ = ["LIMIT_TOLERANCE", "check_command"]

LIMIT_TOLERANCE: Final = 1e-6
"""Radians a target may lie outside a joint limit (the servo clamps to the same limits; this
only absorbs float rounding on the way)."""


def check_command(
    cmd: JointCommand, lower: ArrayLike, upper: ArrayLike, tol: float = LIMIT_TOLERANCE
) -> str | None:
    """None when the arm with joint limits ``lower``..``upper`` can carry ``cmd`` out, else why
    not (one line, for the log)."""
    lo = np.asarray(lower, dtype=np.float64).reshape(-1)
    hi = np.asarray(upper, dtype=np.float64).reshape(-1)
    if cmd.gripper not in GRIPPER_ACTIONS:
        return f"refused gripper action {cmd.gripper!r} (known: {', '.join(GRIPPER_ACTIONS)})"
    if cmd.gripper != "none" or cmd.hold:
        return None  # the joint target is ignored for gripper actions and holds
    q = np.asarray(cmd.q_target)
    if q.size == 0:
        return None
    if q.dtype.kind not in "iuf":
        return f"refused a joint target of dtype {q.dtype} (numbers expected)"
    if q.shape != lo.shape:
        return f"refused a command with {q.size} joint values (this arm has {lo.size})"
    q = q.astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(q))
    if bad.size:
        return f"refused a non-finite joint target (joints {bad.tolist()}: {q[bad].tolist()})"
    out = np.flatnonzero((q < lo - tol) | (q > hi + tol))
    if out.size:
        parts = [f"q{i}={q[i]:.4g} not in [{lo[i]:.4g}, {hi[i]:.4g}]" for i in out]
        return f"refused a joint target outside the joint limits ({'; '.join(parts)})"
    return None
