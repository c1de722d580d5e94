"""Step 4 done jointly: (R, t, p_tcp) from every measured flange pose and tracker point.

The model is y_i = R (R_Ei p + p_Ei) + t with (R, t) = tracker_from_base and p the TCP in the
flange frame; weighted Gauss-Newton minimises Σ r_iᵀ Σ_i⁻¹ r_i (Σ_i from the tracker noise
model, or I with the a-posteriori variance factor when the noise is unknown). The 9×9 covariance
is over (δθ rad in {L}, t mm in {L}, p mm in {E}).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.geometry import Pose
from robcal.solver._arrays import BoolArray, FloatArray, readonly
from robcal.solver._gn import GNResult, Model, gauss_newton, inverse_scaled
from robcal.solver.fit import TransformFit, as_points, transform_fit_fields
from robcal.solver.noise import TrackerNoise, Weighting, weigh
from robcal.solver.outliers import DEFAULT_ALPHA, snoop
from robcal.solver.tcp import FlangePoses, flange_arrays


@dataclass(frozen=True)
class JointFit(TransformFit):
    """Joint adjustment result. Residuals (n, 3) are measured − predicted tracker points (mm,
    tracker frame) for every input point; RMSE figures are over the used points."""

    tcp_mm: FloatArray
    converged: bool

    def as_dict(self) -> dict[str, Any]:
        return {**self.fit_dict(), "tcp_mm": self.tcp_mm.tolist(), "iterations": self.iterations,
                "converged": self.converged}


def joint_model(base_from_flange: FlangePoses) -> Model:
    r_e, p_e = flange_arrays(base_from_flange)
    return Model(f=p_e, e=r_e)


def adjust_joint(
    base_from_flange: FlangePoses,
    tracker_mm: ArrayLike,
    *,
    initial_tracker_from_base: ArrayLike | Pose,
    initial_tcp_mm: ArrayLike,
    noise: TrackerNoise | None = None,
    reject_outliers: bool = False,
    alpha: float = DEFAULT_ALPHA,
) -> JointFit:
    """Weighted least squares of (tracker_from_base, tcp) over every (flange pose, tracker point).

    Start from ``initial_tracker_from_base`` (4×4 or Pose) and ``initial_tcp_mm`` (flange frame),
    e.g. from steps 1-3. Gross errors are always tested and listed; ``reject_outliers`` leaves
    them out. The points are weighted with the noise model at each
    (:func:`~robcal.solver.noise.weigh`), then adjusted by :func:`adjust_weighted`.
    """
    y = as_points(tracker_mm, "tracker points")
    return adjust_weighted(base_from_flange, y, weigh(noise, y),
                           initial_tracker_from_base=initial_tracker_from_base, initial_tcp_mm=initial_tcp_mm,
                           reject_outliers=reject_outliers, alpha=alpha)


def adjust_weighted(
    base_from_flange: FlangePoses,
    tracker_mm: ArrayLike,
    weighting: Weighting,
    *,
    initial_tracker_from_base: ArrayLike | Pose,
    initial_tcp_mm: ArrayLike,
    reject_outliers: bool = False,
    alpha: float = DEFAULT_ALPHA,
) -> JointFit:
    """:func:`adjust_joint` with the noise model already evaluated at the tracker points
    (``weighting``: a :class:`~robcal.solver.noise.Weighting` of these n points)."""
    model = joint_model(base_from_flange)
    y = as_points(tracker_mm, "tracker points")
    n = model.n
    if y.shape[0] != n:
        raise SolverError(f"joint adjustment: {n} flange poses but {y.shape[0]} tracker points")
    if n < 4:
        raise DegenerateGeometryError(f"joint adjustment: need at least 4 measurements, got {n}")
    if weighting.covariance.shape[0] != n:
        raise SolverError(f"joint adjustment: a weighting of {weighting.covariance.shape[0]} points "
                          f"for {n} measurements")
    init = initial_tracker_from_base
    m0 = init.matrix if isinstance(init, Pose) else np.asarray(init, dtype=np.float64)
    r0 = Pose.from_matrix(m0).rotation[None]
    t0 = m0[:3, 3][None]
    p0 = np.asarray(initial_tcp_mm, dtype=np.float64).reshape(1, 3)
    cov = weighting.covariance
    w = weighting.weights
    noise_known = weighting.known

    def fit_on(mask: BoolArray) -> GNResult:
        return gauss_newton(model, y[None], w, r0, t0, p0, mask=mask.astype(np.float64))

    try:
        start = gauss_newton(model, y[None], w, r0, t0, p0, max_iter=0)
        test = snoop(fit_on, start, w, cov, noise_known=noise_known, min_points=min(n, 6), alpha=alpha)
        used = ~test.flagged if reject_outliers else np.ones(n, dtype=bool)
        if test.last_fit is not None and test.last_mask is not None and np.array_equal(test.last_mask, used):
            res = test.last_fit
        else:
            res = fit_on(used)
        m = int(used.sum())
        dof = 3 * m - 9
        cost = float(res.cost[0])
        vf = cost / dof if dof > 0 else float("nan")
        s2 = 1.0 if noise_known else vf
        c = s2 * inverse_scaled(res.normal[0], what="joint adjustment")
    except DegenerateGeometryError as exc:
        raise DegenerateGeometryError(
            f"{exc}; in the joint adjustment this means the flange orientations do not determine the "
            "TCP (or the points the base pose)"
        ) from None
    assert res.p is not None
    return JointFit(
        tcp_mm=readonly(res.p[0]),
        converged=res.converged,
        **transform_fit_fields(res, used, test, c, dof=dof, noise=weighting.noise, noise_known=noise_known,
                               iterations=res.iterations),
    )
