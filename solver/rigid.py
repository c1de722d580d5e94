"""Rigid fit of point pairs: robot points in {B} → tracker points in {L}.

Three estimators behind :func:`fit_rigid`:

- ``"cayley"``: the paper's method (Yang et al. 2018, eq. 10-18): centroids, then the linear
  least squares y − x = S (x + y) for the Cayley/Rodrigues matrix S, R = (I − S)⁻¹ (I + S),
  t = ȳ − R x̄. It minimises an algebraic error, degrades as the angle grows and cannot
  represent a half-turn.
- ``"kabsch"``: closed-form SVD (Kabsch/Umeyama without scale), unweighted: minimises Σ |r_i|².
- ``"optimal"`` (default): maximum likelihood under the tracker noise model: minimises
  Σ r_iᵀ Σ_i⁻¹ r_i by Gauss-Newton from the (scalar-weighted) closed form.

Residuals are r_i = y_i − (R x_i + t) in mm, tracker frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.solver._arrays import FloatArray, readonly
from robcal.solver._gn import Model, gauss_newton, inverse_scaled
from robcal.solver.estimators import cayley_batch, closed_form_fit, kabsch_batch, optimal_on
from robcal.solver.fit import TransformFit, as_points, transform_fit_fields
from robcal.solver.noise import TrackerNoise, Weighting, inv3, weigh
from robcal.solver.outliers import DEFAULT_ALPHA, snoop

METHODS = ("optimal", "kabsch", "cayley")


def check_geometry(x: FloatArray, what: str = "points", *, minimum: int = 3) -> None:
    """n ≥ 3 and not collinear (second principal extent ≥ 1e-6 of the first), else an error."""
    n = x.shape[0]
    if n < minimum:
        raise DegenerateGeometryError(f"{what}: need at least {minimum} points, got {n}")
    s = np.linalg.svd(x - x.mean(axis=0), compute_uv=False)
    if s[0] <= 1e-9:
        raise DegenerateGeometryError(f"{what}: all {n} points coincide")
    if s[1] <= 1e-6 * s[0]:
        raise DegenerateGeometryError(
            f"{what}: the {n} points are collinear (spread {s[0] / np.sqrt(n):.4g} mm along the line, "
            f"{s[1] / np.sqrt(n):.3g} mm across it); a rotation about that line is undetermined"
        )


# ---- result --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RigidFit(TransformFit):
    """A fitted ``tracker_from_base`` with its residuals and uncertainty.

    ``tracker_from_base``: 4×4, maps base coordinates (mm) into the tracker frame.
    ``residuals_mm``: (n, 3) measured − fitted tracker point, tracker frame, input order (every
    point, also flagged ones). ``errors_mm``: their norms. ``rmse_mm`` (3D: √mean |r|²),
    ``rmse_axis_mm`` (per tracker axis), ``max_error_mm``: over the points used in the fit.
    ``outliers``: 0-based indices flagged as gross errors (excluded only if ``reject_outliers``).
    ``covariance``: 6×6 over (δθ rad in {L}, translation mm); with a noise model it is the
    model's; without one it is scaled by the a-posteriori ``variance_factor`` (mm²).
    """

    method: str
    cayley_parameters: FloatArray | None = field(default=None)

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (lists and floats), keys as in docs/formats.md."""
        d: dict[str, Any] = {"method": self.method, **self.fit_dict()}
        if d["sigma0_mm"] is None:
            del d["sigma0_mm"]
        if self.cayley_parameters is not None:
            d["cayley_abc"] = self.cayley_parameters.tolist()
        return d


# ---- the fit ---------------------------------------------------------------------------------


#: The robust start scores every point against at most this many anchor points (evenly spread
#: over the input), so it costs O(n) memory and time instead of the O(n²) of all pairs.
ROBUST_ANCHORS = 256


def _robust_start(x: FloatArray, y: FloatArray, w_scalar: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Closed form on the half of the points whose distances to the anchor points agree best in
    both frames (score: median over the anchors of ||x_i − x_a| − |y_i − y_a||). With n ≤
    ``ROBUST_ANCHORS`` every point is an anchor (all pairs); beyond, ``ROBUST_ANCHORS`` evenly
    spaced ones: the median stays robust while fewer than half the anchors are gross errors."""
    n = x.shape[0]
    if n <= 4:
        r, t = kabsch_batch(x, y[None], w_scalar)
        return r[0], t[0]
    anchors = np.unique(np.linspace(0, n - 1, min(n, ROBUST_ANCHORS)).round().astype(np.int64))
    score = np.empty(n)
    for s in range(0, n, 1024):  # (chunk × anchors) at a time
        xs, ys = x[s : s + 1024], y[s : s + 1024]
        dx = np.linalg.norm(xs[:, None, :] - x[anchors][None, :, :], axis=-1)
        dy = np.linalg.norm(ys[:, None, :] - y[anchors][None, :, :], axis=-1)
        dd = np.abs(dx - dy)
        dd[np.arange(s, s + xs.shape[0])[:, None] == anchors[None, :]] = np.nan  # not against itself
        score[s : s + xs.shape[0]] = np.nanmedian(dd, axis=1)
    m = max(3, (n + 1) // 2 + 1)
    pick = np.argsort(score)[:m]
    try:
        check_geometry(x[pick])
    except DegenerateGeometryError:
        pick = np.arange(n)
    r, t = kabsch_batch(x[pick], y[pick][None], w_scalar[pick])
    return r[0], t[0]


def fit_rigid(
    robot_mm: ArrayLike,
    tracker_mm: ArrayLike,
    *,
    method: str = "optimal",
    noise: TrackerNoise | None = None,
    reject_outliers: bool = False,
    alpha: float = DEFAULT_ALPHA,
) -> RigidFit:
    """Fit ``tracker_from_base`` to point pairs (robot in {B}, tracker in {L}, both (n, 3) mm).

    ``method``: "optimal" (default, weighted ML), "kabsch" or "cayley" (the paper's).
    ``noise``: the tracker noise model; None means unknown isotropic noise, estimated from the
    residuals. Gross errors are always tested (family-wise false-alarm rate ``alpha``) and
    listed in ``.outliers``; ``reject_outliers=True`` also leaves them out of the fit.
    The points are weighted with the noise model at each (:func:`~robcal.solver.noise.weigh`),
    then fitted by :func:`fit_weighted`.
    """
    y = as_points(tracker_mm, "tracker points")
    return fit_weighted(robot_mm, y, weigh(noise, y), method=method, reject_outliers=reject_outliers,
                        alpha=alpha)


def fit_weighted(
    robot_mm: ArrayLike,
    tracker_mm: ArrayLike,
    weighting: Weighting,
    *,
    method: str = "optimal",
    reject_outliers: bool = False,
    alpha: float = DEFAULT_ALPHA,
) -> RigidFit:
    """:func:`fit_rigid` with the noise model already evaluated at the tracker points
    (``weighting``: a :class:`~robcal.solver.noise.Weighting` of these n points, e.g. a run's,
    indexed: :func:`robcal.solver.calibrate.calibrate` weighs every measurement once)."""
    if method not in METHODS:
        raise SolverError(f"unknown fit method {method!r}; expected one of {', '.join(METHODS)}")
    x = as_points(robot_mm, "robot points")
    y = as_points(tracker_mm, "tracker points")
    if x.shape != y.shape:
        raise SolverError(f"robot and tracker point counts differ: {x.shape[0]} vs {y.shape[0]}")
    check_geometry(x, "robot points")
    check_geometry(y, "tracker points")
    n = x.shape[0]
    if weighting.covariance.shape[0] != n:
        raise SolverError(f"fit_rigid: a weighting of {weighting.covariance.shape[0]} points "
                          f"for {n} point pairs")
    cov = weighting.covariance
    w = weighting.weights
    noise_known = weighting.known
    model = Model(f=x)
    ws = 1.0 / np.trace(cov, axis1=-2, axis2=-1)

    r_s, t_s = _robust_start(x, y, ws)
    start = gauss_newton(model, y[None], w, r_s[None], t_s[None], max_iter=0)
    # each round of the outlier test refits with the optimal estimator on the points it keeps
    test = snoop(lambda m: optimal_on(model, y, w, m), start, w, cov, noise_known=noise_known,
                 min_points=3, alpha=alpha)
    used = ~test.flagged if reject_outliers else np.ones(n, dtype=bool)
    if reject_outliers:
        check_geometry(x[used], "robot points left after rejecting outliers")

    abc: FloatArray | None = None
    unit: FloatArray | None = None  # the closed form's covariance for a unit variance factor
    if method == "optimal":
        if test.last_fit is not None and test.last_mask is not None and np.array_equal(test.last_mask, used):
            res = test.last_fit
        else:
            res = optimal_on(model, y, w, used)
        iterations = res.iterations
    else:
        res, unit, abc = closed_form_fit(method, model, y, cov, w, used)
        iterations = 0

    m = int(used.sum())
    dof = 3 * m - 6
    cost = float(res.cost[0])
    vf = cost / dof if dof > 0 else float("nan")
    s2 = 1.0 if noise_known else (vf if dof > 0 else float("nan"))
    covariance = s2 * (inverse_scaled(res.normal[0], what="rigid fit") if unit is None else unit)

    return RigidFit(
        method=method,
        cayley_parameters=None if abc is None else readonly(abc),
        **transform_fit_fields(res, used, test, covariance, dof=dof, noise=weighting.noise,
                               noise_known=noise_known, iterations=iterations),
    )


def fit_rigid_batch(
    robot_mm: ArrayLike,
    tracker_mm: ArrayLike,
    *,
    method: str = "optimal",
    noise: TrackerNoise | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Many fits of the same robot points at once (Monte Carlo, simulation studies).

    ``robot_mm`` (n, 3), ``tracker_mm`` (B, n, 3) → (rotations (B, 3, 3), translations (B, 3))
    of ``tracker_from_base``. The same estimators as :func:`fit_rigid`, without the gross-error
    test and the covariance.
    """
    if method not in METHODS:
        raise SolverError(f"unknown fit method {method!r}; expected one of {', '.join(METHODS)}")
    x = as_points(robot_mm, "robot points")
    y = np.asarray(tracker_mm, dtype=np.float64)
    if y.ndim != 3 or y.shape[1:] != x.shape:
        raise SolverError(f"tracker points must have shape (B, {x.shape[0]}, 3), got {y.shape}")
    check_geometry(x, "robot points")
    if method == "kabsch":
        return kabsch_batch(x, y)
    if method == "cayley":
        r, t, _ = cayley_batch(x, y)
        return r, t
    out_r = np.empty((y.shape[0], 3, 3))
    out_t = np.empty((y.shape[0], 3))
    model = Model(f=x)
    step = max(1, min(2000, 100_000 // x.shape[0]))  # draws per batch: ≤ 10⁵ points at a time
    for s in range(0, y.shape[0], step):
        yb = y[s : s + step]
        if noise is None:
            w = np.broadcast_to(np.eye(3), (*yb.shape, 3))
            r0, t0 = kabsch_batch(x, yb)
        else:
            cov = noise.covariance(yb)
            w = inv3(cov)
            ws = 1.0 / np.trace(cov, axis1=-2, axis2=-1).mean(axis=0)
            r0, t0 = kabsch_batch(x, yb, ws)
        res = gauss_newton(model, yb, w, r0, t0, max_iter=10)
        out_r[s : s + step] = res.r
        out_t[s : s + step] = res.t
    return out_r, out_t


def apply_rigid(tracker_from_base: ArrayLike, robot_mm: ArrayLike) -> FloatArray:
    """Map (n, 3) base points (mm) into the tracker frame with a 4×4 ``tracker_from_base``."""
    m = np.asarray(tracker_from_base, dtype=np.float64)
    p = np.asarray(robot_mm, dtype=np.float64)
    out: FloatArray = p @ m[:3, :3].T + m[:3, 3]
    return out


__all__ = [
    "METHODS",
    "RigidFit",
    "apply_rigid",
    "cayley_batch",
    "check_geometry",
    "fit_rigid",
    "fit_rigid_batch",
    "fit_weighted",
    "kabsch_batch",
]
