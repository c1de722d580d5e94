"""Monte Carlo uncertainty (GUM Supplement 1 style), vectorised over the draws.

Each draw simulates the tracker points at the fitted model, y* = ŷ + ε with ε ~ N(0, Σ_i)
(Σ_i from the noise model at ŷ_i; with no noise model, σ₀² I with σ₀² the a-posteriori
variance factor), and refits with the same estimator: batched Gauss-Newton (from the fitted
values, iterated to convergence) for ``optimal`` and the joint adjustment, batched closed forms
for ``kabsch`` and ``cayley``. The deviations δ = (log(R* R̂ᵀ), t* − t̂[, p* − p̂]) give the
Monte Carlo covariance and 95 % probabilistically symmetric coverage intervals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import SolverError
from robcal.geometry import log_so3
from robcal.solver._arrays import FloatArray, readonly
from robcal.solver._gn import Model, gauss_newton
from robcal.solver.estimators import cayley_batch, kabsch_batch
from robcal.solver.fit import as_points
from robcal.solver.noise import TrackerNoise, inv3
from robcal.solver.rigid import RigidFit

CHUNK = 2000
#: at most this many simulated points (draws × n) per batch, so the memory of a batch stays
#: fixed whatever the number of points (50 points: 2000 draws per batch, 10⁵ points: 1)
POINTS_PER_CHUNK = 100_000



@dataclass(frozen=True)
class MonteCarloResult:
    """Monte Carlo check of a linearised covariance.

    ``mean_deviation``: mean of δ (bias estimate, rad / mm). ``covariance``: of δ. ``interval_95``
    (k, 2): 2.5 % and 97.5 % quantiles of δ. ``std_ratio``: Monte Carlo σ / linearised σ per
    parameter. ``agrees``: every ratio within ``tolerance`` (10 % plus 3 standard errors of a
    Monte Carlo σ) of 1.
    """

    draws: int
    seed: int
    mean_deviation: FloatArray
    covariance: FloatArray
    interval_95: FloatArray
    linear_std: FloatArray
    deviations: FloatArray | None = None

    @property
    def std(self) -> FloatArray:
        sd: FloatArray = readonly(np.sqrt(np.diag(self.covariance)))
        return sd

    @property
    def std_ratio(self) -> FloatArray:
        ratio: FloatArray = readonly(self.std / np.where(self.linear_std > 0, self.linear_std, np.nan))
        return ratio

    @property
    def tolerance(self) -> float:
        return float(0.1 + 3.0 / np.sqrt(2.0 * self.draws))

    @property
    def agrees(self) -> bool:
        return bool(np.all(np.abs(self.std_ratio - 1.0) <= self.tolerance))

    def as_dict(self) -> dict[str, Any]:
        return {
            "draws": self.draws,
            "seed": self.seed,
            "std": self.std.tolist(),
            "linear_std": self.linear_std.tolist(),
            "std_ratio": self.std_ratio.tolist(),
            "mean_deviation": self.mean_deviation.tolist(),
            "interval_95": self.interval_95.tolist(),
            "covariance": self.covariance.tolist(),
            "agrees": self.agrees,
            "tolerance": self.tolerance,
            "units": "rotation rad (tracker frame), translation mm, tcp mm (flange frame)",
        }


def _draw_noise(rng: np.random.Generator, chol: FloatArray, b: int) -> FloatArray:
    z = rng.standard_normal((b, chol.shape[0], 3))
    out: FloatArray = np.einsum("nij,bnj->bni", chol, z)
    return out


def run_monte_carlo(
    model: Model,
    r_hat: FloatArray,
    t_hat: FloatArray,
    p_hat: FloatArray | None,
    noise: TrackerNoise | None,
    sigma0_mm: float,
    linear_covariance: FloatArray,
    *,
    method: str = "optimal",
    draws: int = 1000,
    seed: int = 0,
    keep: bool = False,
) -> MonteCarloResult:
    """The engine: simulate around (r_hat, t_hat, p_hat) and refit every draw."""
    if draws < 2:
        raise SolverError(f"monte carlo: need at least 2 draws, got {draws}")
    rng = np.random.default_rng(seed)
    yhat, _ = model.predict(r_hat[None], t_hat[None], None if p_hat is None else p_hat[None])
    yhat = yhat[0]
    n = yhat.shape[0]
    if noise is None:
        if not np.isfinite(sigma0_mm) or sigma0_mm <= 0:
            raise SolverError("monte carlo: no noise model and no residual scatter to simulate")
        cov_hat = np.broadcast_to(sigma0_mm**2 * np.eye(3), (n, 3, 3)).copy()
    else:
        cov_hat = noise.covariance(yhat)
    chol = np.asarray(np.linalg.cholesky(cov_hat), dtype=np.float64)
    k = model.k
    devs = np.empty((draws, k))
    done = 0
    while done < draws:
        b = min(CHUNK, draws - done, max(1, POINTS_PER_CHUNK // n))
        ys = yhat[None] + _draw_noise(rng, chol, b)
        if method == "kabsch":
            r, t = kabsch_batch(model.f, ys)
            p = None
        elif method == "cayley":
            r, t, _ = cayley_batch(model.f, ys)
            p = None
        else:
            if noise is None:
                w = np.broadcast_to(np.eye(3), (n, 3, 3))
            else:
                w = inv3(noise.covariance(ys))
            res = gauss_newton(
                model,
                ys,
                w,
                np.repeat(r_hat[None], b, 0),
                np.repeat(t_hat[None], b, 0),
                None if p_hat is None else np.repeat(p_hat[None], b, 0),
                max_iter=8,
                tol=1e-9,
            )
            r, t, p = res.r, res.t, res.p
        d = [log_so3(r @ r_hat.T), t - t_hat]
        if p is not None and p_hat is not None:
            d.append(p - p_hat)
        devs[done : done + b] = np.concatenate(d, axis=1)
        done += b
    lin = np.sqrt(np.clip(np.diag(linear_covariance)[:k], 0, None))
    return MonteCarloResult(
        draws=draws,
        seed=seed,
        mean_deviation=readonly(devs.mean(axis=0)),
        covariance=readonly(np.cov(devs, rowvar=False)),
        interval_95=readonly(np.quantile(devs, [0.025, 0.975], axis=0).T),
        linear_std=readonly(lin),
        deviations=readonly(devs) if keep else None,
    )


def monte_carlo_rigid(
    fit: RigidFit,
    robot_mm: ArrayLike,
    tracker_mm: ArrayLike | None = None,
    *,
    draws: int = 1000,
    seed: int = 0,
    keep: bool = False,
) -> MonteCarloResult:
    """Monte Carlo uncertainty of a :func:`fit_rigid` result on its (used) robot points.

    ``tracker_mm`` is accepted for symmetry and not needed: draws are simulated at the fit.
    """
    x = as_points(robot_mm, "robot points")
    if x.shape[0] != fit.n_points:
        raise SolverError(f"monte carlo: {x.shape[0]} robot points, the fit has {fit.n_points}")
    del tracker_mm
    model = Model(f=x[fit.used])
    return run_monte_carlo(
        model,
        fit.rotation,
        fit.translation_mm,
        None,
        fit.noise,
        fit.sigma0_mm,
        fit.covariance,
        method=fit.method,
        draws=draws,
        seed=seed,
        keep=keep,
    )
