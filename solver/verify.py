"""Verification metrics and the paper-vs-optimal cross-check."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import SolverError
from robcal.geometry import log_so3
from robcal.solver._arrays import FloatArray, readonly
from robcal.solver.distributions import chi2_ppf
from robcal.solver.fit import as_points
from robcal.solver.rigid import RigidFit, apply_rigid


@dataclass(frozen=True)
class Verification:
    """Errors of a calibration on points it did not use.

    ``errors_xyz_mm`` (n, 3): measured tracker point − ``tracker_from_base`` applied to the robot
    point, tracker frame. ``errors_mm``: their norms. ``passed``: every point's 3D error ≤
    ``tolerance_mm`` (None when no tolerance is given).
    """

    errors_xyz_mm: FloatArray
    errors_mm: FloatArray
    rmse_mm: float
    rmse_axis_mm: FloatArray
    mean_error_mm: float
    max_error_mm: float
    max_index: int
    tolerance_mm: float | None
    passed: bool | None
    n_within_tolerance: int | None

    @property
    def n_points(self) -> int:
        return int(self.errors_mm.shape[0])

    def as_dict(self) -> dict[str, Any]:
        return {
            "n_points": self.n_points,
            "rmse_mm": self.rmse_mm,
            "rmse_axis_mm": self.rmse_axis_mm.tolist(),
            "mean_error_mm": self.mean_error_mm,
            "max_error_mm": self.max_error_mm,
            "max_index": self.max_index,
            "errors_mm": self.errors_mm.tolist(),
            "errors_xyz_mm": self.errors_xyz_mm.tolist(),
            "tolerance_mm": self.tolerance_mm,
            "passed": self.passed,
            "n_within_tolerance": self.n_within_tolerance,
        }


def verify(
    tracker_from_base: ArrayLike,
    robot_mm: ArrayLike,
    tracker_mm: ArrayLike,
    *,
    tolerance_mm: float | None = None,
) -> Verification:
    """Per-point error, 3D RMSE, per-axis RMSE, maximum and pass/fail of a 4×4 ``tracker_from_base``
    on point pairs (robot in {B}, tracker in {L}, mm)."""
    x = as_points(robot_mm, "verification robot points")
    y = as_points(tracker_mm, "verification tracker points")
    if x.shape != y.shape or x.shape[0] == 0:
        raise SolverError(f"verification: need matching, non-empty point sets, got {x.shape} and {y.shape}")
    if tolerance_mm is not None and not (np.isfinite(tolerance_mm) and tolerance_mm > 0):
        raise SolverError(f"tolerance_mm must be a positive number, got {tolerance_mm!r}")
    e = y - apply_rigid(tracker_from_base, x)
    en = np.linalg.norm(e, axis=1)
    ok = None if tolerance_mm is None else en <= tolerance_mm
    return Verification(
        errors_xyz_mm=readonly(e),
        errors_mm=readonly(en),
        rmse_mm=float(np.sqrt(np.mean(en**2))),
        rmse_axis_mm=readonly(np.sqrt(np.mean(e**2, axis=0))),
        mean_error_mm=float(en.mean()),
        max_error_mm=float(en.max()),
        max_index=int(np.argmax(en)),
        tolerance_mm=None if tolerance_mm is None else float(tolerance_mm),
        passed=None if ok is None else bool(ok.all()),
        n_within_tolerance=None if ok is None else int(ok.sum()),
    )


@dataclass(frozen=True)
class CrossCheck:
    """How far another estimate (the paper's Cayley fit) lies from the reference (optimal) one.

    ``rotation_difference_rad``: δθ with R_other = exp([δθ]×) R_ref (tracker frame).
    ``translation_difference_mm``: t_other − t_ref. ``statistic`` = δᵀ C_other⁻¹ δ over the six
    pose parameters; since C_other = Cov(other − ref) + C_ref for an efficient reference, this is
    a conservative χ²(6) statistic. ``consistent``: statistic ≤ ``threshold`` (χ²₆ at 1 − α).
    ``error``: why the other method failed (then the numbers are NaN).
    """

    reference: str
    other: str
    rotation_difference_rad: FloatArray
    translation_difference_mm: FloatArray
    statistic: float
    threshold: float
    error: str | None = None

    @property
    def angle_difference_rad(self) -> float:
        return float(np.linalg.norm(self.rotation_difference_rad))

    @property
    def consistent(self) -> bool:
        return self.error is None and self.statistic <= self.threshold

    def as_dict(self) -> dict[str, Any]:
        return {
            "reference": self.reference,
            "other": self.other,
            "rotation_difference_arcsec": (self.rotation_difference_rad * 180 / np.pi * 3600).tolist(),
            "angle_difference_arcsec": self.angle_difference_rad * 180 / np.pi * 3600,
            "translation_difference_mm": self.translation_difference_mm.tolist(),
            "statistic": self.statistic,
            "threshold": self.threshold,
            "consistent": self.consistent,
            "error": self.error,
        }


def compare_poses(
    reference_tracker_from_base: ArrayLike,
    other_tracker_from_base: ArrayLike,
    other_covariance: ArrayLike,
    *,
    reference: str = "optimal",
    other: str = "cayley",
    alpha: float = 0.01,
) -> CrossCheck:
    """Cross-check two 4×4 ``tracker_from_base`` estimates (see :class:`CrossCheck`)."""
    a = np.asarray(reference_tracker_from_base, dtype=np.float64)
    b = np.asarray(other_tracker_from_base, dtype=np.float64)
    c = np.asarray(other_covariance, dtype=np.float64)[:6, :6]
    dth = log_so3(b[:3, :3] @ a[:3, :3].T)
    dt = b[:3, 3] - a[:3, 3]
    d = np.concatenate([dth, dt])
    stat = float(d @ np.linalg.pinv(c, rcond=1e-12, hermitian=True) @ d)
    thr = chi2_ppf(1 - alpha, 6)
    return CrossCheck(reference, other, readonly(dth), readonly(dt), stat, thr)


def cross_check(reference: RigidFit, other: RigidFit, *, alpha: float = 0.01) -> CrossCheck:
    """Cross-check two rigid fits of the same points (usually optimal vs cayley)."""
    return compare_poses(
        reference.tracker_from_base,
        other.tracker_from_base,
        other.covariance,
        reference=reference.method,
        other=other.method,
        alpha=alpha,
    )


def failed_cross_check(reference: str, other: str, error: str) -> CrossCheck:
    nan3 = readonly(np.full(3, np.nan))
    return CrossCheck(reference, other, nan3, nan3, float("nan"), chi2_ppf(0.99, 6), error)
