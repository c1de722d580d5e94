"""Batched weighted Gauss-Newton for the model every fit in robcal shares.

A tracker point i is predicted from the base pose (R, t) = tracker_from_base and, where it is
estimated, the TCP p (mm, flange frame):

    y_i = R (E_i p + f_i) + t

For a plain point pair E_i = 0 and f_i is the robot point in {B}; for a flange measurement
E_i = R_Ei (flange rotation in {B}) and f_i = p_Ei (flange origin in {B}). Parameters are the
left rotation perturbation δθ (rad, {L}), then δt (mm), then δp (mm, {E}) when estimated:
R ← exp([δθ]×) R, t ← t + δt, p ← p + δp.

Everything carries a leading batch axis B (Monte Carlo draws); a single fit has B = 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from robcal.errors import DegenerateGeometryError
from robcal.geometry import FloatArray, exp_so3, skew


@dataclass(frozen=True)
class Model:
    """The fixed, noise-free part of the model: f (n, 3) and optionally E (n, 3, 3)."""

    f: FloatArray
    e: FloatArray | None = None

    @property
    def n(self) -> int:
        return int(self.f.shape[0])

    @property
    def k(self) -> int:
        return 6 if self.e is None else 9

    def base_points(self, p: FloatArray | None) -> FloatArray:
        """Points in {B}, shape (B, n, 3) (B = 1 when p is None)."""
        if self.e is None or p is None:
            return self.f[None, :, :]
        b: FloatArray = np.einsum("nij,bj->bni", self.e, p) + self.f
        return b

    def predict(self, r: FloatArray, t: FloatArray, p: FloatArray | None) -> tuple[FloatArray, FloatArray]:
        """(prediction in {L}, R·b) both (B, n, 3)."""
        b = self.base_points(p)
        u: FloatArray = np.einsum("bij,bnj->bni", r, b)
        return u + t[:, None, :], u

    def jacobian(self, r: FloatArray, u: FloatArray) -> FloatArray:
        """d prediction / d parameters, shape (B, n, 3, k)."""
        bsz, n = u.shape[0], u.shape[1]
        j = np.zeros((bsz, n, 3, self.k))
        j[..., 0:3] = -skew(u)
        j[..., 3:6] = np.eye(3)
        if self.e is not None:
            j[..., 6:9] = np.einsum("bij,njk->bnik", r, self.e)
        return j


@dataclass(frozen=True)
class GNResult:
    r: FloatArray  # (B, 3, 3)
    t: FloatArray  # (B, 3)
    p: FloatArray | None  # (B, 3)
    residuals: FloatArray  # (B, n, 3) measured − predicted, mm
    jacobian: FloatArray  # (B, n, 3, k)
    normal: FloatArray  # (B, k, k) Jᵀ W J over the used points
    cost: FloatArray  # (B,) Σ rᵀ W r over the used points
    iterations: int
    converged: bool


def normal_equations(
    j: FloatArray, w: FloatArray, res: FloatArray, mask: FloatArray | None
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """H = Σ Jᵀ W J, g = Σ Jᵀ W r, cost = Σ rᵀ W r over points with mask 1."""
    wj = w @ j  # (B, n, 3, k)
    wr = np.einsum("...ij,...j->...i", w, res)  # (B, n, 3)
    if mask is not None:
        wj = wj * mask[None, :, None, None]
        wr = wr * mask[None, :, None]
    bsz, n, _, k = j.shape
    jf = j.reshape(bsz, n * 3, k)
    h = np.swapaxes(jf, 1, 2) @ wj.reshape(bsz, n * 3, k)
    g = np.einsum("bmk,bm->bk", jf, wr.reshape(bsz, n * 3))
    cost = np.einsum("bni,bni->b", res, wr)
    return h, g, cost


def solve_scaled(h: FloatArray, g: FloatArray) -> FloatArray:
    """Solve H δ = g with Jacobi scaling (rad and mm columns differ by the lever arm²)."""
    d = np.sqrt(np.clip(np.einsum("bii->bi", h), 1e-300, None))
    hs = h / d[:, :, None] / d[:, None, :]
    try:
        z = np.linalg.solve(hs, (g / d)[..., None])[..., 0]
    except np.linalg.LinAlgError as exc:
        # e.g. the outlier test left a subset whose orientations do not determine the TCP
        raise DegenerateGeometryError("singular normal equations: the points used do not "
                                      "determine every parameter") from exc
    out: FloatArray = z / d
    return out


def inverse_scaled(h: FloatArray, *, what: str = "fit") -> FloatArray:
    """H⁻¹ with Jacobi scaling; a singular H is a degenerate geometry."""
    d = np.sqrt(np.clip(np.einsum("...ii->...i", h), 1e-300, None))
    hs = h / d[..., :, None] / d[..., None, :]
    cond = np.linalg.cond(hs)
    if np.any(~np.isfinite(cond)) or np.any(cond > 1e12):
        raise DegenerateGeometryError(
            f"{what}: the normal matrix is singular (condition number {float(np.max(cond)):.3g}); "
            "the points do not determine the unknowns"
        )
    inv: FloatArray = np.linalg.inv(hs) / d[..., :, None] / d[..., None, :]
    return inv


def gauss_newton(
    model: Model,
    y: FloatArray,
    w: FloatArray,
    r0: FloatArray,
    t0: FloatArray,
    p0: FloatArray | None = None,
    *,
    mask: FloatArray | None = None,
    max_iter: int = 30,
    tol: float = 1e-11,
) -> GNResult:
    """Weighted Gauss-Newton from (r0, t0, p0). y (B, n, 3); w (n, 3, 3) or (B, n, 3, 3)."""
    r = np.array(r0, dtype=np.float64)
    t = np.array(t0, dtype=np.float64)
    p = None if p0 is None else np.array(p0, dtype=np.float64)
    scale = max(float(np.abs(model.f).max()), 1.0)
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        pred, u = model.predict(r, t, p)
        res = y - pred
        j = model.jacobian(r, u)
        h, g, _ = normal_equations(j, w, res, mask)
        delta = solve_scaled(h, g)
        r = exp_so3(delta[:, 0:3]) @ r
        t = t + delta[:, 3:6]
        if p is not None:
            p = p + delta[:, 6:9]
        step = np.abs(delta[:, 0:3]).max() * scale + np.abs(delta[:, 3:]).max()
        if step < tol * scale:
            converged = True
            break
    pred, u = model.predict(r, t, p)
    res = y - pred
    j = model.jacobian(r, u)
    h, _, cost = normal_equations(j, w, res, mask)
    return GNResult(r, t, p, res, j, h, cost, it, converged)
