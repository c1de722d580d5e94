"""What every fitted ``tracker_from_base`` holds, whichever fit made it.

:class:`TransformFit` is the base of the fits' results (:class:`~robcal.solver.rigid.RigidFit`,
:class:`~robcal.solver.joint.JointFit`); :func:`transform_fit_fields` fills its fields from a
fit's Gauss-Newton result; :func:`as_points` checks an (n, 3) input of points. Residuals are
measured − fitted tracker points, mm, tracker frame; covariances over (δθ rad in {L}, t mm, ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import SolverError
from robcal.geometry import Pose, log_so3
from robcal.solver._arrays import BoolArray, FloatArray, readonly
from robcal.solver._gn import GNResult
from robcal.solver.noise import TrackerNoise
from robcal.solver.outliers import OutlierTest
from robcal.solver.stats import Chi2Test, chi2_test
from robcal.solver.uncertainty import Uncertainty, uncertainty_from_covariance


def as_points(a: ArrayLike, what: str) -> FloatArray:
    """An (n, 3) float array of finite points, or a SolverError naming ``what``."""
    p = np.asarray(a, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise SolverError(f"{what}: expected an (n, 3) array of points in mm, got shape {p.shape}")
    if not np.all(np.isfinite(p)):
        bad = int(np.argwhere(~np.isfinite(p))[0][0])
        raise SolverError(f"{what}: point {bad} has non-finite coordinates")
    return p



@dataclass(frozen=True)
class TransformFit:
    """What every fitted ``tracker_from_base`` holds and offers (the base of the result
    dataclasses :class:`RigidFit` and :class:`~robcal.solver.joint.JointFit`).

    ``tracker_from_base`` (4×4, mm) maps base coordinates into the tracker frame;
    ``residuals_mm`` (n, 3); ``covariance`` over (δθ rad {L}, t mm, ...); ``variance_factor``.
    """

    tracker_from_base: FloatArray
    residuals_mm: FloatArray
    errors_mm: FloatArray
    covariance: FloatArray
    variance_factor: float
    rmse_mm: float
    rmse_axis_mm: FloatArray
    max_error_mm: float
    outliers: tuple[int, ...]
    used: BoolArray
    outlier_test: OutlierTest
    dof: int
    chi2: Chi2Test | None
    noise: TrackerNoise | None
    iterations: int

    def fit_dict(self) -> dict[str, Any]:
        """The JSON-ready keys every fit has (docs/formats.md)."""
        return {
            "tracker_from_base": self.tracker_from_base.tolist(),
            "base_from_tracker": self.base_from_tracker.tolist(),
            "rotation_angle_deg": float(np.degrees(np.linalg.norm(log_so3(self.rotation)))),
            "n_points": self.n_points,
            "n_used": int(self.used.sum()),
            "rmse_mm": self.rmse_mm,
            "rmse_axis_mm": self.rmse_axis_mm.tolist(),
            "max_error_mm": self.max_error_mm,
            "residuals_mm": self.residuals_mm.tolist(),
            "errors_mm": self.errors_mm.tolist(),
            "outliers": list(self.outliers),
            "outlier_statistic": self.outlier_test.statistic.tolist(),
            "outlier_threshold": self.outlier_test.threshold,
            "covariance": self.covariance.tolist(),
            "variance_factor": self.variance_factor,
            "sigma0_mm": self.sigma0_mm if self.noise is None else None,
            "dof": self.dof,
            "chi2": None if self.chi2 is None else self.chi2.as_dict(),
            "uncertainty": self.uncertainty().as_dict(),
        }

    @property
    def n_points(self) -> int:
        return int(self.residuals_mm.shape[0])

    @property
    def rotation(self) -> FloatArray:
        r: FloatArray = self.tracker_from_base[:3, :3]
        return r

    @property
    def translation_mm(self) -> FloatArray:
        t: FloatArray = self.tracker_from_base[:3, 3]
        return t

    @property
    def pose(self) -> Pose:
        """``tracker_from_base`` as a :class:`Pose`."""
        return Pose(self.rotation, self.translation_mm)

    @property
    def base_from_tracker(self) -> FloatArray:
        return self.pose.inverse().matrix

    @property
    def sigma0_mm(self) -> float:
        """√variance_factor: without a noise model, the a-posteriori σ per axis (mm)."""
        return float(np.sqrt(self.variance_factor))

    def uncertainty(self, k: float = 2.0) -> Uncertainty:
        return uncertainty_from_covariance(self.covariance, k=k)


def transform_fit_fields(res: GNResult, used: BoolArray, test: OutlierTest, covariance: FloatArray, *,
                         dof: int, noise: TrackerNoise | None, noise_known: bool,
                         iterations: int) -> dict[str, Any]:
    """The :class:`TransformFit` fields of a fit, from its Gauss-Newton result (batch item 0):
    the pose, residuals and their statistics over the ``used`` points, the symmetrised
    ``covariance``, the variance factor and, with a known noise model, the χ² test."""
    resid = res.residuals[0]
    cost = float(res.cost[0])
    errors = np.linalg.norm(resid, axis=1)
    ru = resid[used]
    t_fb = np.eye(4)
    t_fb[:3, :3] = res.r[0]
    t_fb[:3, 3] = res.t[0]
    return {
        "tracker_from_base": readonly(t_fb),
        "residuals_mm": readonly(resid),
        "errors_mm": readonly(errors),
        "rmse_mm": float(np.sqrt(np.mean(np.sum(ru**2, axis=1)))),
        "rmse_axis_mm": readonly(np.sqrt(np.mean(ru**2, axis=0))),
        "max_error_mm": float(errors[used].max()),
        "outliers": tuple(int(i) for i in np.flatnonzero(test.flagged)),
        "used": np.array(used),
        "covariance": readonly(0.5 * (covariance + covariance.T)),
        "variance_factor": cost / dof if dof > 0 else float("nan"),
        "dof": dof,
        "chi2": chi2_test(cost, dof) if noise_known else None,
        "outlier_test": test,
        "noise": noise,
        "iterations": iterations,
    }


__all__ = ["TransformFit", "as_points", "transform_fit_fields"]
