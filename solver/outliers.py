"""Gross-error flagging: a robust start, then iterated normalized-residual (data-snooping) tests.

For a fit on the points of a set S, point i's residual r_i (3-vector, mm) has covariance

    Q_i = Σ_i − J_i C J_iᵀ   (i in S: the fit has absorbed part of it)
    Q_i = Σ_i + J_i C J_iᵀ   (i not in S: a prediction)

with C = (Σ_S Jᵀ Σ⁻¹ J)⁻¹. The test statistic T_i = r_iᵀ Q_i⁺ r_i is χ²(3) for a good point
when Σ is known; with the noise unknown (Σ = σ₀² I) it is divided by the a-posteriori
variance factor s² of the fit and compared with 3·F(3, dof). The family-wise false-alarm rate
is ``alpha`` (Bonferroni: α/n per point). The set S starts from a robust estimate (its scale
from the median of the statistics), then alternates fit and test until S stops changing.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from robcal.errors import DegenerateGeometryError
from robcal.solver._arrays import BoolArray, FloatArray
from robcal.solver._gn import GNResult, inverse_scaled
from robcal.solver.distributions import chi2_ppf, f_ppf

DEFAULT_ALPHA = 0.01
_CHI2_3_MEDIAN = chi2_ppf(0.5, 3)
#: When the robust (median) variance factor of the residuals exceeds this, the noise model does
#: not describe the scatter (e.g. the robot's own positioning errors dominate it): points are
#: then tested against the rest of the data instead of against the model, so systematic robot
#: errors are not reported as gross errors.
MODEL_SCALE_LIMIT = 4.0


@dataclass(frozen=True)
class OutlierTest:
    """Result of the gross-error test. ``statistic[i]`` is T_i (already divided by s² when the
    noise is unknown); a point is flagged when T_i > ``threshold``."""

    flagged: BoolArray
    statistic: FloatArray
    threshold: float
    alpha: float
    noise_known: bool
    iterations: int
    last_fit: GNResult | None = field(default=None, repr=False, compare=False)
    last_mask: BoolArray | None = field(default=None, repr=False, compare=False)


@lru_cache(maxsize=1024)
def threshold(n: int, dof: int, *, noise_known: bool, alpha: float = DEFAULT_ALPHA) -> float:
    a = alpha / max(n, 1)
    if noise_known or dof <= 0:
        return chi2_ppf(1.0 - a, 3)
    return 3.0 * f_ppf(1.0 - a, 3, dof)


def normalized_residuals(
    fit: GNResult, w: FloatArray, cov: FloatArray, mask: BoolArray, *, noise_known: bool
) -> tuple[FloatArray, float, int]:
    """(T_i for every point, s², dof) of a B=1 fit made on ``mask``."""
    k = fit.jacobian.shape[-1]
    m = int(mask.sum())
    dof = 3 * m - k
    c = inverse_scaled(fit.normal[0], what="outlier test")
    j = fit.jacobian[0]  # (n, 3, k)
    jcj = np.einsum("nik,kl,njl->nij", j, c, j)
    s2 = float(fit.cost[0]) / dof if (not noise_known and dof > 0) else 1.0
    q = np.where(mask[:, None, None], cov - jcj, cov + jcj)
    qp = np.linalg.pinv(q, rcond=1e-8, hermitian=True)
    r = fit.residuals[0]
    t = np.einsum("ni,nij,nj->n", r, qp, r) / max(s2, 1e-300)
    return t, s2, dof


def snoop(
    fit_on: Callable[[BoolArray], GNResult],
    start: GNResult,
    w: FloatArray,
    cov: FloatArray,
    *,
    noise_known: bool,
    min_points: int,
    alpha: float = DEFAULT_ALPHA,
    max_rounds: int = 10,
) -> OutlierTest:
    """Flag gross errors. ``fit_on(mask)`` refits on the points where mask is True; ``start``
    is a robust estimate evaluated on every point; ``w``/``cov`` are per-point (n, 3, 3)."""
    r = start.residuals[0]
    n = r.shape[0]
    k = start.jacobian.shape[-1]
    t0 = np.einsum("ni,nij,nj->n", r, w, r)
    if noise_known and float(np.median(t0)) / _CHI2_3_MEDIAN > MODEL_SCALE_LIMIT:
        noise_known = False  # the model explains less than half the scatter: test against the rest
    if not noise_known:
        s2 = float(np.median(t0)) / _CHI2_3_MEDIAN
        t0 = t0 / max(s2, 1e-300)
    thr = threshold(n, 3 * n - k, noise_known=True, alpha=alpha)
    mask = _at_least(t0 <= thr, t0, min_points)
    stat = t0
    rounds = 0
    last: GNResult | None = None
    last_mask: BoolArray | None = None
    for rounds in range(1, max_rounds + 1):  # noqa: B007
        try:
            fit = fit_on(mask)
            stat, _, dof = normalized_residuals(fit, w, cov, mask, noise_known=noise_known)
        except DegenerateGeometryError:
            break
        last, last_mask = fit, mask.copy()
        thr = threshold(n, dof, noise_known=noise_known, alpha=alpha)
        new = _at_least(stat <= thr, stat, min_points)
        if np.array_equal(new, mask):
            break
        mask = new
    flagged = stat > thr
    return OutlierTest(flagged, stat, thr, alpha, noise_known, rounds, last, last_mask)


def _at_least(mask: BoolArray, stat: FloatArray, m: int) -> BoolArray:
    if int(mask.sum()) >= m:
        return mask
    out = np.zeros_like(mask)
    out[np.argsort(stat)[:m]] = True
    return out
