"""Jacobian estimation without calibration: the Broyden rank-one update and the probe solve.

The paper's Eq. 7 writes ``e`` in the numerator; the update needs the *change* of the error
over the step, ``de = e_k - e_{k-1}`` (the secant condition ``J_new dq = de`` for ``lam = 1``).
"""

from __future__ import annotations

import numpy as np

__all__ = ["broyden_update", "condition_number", "jacobian_from_probes", "step_lambda"]


def broyden_update(
    J: np.ndarray, dq: np.ndarray, de: np.ndarray, lam: float = 0.05, eps: float = 1e-9
) -> np.ndarray:
    """Return ``J + lam (de - J dq) dq^T / (dq^T dq + eps)``; ``J`` is not modified.

    ``dq`` must be the joint motion that actually happened (measured), not the commanded one,
    and ``de`` the error change it caused. ``lam = 1`` is Broyden's "good" update (the new ``J``
    reproduces ``de`` exactly along ``dq``); the paper's 0.05 only nudges ``J``, trading speed
    of correction for robustness to noisy ``de``. Only the component of ``J`` along ``dq``
    changes, so directions never moved in are never corrected: that is why the controller
    starts from a probed Jacobian.
    """
    J = np.asarray(J, dtype=float)
    dq = np.asarray(dq, dtype=float).reshape(-1)
    de = np.asarray(de, dtype=float).reshape(-1)
    if J.ndim != 2:
        raise ValueError(f"J must be 2-D (errors x joints), got shape {J.shape}")
    if dq.shape[0] != J.shape[1] or de.shape[0] != J.shape[0]:
        raise ValueError(
            f"J is {J.shape} but dq has {dq.shape[0]} joints and de has {de.shape[0]} errors"
        )
    if not 0.0 < lam <= 1.0:
        raise ValueError(f"lam must be in (0, 1], got {lam}")
    if eps < 0.0:
        raise ValueError(f"eps must be >= 0, got {eps}")
    denom = float(dq @ dq) + eps
    if denom <= 0.0:
        raise ValueError("dq is zero and eps is 0: the update is undefined")
    return J + lam * np.outer(de - J @ dq, dq) / denom


def step_lambda(dq_norm: float, lam: float, lam_max: float, full_step: float) -> float:
    """The update's step size for a motion of ``dq_norm`` (rad): ``lam`` .. ``lam_max``.

    A secant's error from measurement noise scales as ``noise / |dq|``: a large motion's
    secant is trustworthy and taken (nearly) whole, a small one near the goal, where noise
    dominates, only nudges ``J`` by the paper's ``lam``. Linear in ``|dq|`` up to ``full_step``.
    """
    if not 0.0 < lam <= lam_max <= 1.0:
        raise ValueError(f"need 0 < lam <= lam_max <= 1, got {lam}, {lam_max}")
    if not full_step > 0.0:
        raise ValueError(f"full_step must be > 0, got {full_step}")
    share = min(1.0, max(0.0, float(dq_norm)) / full_step)
    return lam + (lam_max - lam) * share


def jacobian_from_probes(dqs: np.ndarray, des: np.ndarray) -> np.ndarray:
    """Solve ``J D = E`` from probe motions ``D`` (joints x probes) and error changes ``E``.

    With one probe per joint and pure single-joint motions ``D`` is diagonal and this is the
    familiar ``column_j = de_j / delta_j``; using the full measured ``D`` stays exact when the
    other joints drift a little during a probe. Extra probes give a least-squares estimate.
    """
    D = np.asarray(dqs, dtype=float)
    E = np.asarray(des, dtype=float)
    if D.ndim != 2 or E.ndim != 2 or D.shape[1] != E.shape[1]:
        raise ValueError(
            f"dqs and des must be 2-D with one column per probe, got {D.shape}, {E.shape}"
        )
    if D.shape[1] < D.shape[0]:
        raise ValueError(
            f"need at least {D.shape[0]} probes for {D.shape[0]} joints, got {D.shape[1]}"
        )
    if np.linalg.matrix_rank(D) < D.shape[0]:
        raise ValueError("probe motions are linearly dependent; some joint did not move")
    # J D = E  <=>  D^T J^T = E^T
    return np.linalg.lstsq(D.T, E.T, rcond=None)[0].T


def condition_number(J: np.ndarray) -> float:
    """``sigma_max / sigma_min`` over the ``min(m, n)`` singular values (inf when rank-deficient).

    For a wide ``J`` (fewer errors than joints) this ignores the null space, which is harmless
    redundancy, and measures only whether the errors are independently controllable.
    """
    s = np.linalg.svd(np.asarray(J, dtype=float), compute_uv=False)
    if s.size == 0 or s[0] == 0.0:
        return float("inf")
    return float(s[0] / s[-1]) if s[-1] > 0.0 else float("inf")
