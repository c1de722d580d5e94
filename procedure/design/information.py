"""Fisher information of a pose set for the joint calibration model, and the A-optimal TCP choice.

Model: ``y_i = R (R_Ei p + p_Ei) + t``; Jacobian over (δθ rad, t mm, p mm) is
``[-[R b_i]×, I, R R_Ei]`` with ``b_i = R_Ei p + p_Ei``. For isotropic noise the covariance
``σ² (JᵀJ)⁻¹`` does not depend on R, so R = I is used.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from robcal.geometry import Pose, skew


def information(poses: Iterable[Pose], tcp_mm: np.ndarray) -> np.ndarray:
    """9×9 information per unit variance (mm⁻²) of (δθ, t, tcp) from these flange poses."""
    h = np.zeros((9, 9))
    for p in poses:
        b = p.rotation @ tcp_mm + p.translation_mm
        j = np.hstack([-skew(b), np.eye(3), p.rotation])
        h += j.T @ j
    return h


def tcp_variance_sum(h: np.ndarray) -> float:
    """Trace of the TCP block of h⁻¹ (mm² per unit variance); inf when h is singular."""
    try:
        c = np.linalg.inv(h)
    except np.linalg.LinAlgError:
        return float("inf")
    v = float(np.trace(c[6:, 6:]))
    return v if np.isfinite(v) and v > 0 and np.linalg.cond(h) < 1e14 else float("inf")


def a_optimal_tcp(candidates: Sequence[Pose], count: int, *, common: Iterable[Pose] = (),
                  tcp_guess_mm: np.ndarray | None = None) -> list[Pose]:
    """``count`` of ``candidates`` chosen greedily to minimise the predicted TCP variance of the
    joint fit (A-optimal), given the ``common`` poses measured anyway (home and axis moves)."""
    tcp = np.array([0.0, 0.0, 100.0]) if tcp_guess_mm is None else np.asarray(tcp_guess_mm, float)
    base = information(common, tcp)
    each = [information([c], tcp) for c in candidates]
    chosen: list[int] = []
    h = base.copy()
    while len(chosen) < count:
        # regularised until the set determines everything, then the true A-criterion
        reg = np.eye(9) * 1e-9 * max(np.trace(h), 1.0)
        scores = [np.inf if k in chosen else tcp_variance_sum(h + each[k] + reg)
                  for k in range(len(candidates))]
        k = int(np.argmin(scores))
        chosen.append(k)
        h = h + each[k]
    return [candidates[k] for k in chosen]
