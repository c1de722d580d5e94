"""The rigid estimators on the point pairs a fit uses: robot points in {B} → tracker points in {L}.

The closed forms, batched over a leading axis of the tracker points (Monte Carlo draws):
:func:`kabsch_batch` (weighted SVD, Kabsch/Umeyama without scale) and :func:`cayley_batch` (the
paper's centroid + Cayley/Rodrigues fit), with the Cayley estimator's linearised covariance
(:func:`cayley_covariance`); :func:`closed_form_fit` evaluates either on a fit's points. The
optimal (maximum-likelihood) estimate on a subset, :func:`optimal_on`, is Gauss-Newton from the
scalar-weighted closed form: the refit the outlier test makes at each round
(:func:`robcal.solver.outliers.snoop`). :func:`robcal.solver.rigid.fit_rigid` chooses among them.

Residuals are r_i = y_i − (R x_i + t) in mm, tracker frame; covariances over (δθ rad in {L}, t mm).
"""

from __future__ import annotations

import numpy as np

from robcal.errors import SolverError
from robcal.geometry import log_so3, skew
from robcal.solver._arrays import BoolArray, FloatArray
from robcal.solver._gn import GNResult, Model, gauss_newton, inverse_scaled


def kabsch_batch(
    x: FloatArray, y: FloatArray, weights: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """Weighted closed-form rigid fit. x (n, 3), y (B, n, 3), weights (n,) → R (B,3,3), t (B,3)."""
    w = np.ones(x.shape[0]) if weights is None else weights
    w = w / w.sum()
    xm = w @ x
    ym = np.einsum("n,bni->bi", w, y)
    xc = x - xm
    yc = y - ym[:, None, :]
    h = np.einsum("bni,n,nj->bij", yc, w, xc)  # Σ w y xᵀ
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(u @ vt))
    d = np.where(d == 0, 1.0, d)
    u = u.copy()
    u[:, :, 2] *= d[:, None]
    r = u @ vt
    t = ym - np.einsum("bij,j->bi", r, xm)
    return r, t


def cayley_batch(x: FloatArray, y: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The paper's centroid + Cayley fit. x (n, 3), y (B, n, 3) → R, t, v (B, 3).

    With S = [v]×, y_c − x_c = S (x_c + y_c) is −[s]× v = d (s = x_c + y_c, d = y_c − x_c);
    the normal equations are Σ(|s|² I − s sᵀ) v = Σ s × d. The paper's (a, b, c) are
    (v_x, −v_y, v_z).
    """
    xm = x.mean(axis=0)
    ym = y.mean(axis=1)
    xc = x - xm
    yc = y - ym[:, None, :]
    s = xc + yc
    d = yc - xc
    ss = np.einsum("bni,bni->b", s, s)
    n_mat = ss[:, None, None] * np.eye(3) - np.einsum("bni,bnj->bij", s, s)
    rhs = np.cross(s, d).sum(axis=1)
    ev = np.linalg.eigvalsh(n_mat)
    if np.any(ev[:, 0] <= 1e-13 * np.maximum(ev[:, -1], 1e-300)):
        raise SolverError(
            "cayley: the Cayley/Rodrigues system is singular: the rotation is a half-turn (180°), "
            "which the paper's parameters cannot represent; use method='optimal'"
        )
    v = np.linalg.solve(n_mat, rhs[..., None])[..., 0]
    if np.any(np.linalg.norm(v, axis=-1) > 1e8):
        raise SolverError(
            "cayley: the rotation is within 1e-8 rad of a half-turn, which the Cayley/Rodrigues "
            "parameters cannot represent; use method='optimal'"
        )
    sk = skew(v)
    eye = np.eye(3)
    r = np.asarray(np.linalg.solve(eye - sk, eye + sk), dtype=np.float64)
    t: FloatArray = ym - np.einsum("bij,j->bi", r, xm)
    return r, t, np.asarray(v, dtype=np.float64)


def optimal_on(model: Model, y: FloatArray, w: FloatArray, mask: BoolArray) -> GNResult:
    """The optimal estimate on the points where ``mask`` is True: Gauss-Newton (weights ``w``,
    (n, 3, 3)) from the closed form weighted by each point's scalar weight 1 / trace Σ_i."""
    ws = 1.0 / np.trace(np.linalg.inv(w), axis1=-2, axis2=-1)
    r0, t0 = kabsch_batch(model.f[mask], y[mask][None], ws[mask])
    return gauss_newton(model, y[None], w, r0, t0, mask=mask.astype(np.float64))


def closed_form_fit(method: str, model: Model, y: FloatArray, cov: FloatArray, w: FloatArray,
                    used: BoolArray) -> tuple[GNResult, FloatArray, FloatArray | None]:
    """The closed-form estimate ``method`` ("kabsch" or "cayley") on the ``used`` points of a
    point-pair ``model`` (f = robot points (n, 3)) and tracker points ``y`` (n, 3): its residuals
    and Jacobian at every point (Gauss-Newton without an iteration, weights ``w``), its covariance
    for a unit variance factor (points' covariances ``cov``): Kabsch's sandwich, the Cayley
    estimator's closed form, and for "cayley" the paper's parameters (a, b, c), else None."""
    x = model.f
    abc: FloatArray | None = None
    if method == "cayley":
        r1, t1, v = cayley_batch(x[used], y[used][None])
        abc = np.array([v[0, 0], -v[0, 1], v[0, 2]])
        unit = cayley_covariance(x[used], y[used], cov[used])
    else:
        r1, t1 = kabsch_batch(x[used], y[used][None])
    res = gauss_newton(model, y[None], w, r1, t1, mask=used.astype(np.float64), max_iter=0)
    if method == "kabsch":
        j = res.jacobian[0][used]
        hu_inv = inverse_scaled(np.einsum("nik,nil->kl", j, j)[None], what="rigid fit")[0]
        meat = np.einsum("nik,nij,njl->kl", j, cov[used], j)
        unit = hu_inv @ meat @ hu_inv
    return res, unit, abc


def cayley_covariance(x: FloatArray, y: FloatArray, cov: FloatArray) -> FloatArray:
    """Linearised covariance of the Cayley estimator, Σ_j G_j Σ_j G_jᵀ with G_j = ∂(δθ, t)/∂y_j
    in closed form (O(n) memory and time).

    Moving y_j by δ moves every centred s_i = x_ci + y_ci and d_i = y_ci − x_ci by
    (1[i = j] − 1/n) δ; the 1/n parts cancel in N = Σ(|s|²I − s sᵀ) and b = Σ s × d because
    Σ s_i = Σ d_i = 0, so dN = 2(s_j·δ)I − δ s_jᵀ − s_j δᵀ and db = 2 [x_cj]× δ, and
    dv = N⁻¹(db − dN v). The rotation's response dθ = M dv (M from R(v), by central
    differences in the three components of v), and dt = δ/n + [R x̄]× dθ (t = ȳ − R x̄).
    """
    n = x.shape[0]
    xm = x.mean(axis=0)
    xc = x - xm
    yc = y - y.mean(axis=0)
    s = xc + yc
    d = yc - xc
    n_mat = np.einsum("ni,ni->", s, s) * np.eye(3) - s.T @ s
    v = np.linalg.solve(n_mat, np.cross(s, d).sum(axis=0))
    eye = np.eye(3)
    sv = s @ v  # (n,)
    inner = (2.0 * skew(xc) - 2.0 * v[None, :, None] * s[:, None, :] + sv[:, None, None] * eye
             + s[:, :, None] * v[None, None, :])
    a = np.einsum("ij,njk->nik", np.linalg.inv(n_mat), inner)  # dv/dy_j, (n, 3, 3)

    def rot(vv: FloatArray) -> FloatArray:
        sk = skew(vv)
        out: FloatArray = np.asarray(np.linalg.solve(eye - sk, eye + sk), dtype=np.float64)
        return out

    r0 = rot(v[None])[0]
    h = 1e-6 * max(1.0, float(np.linalg.norm(v)))
    vp = v[None] + h * eye
    vm = v[None] - h * eye
    m = ((log_so3(rot(vp) @ r0.T) - log_so3(rot(vm) @ r0.T)) / (2 * h)).T  # (3, 3): dθ/dv
    g_rot = np.einsum("ij,njk->nik", m, a)  # (n, 3, 3)
    g_t = eye / n + np.einsum("ij,njk->nik", skew(r0 @ xm), g_rot)
    g = np.concatenate([g_rot, g_t], axis=1)  # (n, 6, 3): ∂(δθ, t)/∂y_j
    c: FloatArray = np.einsum("nka,nab,nlb->kl", g, cov, g)
    return c


__all__ = ["cayley_batch", "cayley_covariance", "closed_form_fit", "kabsch_batch", "optimal_on"]
