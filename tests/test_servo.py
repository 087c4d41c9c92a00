"""Broyden UIBVS and the analytic reference on synthetic plants (no simulator, no I/O)."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from services.servo import (
    AdaptiveGain,
    AnalyticController,
    Command,
    ControllerConfig,
    ControllerState,
    UIBVSController,
    broyden_update,
    condition_number,
    dls_solve,
    jacobian_from_probes,
    step_lambda,
)

Plant = Callable[[np.ndarray], np.ndarray | None]

S = ControllerState


def run(controller, plant: Plant, q0: np.ndarray, max_iter: int = 500) -> list[Command]:
    """Closed loop with a perfect position-controlled arm: q_next = q_cmd."""
    q = np.asarray(q0, dtype=float)
    history: list[Command] = []
    for _ in range(max_iter):
        cmd = controller.step(plant(q), q)
        history.append(cmd)
        if cmd.done:
            break
        q = cmd.q_cmd
    return history


def well_conditioned(seed: int, m: int = 3, n: int = 3, scale: float = 300.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    while True:
        A = rng.normal(0.0, scale, (m, n))
        if condition_number(A) < 20:
            return A


# ------------------------------------------------------------------- a mildly nonlinear plant

LINKS = np.array([1.0, 0.8, 0.5])
PX_PER_M = 200.0
PAR_SCALE = 80.0  # W/4 for a 320 px wide image


def arm_features(q: np.ndarray) -> np.ndarray:
    """Image position (u, v) of a 3-link planar arm's tip seen by a fixed camera, and its angle."""
    angles = np.cumsum(q)
    x = float(LINKS @ np.cos(angles))
    y = float(LINKS @ np.sin(angles))
    return np.array([160.0 + PX_PER_M * x, 120.0 - PX_PER_M * y, angles[-1]])


def arm_error(q: np.ndarray, q_star: np.ndarray) -> np.ndarray:
    f, g = arm_features(q), arm_features(q_star)
    return np.array([f[0] - g[0], f[1] - g[1], PAR_SCALE * math.sin(f[2] - g[2])])


def arm_jacobian(q: np.ndarray, q_star: np.ndarray) -> np.ndarray:
    angles = np.cumsum(q)
    J = np.zeros((3, 3))
    for j in range(3):
        J[0, j] = -PX_PER_M * float(LINKS[j:] @ np.sin(angles[j:]))
        J[1, j] = -PX_PER_M * float(LINKS[j:] @ np.cos(angles[j:]))
    J[2, :] = PAR_SCALE * math.cos(angles[-1] - float(np.sum(q_star)))
    return J


Q0 = np.array([0.3, 0.9, -0.6])
Q_STAR = np.array([0.7, 0.4, -0.2])


# --------------------------------------------------------------------------- Broyden update


def test_broyden_update_is_pure_and_satisfies_the_secant_condition() -> None:
    rng = np.random.default_rng(1)
    J = rng.normal(size=(3, 4))
    before = J.copy()
    dq, de = rng.normal(size=4), rng.normal(size=3)
    J1 = broyden_update(J, dq, de, lam=1.0, eps=0.0)
    np.testing.assert_array_equal(J, before)
    np.testing.assert_allclose(J1 @ dq, de, atol=1e-12)
    # only the dq direction changes
    v = np.linalg.svd(dq[None, :])[2][1:]  # basis of dq's orthogonal complement
    np.testing.assert_allclose(J1 @ v.T, J @ v.T, atol=1e-12)


def test_broyden_update_rejects_bad_shapes_and_lambda() -> None:
    with pytest.raises(ValueError, match="joints"):
        broyden_update(np.zeros((2, 3)), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="lam"):
        broyden_update(np.zeros((2, 2)), np.ones(2), np.ones(2), lam=0.0)


def test_step_lambda_grows_with_the_motion_from_the_papers_to_the_full_step() -> None:
    assert step_lambda(0.0, 0.05, 1.0, 0.05) == pytest.approx(0.05)
    assert step_lambda(0.025, 0.05, 1.0, 0.05) == pytest.approx(0.525)
    assert step_lambda(0.05, 0.05, 1.0, 0.05) == pytest.approx(1.0)
    assert step_lambda(3.0, 0.05, 1.0, 0.05) == pytest.approx(1.0)
    assert step_lambda(3.0, 0.05, 0.05, 0.05) == pytest.approx(0.05)  # the paper's fixed step
    with pytest.raises(ValueError, match="lam_max"):
        step_lambda(0.1, 0.5, 0.2, 0.05)
    with pytest.raises(ValueError, match="full_step"):
        step_lambda(0.1, 0.05, 1.0, 0.0)
    with pytest.raises(ValueError, match="broyden_lambda_max"):
        ControllerConfig(broyden_lambda=0.5, broyden_lambda_max=0.2)


@pytest.mark.parametrize("lam_max", [0.05, 1.0])
def test_each_servo_step_updates_j_with_the_step_lambda_of_its_motion(lam_max: float) -> None:
    """A linear plant whose J was probed wrong by a known amount: the first servo step's
    update is exactly broyden_update with step_lambda(|dq|) (0.05 with the paper's setting)."""
    A = well_conditioned(7)
    cfg = ControllerConfig(broyden_lambda_max=lam_max, jump_threshold=None)
    wrong = A + np.array([[5.0, 0.0, 0.0], [0.0, -3.0, 0.0], [0.0, 0.0, 2.0]])
    ctrl = UIBVSController(cfg, initial_jacobian=wrong)
    q0 = np.zeros(3)
    plant = lambda q: A @ (q - 0.4)  # noqa: E731
    first = ctrl.step(plant(q0), q0)
    q1 = first.q_cmd
    second = ctrl.step(plant(q1), q1)
    assert second.diagnostics.updated
    dq = q1 - q0
    lam = step_lambda(float(np.linalg.norm(dq)), 0.05, lam_max, cfg.broyden_full_step)
    assert lam == pytest.approx(0.05 if lam_max == 0.05 else 1.0)  # |dq| is a full step here
    np.testing.assert_allclose(
        ctrl.jacobian, broyden_update(wrong, dq, plant(q1) - plant(q0), lam), atol=1e-9
    )


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(1, 4), n=st.integers(1, 4))
def test_repeated_broyden_updates_recover_a_linear_map(seed: int, m: int, n: int) -> None:
    rng = np.random.default_rng(seed)
    A = rng.normal(0.0, 100.0, (m, n))
    J_full = np.zeros((m, n))
    J_slow = np.zeros((m, n))
    for _ in range(60 * n):
        dq = rng.normal(0.0, 0.05, n)
        J_full = broyden_update(J_full, dq, A @ dq, lam=1.0)
    for _ in range(60):
        dq = rng.normal(0.0, 0.05, n)
        J_slow = broyden_update(J_slow, dq, A @ dq, lam=0.05)
    assert np.linalg.norm(J_full - A) < 1e-6 * np.linalg.norm(A)
    # the paper's lambda: the error shrinks, slowly
    err = np.linalg.norm(J_slow - A) / np.linalg.norm(A)
    assert err < 0.9
    assert err > 1e-3


def test_jacobian_from_probes_is_exact_with_drifting_joints() -> None:
    rng = np.random.default_rng(2)
    A = rng.normal(size=(2, 3))
    D = np.diag([0.08, -0.09, 0.07]) + rng.normal(0.0, 0.005, (3, 3))
    np.testing.assert_allclose(jacobian_from_probes(D, A @ D), A, atol=1e-12)
    with pytest.raises(ValueError, match="did not move"):
        jacobian_from_probes(np.diag([0.1, 0.0, 0.1]), np.zeros((2, 3)))


def test_dls_is_pseudo_inverse_without_damping_and_bounded_with_it() -> None:
    rng = np.random.default_rng(3)
    J = rng.normal(size=(2, 3))
    e = rng.normal(size=2)
    np.testing.assert_allclose(dls_solve(J, e, 0.0), np.linalg.pinv(J) @ e, atol=1e-12)
    singular = np.array([[1.0, 0.0], [0.0, 1e-9]])
    x = dls_solve(singular, np.array([0.0, 1.0]), 1e-2)
    assert np.all(np.isfinite(x)) and np.linalg.norm(x) < 1.0 / (2 * 1e-2) + 1e-9


def test_adaptive_gain_follows_visp() -> None:
    g = AdaptiveGain(at_zero=0.9, at_infinity=0.3, slope_at_zero=0.06)
    assert g(0.0) == pytest.approx(0.9)
    assert g(1e6) == pytest.approx(0.3)
    h = 1e-6
    assert (g(h) - g(0.0)) / h == pytest.approx(-0.06, rel=1e-4)
    with pytest.raises(ValueError):
        AdaptiveGain(at_zero=0.1, at_infinity=0.3)


# --------------------------------------------------------------------------- convergence


@pytest.mark.parametrize("probe_return", [False, True])
def test_linear_plant_probes_then_servos_then_converges(probe_return: bool) -> None:
    A = well_conditioned(0)
    q_star = np.array([0.3, -0.2, 0.5])
    ctrl = UIBVSController(ControllerConfig(probe_return=probe_return))
    hist = run(ctrl, lambda q: A @ (q - q_star), np.zeros(3))
    states = [c.state for c in hist]
    n_probe = 6 if probe_return else 3  # 3 joints x (out, back), or a staircase of 3
    assert states[:n_probe] == [S.PROBING] * n_probe
    assert states[-1] is S.CONVERGED
    assert set(states[n_probe:-1]) == {S.SERVOING}
    # probing a linear plant gives the exact Jacobian
    assert ctrl.jacobian is not None
    np.testing.assert_allclose(ctrl.jacobian, A, rtol=0.05)
    # the probe is 5 degrees, joint by joint; it moves back, or the next one starts from it
    d = math.radians(5)
    np.testing.assert_allclose(hist[0].q_cmd, [d, 0, 0])
    if probe_return:
        np.testing.assert_allclose(hist[1].q_cmd, [0, 0, 0])
    else:
        np.testing.assert_allclose(hist[1].q_cmd, [d, d, 0])
        np.testing.assert_allclose(hist[2].q_cmd, [d, d, d])
    assert np.linalg.norm(A @ (hist[-1].q_cmd - q_star)) <= ctrl.config.tolerance


def test_staircase_probing_is_exact_when_joints_lag_and_couple() -> None:
    """Each secant is measured between consecutive frames, so a joint that overshoots or
    drags another along still gives the exact J of a linear plant (the full D is solved)."""
    A = well_conditioned(3)
    ctrl = UIBVSController(ControllerConfig(probe_return=False))
    q = np.zeros(3)
    drag = np.array([[1.1, 0.0, 0.0], [0.2, 0.9, 0.0], [0.0, -0.1, 1.0]])
    cmd = ctrl.step(A @ q, q)
    for _ in range(3):
        q = q + drag @ (cmd.q_cmd - q)  # the plant reaches a coupled, imperfect pose
        cmd = ctrl.step(A @ q, q)
    assert cmd.state is S.SERVOING
    np.testing.assert_allclose(ctrl.jacobian, A, atol=1e-9)


def test_nonlinear_plant_converges_and_analytic_is_not_slower() -> None:
    plant = lambda q: arm_error(q, Q_STAR)  # noqa: E731
    broyden = run(UIBVSController(), plant, Q0)
    analytic = run(AnalyticController(lambda q: arm_jacobian(q, Q_STAR)), plant, Q0)
    assert broyden[-1].state is S.CONVERGED, broyden[-1].reason
    assert analytic[-1].state is S.CONVERGED, analytic[-1].reason
    assert len(analytic) <= len(broyden)
    assert analytic[-1].diagnostics.servo_steps <= broyden[-1].diagnostics.servo_steps + 2
    assert any(c.diagnostics.updated for c in broyden)  # Broyden did refine J on the way
    for hist in (broyden, analytic):
        assert np.linalg.norm(arm_error(hist[-1].q_cmd, Q_STAR)) <= 2.0


def test_converges_with_measurement_noise() -> None:
    rng = np.random.default_rng(4)
    plant = lambda q: arm_error(q, Q_STAR) + rng.normal(0.0, 0.3, 3)  # noqa: E731
    hist = run(UIBVSController(ControllerConfig(tolerance=3.0)), plant, Q0)
    assert hist[-1].state is S.CONVERGED, hist[-1].reason


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(1, 3))
@example(seed=182, m=1)  # the staircase's probes led away from the goal (a local run)
def test_converges_on_random_linear_plants(seed: int, m: int) -> None:
    rng = np.random.default_rng(seed)
    A = well_conditioned(seed, m=m, n=3)
    q_star = rng.uniform(-0.6, 0.6, 3)
    ctrl = UIBVSController()
    hist = run(ctrl, lambda q: A @ (q - q_star), np.zeros(3))
    assert hist[-1].state is S.CONVERGED, hist[-1].reason
    np.testing.assert_allclose(ctrl.jacobian, A, atol=1e-6)  # linear: probing is exact
    ref = run(AnalyticController(lambda q: A), lambda q: A @ (q - q_star), np.zeros(3))
    assert len(ref) <= len(hist) <= len(ref) + 6  # the same servo steps after 6 probing ones
    stair = run(UIBVSController(ControllerConfig(probe_return=False)),
                lambda q: A @ (q - q_star), np.zeros(3))  # fmt: skip
    assert stair[-1].state is S.CONVERGED, stair[-1].reason
    # the staircase's probes move the arm, towards the goal or away (then far more steps than
    # from the start: seed 182, m 1 took 12 against the analytic 6); after them its exact J
    # servos as the analytic controller does from where the probes left the arm (0 extra
    # steps over seeds 0-10000 step 7, m 1-3)
    after_probes = run(AnalyticController(lambda q: A), lambda q: A @ (q - q_star),
                       stair[2].q_cmd)  # fmt: skip
    assert len(stair) <= 3 + len(after_probes) + 1


# --------------------------------------------------------------------------- guards


def test_target_lost_after_consecutive_missing_frames() -> None:
    A = well_conditioned(5)
    ctrl = UIBVSController(ControllerConfig(max_missing=3, recover_lost=False))
    q = np.zeros(3)
    for _ in range(8):  # probe, then servo a little
        q = ctrl.step(A @ (q - 0.4), q).q_cmd
    assert ctrl.state is S.SERVOING
    cmd = ctrl.step(None, q)
    assert cmd.state is S.SERVOING and "missing (1/3)" in cmd.reason
    np.testing.assert_array_equal(cmd.q_cmd, q)  # holds still
    ctrl.step(None, q)
    ctrl.step(A @ (q - 0.4), q)  # a good frame resets the count
    ctrl.step(None, q)
    assert ctrl.state is S.SERVOING
    ctrl.step(None, q)
    cmd = ctrl.step(None, q)
    assert cmd.state is S.TARGET_LOST and "3 consecutive" in cmd.reason
    assert ctrl.step(A @ (q - 0.4), q).state is S.TARGET_LOST  # terminal until reset
    ctrl.reset()
    assert ctrl.state is S.PROBING


def test_a_target_lost_while_servoing_is_sought_where_it_was_seen_then_reprobed() -> None:
    """The Broyden failure in the sim: a wrong J walks the target out of view. The controller
    steps back towards the last pose that saw it (best error), then re-probes J there."""
    A = well_conditioned(5)
    cfg = ControllerConfig(max_missing=3, recovery_frames=4, max_step=0.05)
    ctrl = UIBVSController(cfg)
    q = np.zeros(3)
    for _ in range(10):
        q = ctrl.step(A @ (q - 0.4), q).q_cmd
    assert ctrl.state is S.SERVOING
    good = ctrl._q_good.copy()  # type: ignore[union-attr]
    far = good + np.array([0.3, -0.2, 0.1])  # the arm overshot; the target is out of view
    cmd = ctrl.step(None, far)
    assert cmd.state is S.SERVOING and "returning to the last pose" in cmd.reason
    assert np.max(np.abs(cmd.dq)) == pytest.approx(0.05)  # one bounded step ...
    assert np.dot(cmd.dq, good - far) > 0  # ... towards the good pose
    seen = ctrl.step(A @ (cmd.q_cmd - 0.4), cmd.q_cmd)  # back in view: re-probe J there
    assert seen.state is S.PROBING and "left the view" in seen.reason
    assert seen.diagnostics.reprobes == 1

    # Never seen again: target_lost after max_missing + recovery_frames frames.
    ctrl = UIBVSController(cfg)
    q = np.zeros(3)
    for _ in range(10):
        q = ctrl.step(A @ (q - 0.4), q).q_cmd
    states = [ctrl.step(None, far).state for _ in range(7)]
    assert states[:6] == [S.SERVOING] * 6 and states[6] is S.TARGET_LOST
    assert "stepping back" in ctrl.reason


def test_missing_frame_during_out_and_back_probing_holds_the_probe() -> None:
    A = well_conditioned(6)
    ctrl = UIBVSController()  # out and back is the default
    q = np.zeros(3)
    first = ctrl.step(A @ (q - 0.2), q)
    held = ctrl.step(None, q)
    np.testing.assert_array_equal(held.q_cmd, first.q_cmd)
    assert held.state is S.PROBING
    hist = run(ctrl, lambda q: A @ (q - 0.2), first.q_cmd)
    assert hist[-1].state is S.CONVERGED  # the probe still completes


@pytest.mark.parametrize("probe_return", [True, False], ids=["out-and-back", "staircase"])
def test_a_probe_that_loses_the_target_at_its_end_is_tried_the_other_way_once(
    probe_return: bool,
) -> None:
    # Out and back used to hold the arm at the probe's end, where the map had just gone, until
    # "target lost", with the target in view at the base; both modes now try the other way.
    A = well_conditioned(6)
    ctrl = UIBVSController(ControllerConfig(probe_return=probe_return))
    q = np.zeros(3)
    d = math.radians(5)
    first = ctrl.step(A @ (q - 0.2), q)
    np.testing.assert_allclose(first.q_cmd, [d, 0, 0])
    other = ctrl.step(None, first.q_cmd)  # the probe took the target out of view
    assert other.state is S.PROBING and "instead" in other.reason
    np.testing.assert_allclose(other.q_cmd, [-d, 0, 0])
    again = ctrl.step(None, other.q_cmd)  # lost that way too: hold it, no third try
    np.testing.assert_allclose(again.q_cmd, other.q_cmd)
    hist = run(ctrl, lambda q: A @ (q - 0.2), other.q_cmd)
    assert hist[-1].state is S.CONVERGED, hist[-1].reason
    # the secant of joint 1 spans the base (last seen) to the reversed probe: J is exact
    np.testing.assert_allclose(ctrl.jacobian, A, atol=1e-9)


def test_an_out_and_back_probe_lost_on_its_way_back_holds_the_return() -> None:
    A = well_conditioned(6)
    ctrl = UIBVSController()
    out = ctrl.step(A @ (np.zeros(3) - 0.2), np.zeros(3)).q_cmd
    back = ctrl.step(A @ (out - 0.2), out)  # measured at the probe's end: moving back
    assert "moving back" in back.reason
    held = ctrl.step(None, back.q_cmd)  # nothing to reverse
    np.testing.assert_allclose(held.q_cmd, back.q_cmd)
    assert "instead" not in held.reason


def test_error_jump_is_target_lost() -> None:
    A = well_conditioned(7)
    ctrl = UIBVSController()
    q = np.zeros(3)
    for _ in range(9):
        q = ctrl.step(A @ (q - 0.5), q).q_cmd
    assert ctrl.state is S.SERVOING
    cmd = ctrl.step(A @ (q - 0.5) + np.array([400.0, 0.0, 0.0]), q)  # another object
    assert cmd.state is S.TARGET_LOST and "jumped" in cmd.reason


def test_joint_limits_and_step_clamp_are_respected() -> None:
    A = well_conditioned(8)
    q_star = np.array([0.9, -0.2, 0.4])  # joint 0's goal is beyond its limit
    cfg = ControllerConfig(q_min=(-0.5, -1.0, -1.0), q_max=(0.5, 1.0, 1.0), max_step=0.05)
    ctrl = UIBVSController(cfg)
    hist = run(ctrl, lambda q: A @ (q - q_star), np.array([0.48, 0.0, 0.0]))
    lo, hi = np.array(cfg.q_min), np.array(cfg.q_max)
    for cmd in hist:
        assert np.all(cmd.q_cmd >= lo - 1e-12) and np.all(cmd.q_cmd <= hi + 1e-12)
        if cmd.state is S.SERVOING:
            assert np.max(np.abs(cmd.dq)) <= cfg.max_step + 1e-12
    # joint 0 probes downward (not enough room up) and the unreachable goal ends in failure
    assert hist[0].q_cmd[0] == pytest.approx(0.48 - math.radians(5))
    assert hist[-1].state is S.FAILED
    assert "joints at a limit: [0]" in hist[-1].reason


def test_reprobes_on_ill_conditioned_initial_jacobian() -> None:
    A = well_conditioned(9)
    bad = np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0 + 1e-9], [2.0, 2.0, 2.0]])
    ctrl = UIBVSController(initial_jacobian=bad)
    assert ctrl.state is S.SERVOING
    q = np.zeros(3)
    cmd = ctrl.step(A @ (q - 0.3), q)
    assert cmd.state is S.PROBING and "ill-conditioned" in cmd.reason
    hist = run(ctrl, lambda q: A @ (q - 0.3), cmd.q_cmd)
    assert hist[-1].state is S.CONVERGED
    assert condition_number(ctrl.jacobian) < 100


def test_good_initial_jacobian_skips_probing() -> None:
    A = well_conditioned(10)
    hist = run(UIBVSController(initial_jacobian=A), lambda q: A @ (q - 0.3), np.zeros(3))
    assert S.PROBING not in {c.state for c in hist}
    assert hist[-1].state is S.CONVERGED


def _servo_until_steady(ctrl: UIBVSController, A: np.ndarray, q_star: float) -> tuple:
    q = np.zeros(3)
    cmd = ctrl.step(A @ (q - q_star), q)
    while cmd.state is S.PROBING or cmd.diagnostics.servo_steps < 2:
        q = cmd.q_cmd
        cmd = ctrl.step(A @ (q - q_star), q)
    return q, A @ (q - q_star), cmd


def _singular_secant(J: np.ndarray, dq: np.ndarray, seed: int) -> np.ndarray:
    """An error change ``J w`` with ``w`` orthogonal to ``dq``: the lam = 1 update then maps
    ``dq - w`` to zero, i.e. the new J is exactly singular."""
    w = np.random.default_rng(seed).normal(size=dq.size)
    w -= (w @ dq) / (dq @ dq) * dq
    w *= np.linalg.norm(dq) / np.linalg.norm(w)
    return J @ w


@pytest.mark.parametrize("policy", ["reprobe", "restore"])
def test_ill_conditioned_broyden_update_reprobes_or_restores(policy: str) -> None:
    A = well_conditioned(11)
    cfg = ControllerConfig(broyden_lambda=1.0, jump_threshold=None, on_ill_conditioned=policy)
    ctrl = UIBVSController(cfg)
    q, e, cmd = _servo_until_steady(ctrl, A, 0.3)
    J_before = ctrl.jacobian
    assert J_before is not None
    de = _singular_secant(J_before, cmd.dq, seed=0)
    out = ctrl.step(e + de, cmd.q_cmd)
    if policy == "reprobe":
        assert out.state is S.PROBING
        assert "re-probing (1/2): Broyden update made J ill-conditioned" in out.reason
        hist = run(ctrl, lambda q: A @ (q - 0.3), out.q_cmd)
        assert hist[-1].state is S.CONVERGED
    else:
        assert out.state is S.SERVOING and "kept the last good J" in out.reason
        np.testing.assert_array_equal(ctrl.jacobian, J_before)
        assert not out.diagnostics.updated


def test_divergence_reprobes_then_fails() -> None:
    """The plant's sign flips after probing: |e| grows, J is re-estimated and servoing recovers;
    without a re-probe budget it fails."""
    A = well_conditioned(12)

    def flipping_plant() -> Plant:
        calls = {"n": 0}

        def plant(q: np.ndarray) -> np.ndarray:
            calls["n"] += 1
            sign = 1.0 if calls["n"] <= 6 else -1.0  # flips once the 6 probing steps are done
            return sign * (A @ (q - 0.3))

        return plant

    # with the paper's small fixed step the updates cannot follow the flip, so the guard acts
    # (the adaptive step may repair J along the motion before |e| triples)
    paper = {"broyden_lambda_max": 0.05, "jump_threshold": None}
    cfg = ControllerConfig(max_reprobes=1, **paper)
    hist = run(UIBVSController(cfg), flipping_plant(), np.zeros(3))
    assert any("re-probing (1/1): diverging" in c.reason for c in hist)
    assert hist[-1].state is S.CONVERGED

    adaptive = run(UIBVSController(ControllerConfig(jump_threshold=None)), flipping_plant(),
                   np.zeros(3))  # fmt: skip
    assert adaptive[-1].state is S.CONVERGED, adaptive[-1].reason

    cfg = ControllerConfig(max_reprobes=0, **paper)
    hist = run(UIBVSController(cfg), flipping_plant(), np.zeros(3))
    assert hist[-1].state is S.FAILED and "diverging" in hist[-1].reason


def test_step_budget_fails_with_reason() -> None:
    A = well_conditioned(13)
    hist = run(UIBVSController(ControllerConfig(max_steps=8)), lambda q: A @ (q - 0.5), np.zeros(3))
    assert hist[-1].state is S.FAILED and "within 8 steps" in hist[-1].reason
    assert len(hist) == 9


def test_joint_that_does_not_move_fails_probing() -> None:
    A = well_conditioned(14)
    ctrl = UIBVSController()
    q = np.zeros(3)
    for _ in range(10):
        cmd = ctrl.step(A @ q, q)
        if cmd.done:
            break
        q = cmd.q_cmd.copy()
        q[1] = 0.0  # joint 1 is stuck
    assert cmd.state is S.FAILED and "joint 1 did not move" in cmd.reason


def test_input_validation() -> None:
    ctrl = UIBVSController()
    ctrl.step(np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="components"):
        ctrl.step(np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="joints"):
        ctrl.step(np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="non-finite"):
        ctrl.step(np.array([np.nan, 0.0]), np.zeros(3))
    with pytest.raises(ValueError, match="q_min"):
        UIBVSController(ControllerConfig(q_min=(0.0,), q_max=(1.0,))).step(np.zeros(1), np.zeros(2))
    with pytest.raises(ValueError, match="gain"):
        ControllerConfig(gain=0.0)
    with pytest.raises(ValueError, match="expected"):
        AnalyticController(lambda q: np.zeros((2, 2))).step(np.zeros(2), np.zeros(3))


def test_adaptive_gain_rises_near_the_goal() -> None:
    plant = lambda q: arm_error(q, Q_STAR)  # noqa: E731
    cfg = ControllerConfig(adaptive_gain=AdaptiveGain())
    hist = run(UIBVSController(cfg), plant, Q0)
    assert hist[-1].state is S.CONVERGED, hist[-1].reason
    servo = [c.diagnostics for c in hist if c.state is S.SERVOING]
    pairs = sorted((d.error_norm, d.gain) for d in servo)
    gains = [g for _, g in pairs]
    assert gains == sorted(gains, reverse=True)  # smaller error, larger gain
    assert gains[0] > 0.6 and gains[-1] < 0.35
