"""Uncertainty budget: what the robot's own kinematic errors do to the calibrated base and TCP.

The calibration fits the *nominal* flange poses the controller reports to the *true* reflector
positions the tracker sees. An uncalibrated arm's joint zero offsets and link-length errors
(absolute positioning errors of a few tenths of a millimetre) are not random per pose: they are
partly absorbed into the fitted base pose and TCP. The tracker-noise covariance cannot show
that, so a fit that only reports it is over-confident against the robot's real mounting.

This module propagates a prior on the robot's kinematic errors (type B, from the maker's
accuracy figures or experience) linearly through the weighted least-squares fit, and then
checks that prior and the tracker noise model against the fit's residuals (:func:`self_check`,
docs/solver.md): each term is scaled by the variance scale the residuals give it, with that
scale's own degrees of freedom. The propagation:

    δparams = G S ε,   G = (Jᵀ W J)⁻¹ Jᵀ W,   ε ~ N(0, I),

with J the joint model's Jacobian over (δθ rad, t mm, p mm) at the estimate (the same model as
:mod:`robcal.procedure.design.information`), W the fit's weights, and S the sensitivity of the tracker
points at the measured joint configurations to each geometric error parameter at its 1σ size
(joint zero offsets, link-vector shifts, axis tilts: the error vector of
:meth:`robcal.kinematics.Kinematics.with_errors`, each entry displaced alone). The kinematic
contribution to the covariance is ``(G S)(G S)ᵀ``, added to the tracker-noise covariance —
deterministic, no sampling.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.errors import DegenerateGeometryError
from robcal.geometry import skew
from robcal.kinematics import Kinematics
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver import TrackerNoise
from robcal.solver.identify import fk_batch


@dataclass(frozen=True)
class KinematicPrior:
    """1σ of the robot's geometric errors: joint zero offsets (deg), link vectors (mm per axis),
    joint axis tilts (deg)."""

    joint_offset_sigma_deg: float
    link_error_sigma_mm: float
    axis_tilt_sigma_deg: float = 0.0


@dataclass(frozen=True)
class KinematicBudget:
    """The linear propagation of the kinematic prior through the fit, per fitted point i:
    ``jacobian`` (n, 3, 9) of the joint model, ``weights`` W_i (n, 3, 3) of the fit,
    ``sensitivity`` (n, 3, m): the tracker-frame displacement of point i for each of the m error
    parameters at its 1σ, and ``covariance`` (9×9) = (G S)(G S)ᵀ with G = (Jᵀ W J)⁻¹ Jᵀ W."""

    jacobian: np.ndarray
    weights: np.ndarray
    sensitivity: np.ndarray
    covariance: np.ndarray


def kinematic_budget(arm: Kinematics, joints_rad: np.ndarray, tracker_from_base: np.ndarray,
                     tcp_mm: np.ndarray, tracker_points_mm: np.ndarray,
                     noise: TrackerNoise | None, prior: KinematicPrior) -> KinematicBudget:
    """The kinematic prior's sensitivities and its 9×9 covariance over (δθ rad, t mm, tcp mm)
    (linearised; O(n·m) memory: the weights are block-diagonal, one 3×3 per point). ``arm``: the
    nominal arm of ``[robot].model`` the errors perturb."""
    nom = arm
    q = np.asarray(joints_rad, dtype=float)
    if q.ndim != 2 or q.shape[0] == 0:
        raise DegenerateGeometryError("kinematic budget ([solver.robot_errors]): no points with joints to "
                                      "propagate the robot's errors through")
    r = np.asarray(tracker_from_base, dtype=float)[:3, :3]
    p = np.asarray(tcp_mm, dtype=float)
    flanges = [nom.fk(qi) for qi in q]
    n = len(flanges)
    jac = np.zeros((n, 3, 9))
    for i, f in enumerate(flanges):
        b = f.rotation @ p + f.translation_mm
        jac[i] = np.hstack([-skew(r @ b), np.eye(3), r @ f.rotation])
    if noise is None:
        w = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    else:
        w = np.linalg.inv(noise.covariance(np.asarray(tracker_points_mm, dtype=float)))
    wj = w @ jac  # (n, 3, 9)
    h = np.einsum("nak,nal->kl", jac, wj)
    _require_determined(h, q)
    nominal_pts = np.array([f.apply(p) for f in flanges])
    j = nom.n_joints
    # 1σ of every entry of the error vector, in its units (rad, mm, rad)
    sigmas = np.array([np.radians(prior.joint_offset_sigma_deg)] * j
                      + [prior.link_error_sigma_mm] * (3 * (j + 1))
                      + [np.radians(prior.axis_tilt_sigma_deg)] * (2 * j))
    columns = []
    for k, sigma in enumerate(sigmas):
        if sigma == 0.0:
            continue
        errors = np.zeros(nom.n_error_parameters)
        errors[k] = sigma
        rf, pf = fk_batch(nom.with_errors(errors), q)  # every point's flange at once
        moved = rf @ p + pf
        columns.append((moved - nominal_pts) @ r.T)
    sens = np.stack(columns, axis=-1) if columns else np.zeros((n, 3, 0))
    gs = np.linalg.solve(h, np.einsum("nak,nam->km", wj, sens))  # (9, m): the fit's response
    return KinematicBudget(jac, w, sens, gs @ gs.T)


#: the budget's fit parameters, in the order of its 9×9 covariance
PARAMETERS = ("base rotation x", "base rotation y", "base rotation z", "base translation x",
              "base translation y", "base translation z", "TCP x", "TCP y", "TCP z")
#: an eigenvalue of the diagonally scaled JᵀWJ below this fraction of the largest is a direction the
#: joints do not determine: degenerate sets give ~1e-16, the weakest real plans ~1e-7
RANK_RTOL = 1e-10


def _require_determined(h: np.ndarray, q: np.ndarray) -> None:
    """Refuse joints whose nominal poses leave part of (base rotation, translation, TCP) open:
    the budget's G = (JᵀWJ)⁻¹JᵀW does not exist then. A pseudo-inverse would be wrong: it would
    report no uncertainty along the directions nothing determines. Units differ (rad, mm), so the
    rank is taken of the matrix scaled to a unit diagonal."""
    d = np.sqrt(np.clip(np.diag(h), 0.0, None))
    scale = np.where(d > 0, d, 1.0)
    ev, vec = np.linalg.eigh(h / np.outer(scale, scale))
    open_dirs = ev <= RANK_RTOL * max(float(ev[-1]), 0.0)
    rank = int(np.count_nonzero(~open_dirs))
    if rank == h.shape[0]:
        return
    share = (vec[:, open_dirs] ** 2).sum(axis=1)  # how much of each parameter lies in the open part
    names = [name for name, s in zip(PARAMETERS, share, strict=True) if s > 0.05]
    n = q.shape[0]
    k = len(np.unique(np.round(q, 9), axis=0))
    raise DegenerateGeometryError(
        f"kinematic budget ([solver.robot_errors]): the joints of the {n} points ({k} distinct joint "
        f"configuration{'s' if k != 1 else ''}) do not determine what the fit estimates (rank {rank} of "
        f"9; left open: {', '.join(names)}); the budget needs the joints each point was measured at "
        "(does the controller report them?), at three or more configurations that differ in orientation")


# ---- the budget checks itself against the residuals --------------------------------------------

#: level of the self-check's two tests (noise model, kinematic prior)
SELF_CHECK_ALPHA = 0.05
#: below this many effective degrees of freedom a scale estimated from the data is too uncertain
#: to claim a coverage probability with
MIN_DOF_FOR_COVERAGE = 3.0


@dataclass(frozen=True)
class ScaleTest:
    """One variance scale of the budget tested against the residuals: the stated model has
    scale 1; ``estimate`` is the maximum-likelihood scale of the variance (σ_true/σ_stated =
    √estimate), ``interval`` its 95 % likelihood interval, ``dof`` its effective degrees of
    freedom (2·estimate²/var), ``p_value`` of the likelihood-ratio test of scale 1 (χ²₁),
    ``used`` the scale applied to the term."""

    name: str
    estimate: float
    interval: tuple[float, float]
    dof: float
    p_value: float
    rejected: bool
    used: float
    used_dof: float

    def as_dict(self) -> dict[str, Any]:
        return {"estimate": self.estimate, "sigma_ratio": float(np.sqrt(max(self.estimate, 0.0))),
                "interval_95": list(self.interval), "dof": self.dof, "p_value": self.p_value,
                "rejected": self.rejected, "scale_used": self.used,
                "dof_used": None if not np.isfinite(self.used_dof) else self.used_dof}


@dataclass(frozen=True)
class SelfCheck:
    """What the residuals say about the budget (docs/solver.md, "The budget checks itself").

    ``noise``: the tracker-noise model's variance scale a; ``prior``: the kinematic prior's
    variance scale b. ``covariance`` = a_used · C_fit + b_used · C_kinematic. ``dof_eff``
    (Welch-Satterthwaite over the two scaled terms, weighted by their share of the 9-parameter
    covariance), ``k`` = t₀.₉₇₅(dof_eff), ``region_d2_95`` = 9·F₀.₉₅(9, dof_eff) (χ²₉ when dof_eff is
    inf): the 95 % region is d² ≤ region_d2_95. ``coverage_claimed`` is False when a scale had
    to be estimated from fewer than MIN_DOF_FOR_COVERAGE degrees of freedom."""

    alpha: float
    dof_residuals: int
    dof_noise_only: int
    expected_cost: float
    observed_cost: float
    noise: ScaleTest
    prior: ScaleTest
    covariance: np.ndarray
    dof_eff: float
    k: float
    region_d2_95: float
    coverage_claimed: bool
    verdict: str

    def as_dict(self) -> dict[str, Any]:
        return {"alpha": self.alpha, "dof_residuals": self.dof_residuals,
                "dof_outside_prior": self.dof_noise_only,
                "expected_weighted_cost": self.expected_cost, "observed_weighted_cost": self.observed_cost,
                "noise": self.noise.as_dict(), "robot_prior": self.prior.as_dict(),
                "dof_eff": None if not np.isfinite(self.dof_eff) else self.dof_eff, "k": self.k,
                "region_d2_95": self.region_d2_95, "coverage_claimed": self.coverage_claimed,
                "verdict": self.verdict}


def _whiten(w: np.ndarray) -> np.ndarray:
    """Per point C_iᵀ with C_i C_iᵀ = W_i, so |C_iᵀ r|² = rᵀ W_i r."""
    return np.swapaxes(np.linalg.cholesky(w), -1, -2)


def self_check(budget: KinematicBudget, residuals_mm: np.ndarray, cov_fit_unit: np.ndarray, *,
               noise_known: bool, alpha: float = SELF_CHECK_ALPHA) -> SelfCheck:
    """Test the budget (noise model + kinematic prior) against the fit's residuals and scale
    what the data reject. ``residuals_mm`` (n, 3) of the points the fit used, in the budget's
    order; ``cov_fit_unit`` the fit's 9×9 covariance for the stated noise (H⁻¹; without a noise
    model, for unit variance).

    In the whitened space z = Wʰ r the residuals are z = P (ξ + A ε), ξ ~ N(0, a I) the noise,
    A = Wʰ S the prior's sensitivities, ε ~ N(0, b I), P the projection the fit leaves. With
    B = P A = U Λ Vᵀ, the components u = Uᵀ z have variances a + b λ_k², the rest of z (the
    residual directions no prior error reaches) has variance a alone: that separates the two.
    """
    from scipy import optimize

    from robcal.solver.distributions import chi2_ppf, chi2_sf

    ct = _whiten(budget.weights)
    n = ct.shape[0]
    n_par = budget.jacobian.shape[-1]  # 9 (base + TCP); more for the identification's own check
    jw = np.einsum("nab,nbk->nak", ct, budget.jacobian).reshape(3 * n, n_par)
    aw = np.einsum("nab,nbm->nam", ct, budget.sensitivity).reshape(3 * n, -1)
    z = np.einsum("nab,nb->na", ct, np.asarray(residuals_mm, dtype=float)).ravel()
    q, _ = np.linalg.qr(jw)
    z = z - q @ (q.T @ z)
    bmat = aw - q @ (q.T @ aw)
    dof = 3 * n - n_par
    if bmat.shape[1]:
        u, lam, _ = np.linalg.svd(bmat, full_matrices=False)
        keep = lam > 1e-6 * max(float(lam.max()), 1e-300)
        u, lam = u[:, keep], lam[keep]
    else:
        u, lam = np.zeros((3 * n, 0)), np.zeros(0)
    comp = u.T @ z
    lam2 = lam**2
    cost = float(z @ z)
    c_perp = max(cost - float(comp @ comp), 0.0)
    d_perp = dof - lam.size

    comp2 = comp**2  # nll runs some 300 times per check (Nelder-Mead)

    def nll(a: float, b: float) -> float:
        v = a + b * lam2
        return 0.5 * float(np.sum(np.log(v) + comp2 / v) + d_perp * np.log(a) + c_perp / a)

    def fit(a_fixed: float | None, b_fixed: float | None) -> tuple[float, float, float]:
        """Maximum likelihood over the scales not fixed: (a, b, −log L)."""
        if a_fixed is not None and b_fixed is not None:
            return a_fixed, b_fixed, nll(a_fixed, b_fixed)
        if a_fixed is None and b_fixed is None:
            best = None
            a0 = np.log(max(cost / max(dof, 1), 1e-12))
            for x0 in ([a0, -3.0], [a0, 0.0], [0.0, 3.0]):
                res = optimize.minimize(lambda x: nll(float(np.exp(x[0])), float(np.exp(x[1]))), x0,
                                        method="Nelder-Mead",
                                        options={"xatol": 1e-8, "fatol": 1e-10, "maxiter": 4000})
                if best is None or res.fun < best.fun:
                    best = res
            assert best is not None
            return float(np.exp(best.x[0])), float(np.exp(best.x[1])), float(best.fun)

        def one(x: float) -> float:
            return nll(float(np.exp(x)), b_fixed) if a_fixed is None else nll(a_fixed, float(np.exp(x)))  # type: ignore[arg-type]

        res = optimize.minimize_scalar(one, bounds=(-30.0, 20.0), method="bounded",
                                       options={"xatol": 1e-9})
        v = float(np.exp(res.x))
        return (v, b_fixed, float(res.fun)) if a_fixed is None else (a_fixed, v, float(res.fun))  # type: ignore[return-value]

    def info(a: float, b: float) -> np.ndarray:
        """Fisher information of (a, b)."""
        v = a + b * lam2
        return 0.5 * np.array([[np.sum(1 / v**2) + d_perp / a**2, np.sum(lam2 / v**2)],
                               [np.sum(lam2 / v**2), np.sum(lam2**2 / v**2)]])

    def interval(est: float, nu: float) -> tuple[float, float]:
        """95 % interval of a variance scale with ν degrees of freedom (est·ν/χ²_ν)."""
        if not (nu > 1e-3 and est > 0):
            return (0.0, float("inf"))
        if not np.isfinite(nu):
            return (est, est)
        lo_q, hi_q = chi2_ppf(0.975, nu), chi2_ppf(0.025, nu)
        return (est * nu / lo_q if lo_q > 0 else 0.0, est * nu / hi_q if hi_q > 0 else float("inf"))

    have_prior = lam.size > 0
    bfix = None if have_prior else 0.0
    a_hat, b_hat, l_full = fit(None, bfix)
    # likelihood-ratio tests (χ²₁) of the stated scales, the other scale free
    def lr_p(nll_restricted: float) -> float:
        return chi2_sf(max(2 * (nll_restricted - l_full), 0.0), 1)

    p_noise = lr_p(fit(1.0, bfix)[2]) if noise_known else float("nan")
    p_prior = lr_p(fit(None, 1.0)[2]) if have_prior else float("nan")
    rej_noise = (not noise_known) or p_noise < alpha
    rej_prior = have_prior and p_prior < alpha
    # The scales used are always the data's (maximum likelihood, both at once), whatever the
    # tests say: with the few effective degrees of freedom a run gives the kinematic scale, a
    # pretest ("keep the prior unless rejected") misses a 2× arm often enough to under-cover
    # (docs/solver.md); the estimate with its own degrees of freedom (F / Student t) does not.
    a_use, b_use = a_hat, b_hat
    if have_prior:
        # at the boundary (the residuals show no kinematic error at all) the estimate and its
        # dof both go to 0, which would drop the term: floor it at 2 standard deviations of the
        # estimate around 0 (what the data cannot tell from 0)
        b_use = max(b_hat, 2.0 / np.sqrt(info(a_hat, 0.0)[1, 1]))
    fi = info(a_use, b_use if have_prior else 0.0)
    cov_s = np.linalg.pinv(fi) if have_prior else np.diag([1.0 / fi[0, 0], np.inf])
    var_a, var_b = float(cov_s[0, 0]), float(cov_s[1, 1])
    nu_a = 2 * a_use**2 / var_a
    nu_b = 2 * b_use**2 / var_b if have_prior else np.inf
    cov_hat = (np.linalg.pinv(info(a_hat, b_hat)) if have_prior
               else np.diag([1 / info(a_hat, 0.0)[0, 0], np.inf]))
    nu_a_hat = float(2 * a_hat**2 / cov_hat[0, 0])
    nu_b_hat = float(2 * b_hat**2 / cov_hat[1, 1]) if have_prior else 0.0
    noise_t = ScaleTest("noise", a_hat, interval(a_hat, nu_a_hat), nu_a_hat, p_noise, bool(rej_noise),
                        float(a_use), float(nu_a))
    prior_t = ScaleTest("prior", b_hat, interval(b_hat, nu_b_hat), nu_b_hat, p_prior, bool(rej_prior),
                        float(b_use), float(nu_b))
    reg = scaled_region(cov_fit_unit, budget.covariance, noise_t, prior_t)
    total, dof_eff, k = reg.covariance, reg.dof_eff, reg.k
    region, claimed = reg.region_d2_95, reg.coverage_claimed
    expected = float(dof + np.sum(lam2))
    verdict = _verdict(noise_t, prior_t, noise_known, have_prior, claimed, dof_eff)
    return SelfCheck(alpha, dof, int(d_perp), expected, cost, noise_t, prior_t, total, dof_eff, k,
                     region, claimed, verdict)


@dataclass(frozen=True)
class ScaledRegion:
    """A covariance built from two terms with the scales a self-check estimated
    (:func:`scaled_region`): ``covariance`` = a · C_fit + b · C_prior, its effective degrees of
    freedom, the coverage factor k = t₀.₉₇₅(ν_eff), the 95 % region d² ≤ ``region_d2_95`` =
    p·F₀.₉₅(p, ν_eff) over its p parameters, and whether a coverage probability is claimed."""

    covariance: np.ndarray
    dof_eff: float
    k: float
    region_d2_95: float
    coverage_claimed: bool

    def as_dict(self) -> dict[str, Any]:
        return {"dof_eff": None if not np.isfinite(self.dof_eff) else self.dof_eff, "k": self.k,
                "region_d2_95": self.region_d2_95, "coverage_claimed": self.coverage_claimed}


def scaled_region(cov_fit_unit: np.ndarray, cov_prior: np.ndarray, noise: ScaleTest,
                  prior: ScaleTest) -> ScaledRegion:
    """a · C_fit + b · C_prior with the scales (and their degrees of freedom) of a self-check's
    two tests (``noise.used``/``used_dof``, ``prior.used``/``used_dof``), the Welch-Satterthwaite
    ν_eff of the sum, k and the 95 % region: :func:`scaled_terms` with these two terms.
    :func:`self_check` makes the headline covariance with it."""
    return scaled_terms([(cov_fit_unit, noise), (cov_prior, prior)])


def scaled_terms(terms: list[tuple[np.ndarray, ScaleTest]]) -> ScaledRegion:
    """Σ scale_i · C_i over terms (C_i, the :class:`ScaleTest` whose ``used`` scale and
    ``used_dof`` apply to it), the Welch-Satterthwaite ν_eff of the sum, k = t₀.₉₇₅(ν_eff) and the
    95 % region p·F₀.₉₅(p, ν_eff) over its p parameters; no coverage claimed below
    MIN_DOF_FOR_COVERAGE. The first term is the fit's (a zero-dof fit term with any share
    makes ν_eff 0); the kinematic identification combines its terms the same way."""
    from robcal.solver.distributions import chi2_ppf, f_ppf, t_ppf

    scaled = [t.used * np.asarray(c, dtype=float) for c, t in terms]
    total = scaled[0]
    for c in scaled[1:]:
        total = total + c
    m = total.shape[0]
    # Welch-Satterthwaite for the region: in the space whitened by the total covariance, the
    # fractions f of the m dimensions' variance that each scaled term carries give
    # d² ≈ χ²_m / Σ f_i·χ²_νi/νi, i.e. m·F(m, ν_eff) with ν_eff = 1 / Σ f_i²/νi.
    tinv = np.linalg.pinv(total, hermitian=True)
    fs = [float(np.trace(tinv @ c)) / m for c in scaled]
    nus = [t.used_dof for _, t in terms]
    denom = 0.0
    for f, nu in zip(fs, nus, strict=True):
        denom = denom + (f**2 / nu if np.isfinite(nu) and nu > 0 else 0.0)
    if any(nu <= 0 and f > (0.0 if i == 0 else 1e-12) for i, (f, nu) in enumerate(zip(fs, nus, strict=True))):
        denom = np.inf
    dof_eff = float(1.0 / denom) if denom > 0 else float("inf")
    if np.isfinite(dof_eff):
        k = t_ppf(0.975, max(dof_eff, 1.0))
        region = m * f_ppf(0.95, m, max(dof_eff, 1.0))
    else:
        k = 2.0
        region = chi2_ppf(0.95, m)
    claimed = not (np.isfinite(dof_eff) and dof_eff < MIN_DOF_FOR_COVERAGE)
    return ScaledRegion(total, dof_eff, k, region, claimed)


def propagated(jacobian: np.ndarray, weights: np.ndarray, sensitivity: np.ndarray) -> KinematicBudget:
    """A :class:`KinematicBudget` of any weighted least-squares fit: ``sensitivity`` (n, 3, m)
    propagated through the fit of ``jacobian`` (n, 3, p) with ``weights`` (n, 3, 3): covariance
    (G S)(G S)ᵀ, G = (Jᵀ W J)⁻¹ Jᵀ W."""
    wj = weights @ jacobian
    h = np.einsum("nak,nal->kl", jacobian, wj)
    gs = np.linalg.solve(h, np.einsum("nak,nam->km", wj, sensitivity))
    return KinematicBudget(jacobian, weights, sensitivity, gs @ gs.T)


def _verdict(noise: ScaleTest, prior: ScaleTest, noise_known: bool, have_prior: bool, claimed: bool,
             dof_eff: float) -> str:
    """One sentence for the terminal and the report: each test, then the scales used."""
    parts = []
    if not noise_known:
        parts.append(f"no noise model given: the noise variance is estimated from the residuals "
                     f"({noise.estimate:.3g} mm², {noise.dof:.0f} dof)")
    else:
        what = "DISAGREES with" if noise.rejected else "agrees with"
        parts.append(f"the tracker noise model {what} the residuals (σ × {np.sqrt(noise.estimate):.2f}, "
                     f"p = {noise.p_value:.2g})")
    if not have_prior:
        parts.append("the kinematic prior leaves no trace in the residuals (not checkable)")
    elif prior.rejected:
        big = "LARGER" if prior.estimate > 1 else "SMALLER"
        parts.append(f"the arm's errors are {big} than [solver.robot_errors] states (σ × "
                     f"{np.sqrt(prior.estimate):.2f}, p = {prior.p_value:.2g})")
    else:
        parts.append(f"the kinematic prior agrees with the residuals (σ × {np.sqrt(prior.estimate):.2f}, "
                     f"p = {prior.p_value:.2g})")
    used = f"noise variance × {noise.used:.3g}"
    if have_prior:
        used += f", prior variance × {prior.used:.3g}"
    if not claimed:
        parts.append(f"{used}, on {dof_eff:.1f} effective degrees of freedom: NO coverage probability is "
                     "claimed for this uncertainty")
    elif np.isfinite(dof_eff):
        parts.append(f"{used} as estimated from the residuals ({dof_eff:.1f} effective dof)")
    return "; ".join(parts)


def describe(prior: KinematicPrior) -> dict[str, Any]:
    return {"joint_offset_sigma_deg": prior.joint_offset_sigma_deg,
            "link_error_sigma_mm": prior.link_error_sigma_mm,
            "axis_tilt_sigma_deg": prior.axis_tilt_sigma_deg}


# ---- the run's budget and its check (outputs.result, outputs.kinematics) ----------------------

def budget_self_check(cfg: RunConfig, points: list[MeasuredPoint], cal: Any,
                      noise: TrackerNoise | None,
                      arm: Kinematics) -> tuple[KinematicBudget, SelfCheck | None]:
    """The kinematic budget of the base + TCP fit and its self-check against the joint fit's
    residuals (None for a sequential method: only the joint fit has the budget's model).
    ``arm``: the nominal arm of ``[robot].model`` (the session's, handed down)."""
    prior = cfg.solver.robot_errors
    assert prior is not None and cfg.robot.model is not None
    idx = [i for i, p in enumerate(points) if p.phase != "verify"]
    budget = kinematic_budget(
        arm, np.array([points[i].joints_rad for i in idx]), cal.tracker_from_base,
        cal.tcp_mm, np.array([points[i].tracker_mm for i in idx]), noise,
        KinematicPrior(prior.joint_offset_sigma_deg, prior.link_error_sigma_mm,
                       prior.axis_tilt_sigma_deg))
    if cal.joint is None:
        return budget, None
    # the budget checks itself against the residuals of the joint fit (the points it used)
    used = np.asarray(cal.joint.used, dtype=bool)
    sub = type(budget)(budget.jacobian[used], budget.weights[used], budget.sensitivity[used],
                       _kin_cov_of(budget, used))
    cov_fit = np.asarray(cal.covariance, dtype=float)
    unit = cov_fit if noise is not None else cov_fit / max(cal.joint.variance_factor, 1e-300)
    return budget, self_check(sub, np.asarray(cal.joint.residuals_mm)[used], unit,
                              noise_known=noise is not None)


def _kin_cov_of(budget: Any, used: np.ndarray) -> np.ndarray:
    """The kinematic covariance of the fit on the ``used`` points only (as the fit made it)."""
    if used.all():
        return np.asarray(budget.covariance)
    wj = budget.weights[used] @ budget.jacobian[used]
    h = np.einsum("nak,nal->kl", budget.jacobian[used], wj)
    gs = np.linalg.solve(h, np.einsum("nak,nam->km", wj, budget.sensitivity[used]))
    out: np.ndarray = gs @ gs.T
    return out
