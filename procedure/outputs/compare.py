"""An estimate of base and TCP against a known truth (a dry-run's simulated cell).

The error is split into rotation (arcsec), translation and TCP (mm), and the truth is tested
against the reported 95 % region through the Mahalanobis distance in the estimate's 9×9
covariance (δθ rad in the tracker frame, translation mm, TCP mm).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import chi2 as chi2_dist

from robcal.geometry import Pose, log_so3
from robcal.solver.calibrate import Calibration
from robcal.solver.uncertainty import ARCSEC_PER_RAD


def truth_comparison(cal: Calibration, truth_tracker_from_base: Pose,
                     truth_tcp_mm: np.ndarray, covariance: Any = None,
                     region_d2_95: float | None = None) -> dict[str, Any]:
    """Estimate − truth, and whether the truth lies in the reported 95 % region: d² ≤
    ``region_d2_95`` (the result's own threshold; χ²₉(0.95) when not given)."""
    return compare_with_truth(cal.tracker_from_base, cal.tcp_mm, truth_tracker_from_base, truth_tcp_mm,
                              cal.covariance if covariance is None else covariance, region_d2_95)


def compare_with_truth(tracker_from_base: Any, tcp_mm: Any, truth_tracker_from_base: Pose, truth_tcp_mm: Any,
                       covariance: Any, region_d2_95: float | None = None) -> dict[str, Any]:
    """:func:`truth_comparison` of any estimate (a 4×4 ``tracker_from_base`` and a TCP) with its
    9×9 covariance (δθ rad tracker frame, translation mm, TCP mm)."""
    m = np.asarray(tracker_from_base, dtype=float)
    d_theta = log_so3(truth_tracker_from_base.rotation @ m[:3, :3].T)  # R_true = exp([δθ]×) R̂
    d_t = truth_tracker_from_base.translation_mm - m[:3, 3]
    d_p = np.asarray(truth_tcp_mm, dtype=float) - np.asarray(tcp_mm, dtype=float)
    e = np.concatenate([d_theta, d_t, d_p])
    cov = np.asarray(covariance, dtype=float)
    d2 = float(e @ np.linalg.pinv(cov, hermitian=True) @ e)
    d2_base = float(e[:6] @ np.linalg.pinv(cov[:6, :6], hermitian=True) @ e[:6])
    thr9 = float(chi2_dist.ppf(0.95, 9)) if region_d2_95 is None else float(region_d2_95)
    # the 6-dof region with the same widening (F(6, ν) against F(9, ν) through the same ν)
    thr6 = float(chi2_dist.ppf(0.95, 6)) * thr9 / float(chi2_dist.ppf(0.95, 9))
    return {
        "base_error_mm": float(np.linalg.norm(d_t)),
        "base_error_arcsec": float(np.linalg.norm(d_theta) * ARCSEC_PER_RAD),
        "base_error_xyz_mm": d_t.tolist(),
        "base_error_rot_arcsec": (d_theta * ARCSEC_PER_RAD).tolist(),
        "tcp_error_mm": float(np.linalg.norm(d_p)),
        "tcp_error_xyz_mm": d_p.tolist(),
        "mahalanobis_d2": d2,
        "region_d2_95": thr9,
        "truth_inside_95": bool(d2 <= thr9),
        "base_mahalanobis_d2": d2_base,
        "base_truth_inside_95": bool(d2_base <= thr6),
    }


__all__ = ["compare_with_truth", "truth_comparison"]
