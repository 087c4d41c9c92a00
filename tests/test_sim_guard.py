"""D2: the sim's command guard refuses what the arm cannot do, with a reason."""

from __future__ import annotations

import numpy as np
import pytest

from services.bus.messages import JointCommand
from services.sim.guard import check_command

LO, HI = np.array([-1.0, -2.0, -3.0]), np.array([1.0, 2.0, 3.0])


def cmd(q: object, **kw: object) -> JointCommand:
    return JointCommand(robot="r", frame_id=0, q_target=q, **kw)  # type: ignore[arg-type]


def bare(q: np.ndarray, **kw: object) -> JointCommand:
    """A command built around the contract's own checks, as an in-process caller could."""
    c = cmd(np.zeros(3), **kw)
    object.__setattr__(c, "q_target", q)
    return c


def test_valid_commands_pass() -> None:
    assert check_command(cmd([0.5, -1.9, 2.999]), LO, HI) is None
    assert check_command(cmd(HI + 1e-9), LO, HI) is None  # float rounding at a limit
    assert check_command(cmd(np.zeros(0)), LO, HI) is None  # gripper-only / empty
    assert check_command(cmd(np.zeros(0), gripper="close", hold=True), LO, HI) is None
    assert check_command(cmd([9.0, 9.0, 9.0], hold=True), LO, HI) is None  # q ignored on hold


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_targets_refused(bad: float) -> None:
    why = check_command(bare(np.array([0.0, bad, 0.0])), LO, HI)
    assert why is not None and "non-finite" in why and "[1]" in why


def test_out_of_limits_refused_naming_the_joint() -> None:
    why = check_command(cmd([0.0, 2.5, -3.5]), LO, HI)
    assert why is not None and "q1=2.5" in why and "q2=-3.5" in why and "q0" not in why


def test_wrong_length_and_dtype_refused() -> None:
    assert "2 joint values" in (check_command(cmd([0.0, 0.0]), LO, HI) or "")
    assert "dtype" in (check_command(bare(np.array(["a", "b", "c"])), LO, HI) or "")


def test_unknown_gripper_action_refused() -> None:
    c = cmd(np.zeros(0))
    object.__setattr__(c, "gripper", "explode")
    assert "explode" in (check_command(c, LO, HI) or "")
