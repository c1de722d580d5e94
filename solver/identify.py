"""Kinematic identification: the arm's geometric errors jointly with the base pose and the TCP.

Why one module of ~610 lines: one estimator. The observability analysis, the Gauss-Newton loop
with its outlier snooping, the covariance and the re-expression of a truth are its parts and
are tested together; the error parametrisation it fits (names, priors, batched forward
kinematics, Jacobians) is :mod:`robcal.solver.error_model`.

The model extends the joint adjustment (:mod:`robcal.solver.joint`): tracker point i is

    y_i = R · FK(q_i; x) · p + t

with (R, t) = tracker_from_base, p the TCP (mm, flange frame), q_i the recorded joints and x the
arm's geometric errors in the parametrisation of :meth:`robcal.kinematics.Kinematics.with_errors`
(joint zero offsets rad, link-vector shifts mm, two axis tilts rad per joint; the uncertainty
budget and the simulated arm use the same vector). That vector is redundant by construction
(e.g. the first origin's shift is a base translation, the tool shift a TCP shift, a shift along
two parallel axes is one shift), so the parameters are chosen from the data, observability first:

1. The whitened Jacobian A (rows Lᵀ J with W = L Lᵀ the tracker's polar-noise weights) is
   evaluated at the base + TCP fit on the nominal arm. The kinematic columns are scaled by their
   prior σ (so a column's squared norm is information in units of 1/prior variance) and the base
   and TCP columns, which are always estimated, are projected out.
2. A parameter is *redundant* when the base, the TCP and the parameters before it in the
   vector's order (joint offsets, link shifts, tilts: so a redundant set keeps its most
   meaningful member, e.g. the A2 zero offset rather than an A1 tilt) reproduce its column to
   ``structural_rtol`` of the largest column (Gram-Schmidt): no pose set identifies it. Of the
   rest, QR with column pivoting picks greedily; |R_jj|² is the information parameter j adds to
   those already chosen, in prior units, and a parameter is *poorly observed* when
   |R_jj|² < ``info_threshold`` (the data would tell less than the
   prior does, scaled: with the default 10 an identified parameter's conditional σ is at most
   prior σ / √10 ≈ 0.32 prior σ). Both are fixed to nominal (zero error) and reported by name;
   the right singular vectors of the small singular values name the unidentifiable combinations.
3. Weighted Gauss-Newton over (δθ, δt, δp, x_identified) with the gross-error test of
   :mod:`robcal.solver.outliers` (data snooping on normalised residuals), the Jacobian of the
   kinematic part by central differences of the batched forward kinematics.
4. Covariances: the fit's own (noise: (Aᵀ A)⁻¹, scaled by the variance factor when the noise is
   unknown or when the residuals reject the stated noise model, χ² at :data:`NOISE_CHECK_ALPHA`)
   and that of the fixed parameters' prior propagated through the fit (G diag(σ_fixed²) Gᵀ
   with G = (Aᵀ A)⁻¹ Aᵀ A_fixed), split by why a parameter is fixed:
   - the *poorly observed* ones are real, unestimated errors: their budget is always part of
     the uncertainty (:attr:`Identification.covariance_model_frame` = fit + that budget);
   - the *redundant* ones only rename the frames: a first-origin shift or a first-joint zero
     offset moves the identified base by exactly that much, a tool shift the TCP. The identified
     base is the base frame *of the identified model* (the frame that model and the arm's
     motion define, the one a controller loaded with it works in); the redundant entries' budget
     (:attr:`Identification.covariance` includes it) says how far that frame can be
     from the nominal first joint's, e.g. the mechanical foot. :func:`reexpress` gives any arm's
     truth in the identified model's terms, so the two can be compared.

The condition number and the Borm-Menq observability index O₁ = (σ₁···σ_k)^(1/k) / √m are those
of the whitened, scaled Jacobian of the identified parameters (base rotation scaled by 1 mrad,
translations and TCP by 1 mm, kinematics by their prior σ), m = 3 × the points used.

Elastic deflection (gravity, payload) and thermal growth are not in the model: they appear in
the residuals as pose-dependent (elastic: correlated with the gravity torque on A2/A3) or
time-dependent (thermal: drift along the measurement order) structure, which the self-check
of the budget and the verification points see as a variance larger than the noise model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.geometry import Pose, exp_so3
from robcal.kinematics import Kinematics
from robcal.solver._arrays import BoolArray, FloatArray, readonly
from robcal.solver._gn import GNResult
from robcal.solver.distributions import chi2_sf
from robcal.solver.error_model import (
    ErrorChain,
    PointModel,
    design_jacobian,
    fk_batch,
    parameter_kinds,
    parameter_names,
    prior_sigmas,
)
from robcal.solver.joint import JointFit, adjust_joint
from robcal.solver.noise import TrackerNoise, weights_from_covariance
from robcal.solver.outliers import DEFAULT_ALPHA, OutlierTest, snoop
from robcal.solver.uncertainty import Uncertainty, uncertainty_from_covariance

_Chain = ErrorChain  # the name tests know

__all__ = ["Identification", "Observability", "Reexpressed", "analyse", "corrected_target",
           "design_jacobian", "fk_batch", "identify", "parameter_kinds", "parameter_names",
           "prior_sigmas", "reexpress"]

#: default threshold on a parameter's conditional information in prior units (see module doc)
INFO_THRESHOLD = 10.0
#: the stated noise is scaled by the variance factor when the residuals reject it at this level
NOISE_CHECK_ALPHA = 0.01
#: relative size of |R_jj| below which a parameter is structurally redundant
STRUCTURAL_RTOL = 1e-7
#: scales of the always-estimated parameters for the condition number: rad, mm, mm
_BASE_SCALES = np.array([1e-3] * 3 + [1.0] * 3 + [1.0] * 3)


@dataclass(frozen=True)
class Reexpressed:
    """An arm's truth in the identified model's terms (:func:`reexpress`)."""

    tracker_from_base: Pose  # the identified model's base frame, tracker frame (mm)
    tcp_mm: FloatArray  # the TCP in the identified model's flange frame (mm)
    errors: FloatArray  # with_errors vector, the redundant entries 0
    rms_mm: float  # how well the re-expressed model reproduces the arm (0 when it can)


def _independent(prob: PointModel, tracker_from_base: Pose, tcp_mm: FloatArray, cols: list[int]) -> list[int]:
    """``cols`` less the entries that the base, the TCP and the columns before them reproduce
    (Gram-Schmidt on unit columns, in the vector's order, as :func:`analyse` keeps them)."""
    _, j = prob.jacobian(tracker_from_base.rotation, np.zeros(len(prob.kinds)), tcp_mm, cols)
    a = j.reshape(-1, j.shape[-1])
    a = a / np.maximum(np.linalg.norm(a, axis=0), 1e-300)
    basis, _ = np.linalg.qr(a[:, :9])
    keep = []
    for c, col in enumerate(cols):
        v = a[:, 9 + c] - basis @ (basis.T @ a[:, 9 + c])
        nv = float(np.linalg.norm(v))
        if nv > 1e-6:
            keep.append(col)
            basis = np.column_stack([basis, v / nv])
    return keep


def reexpress(nominal: Kinematics, arm: Kinematics, tracker_from_base: Pose, tcp_mm: ArrayLike,
              redundant: Sequence[str], *, samples: int = 400, seed: int = 0) -> Reexpressed:
    """``arm`` (with ``tracker_from_base`` and ``tcp_mm``) in the parametrisation an
    identification uses: the entries in ``redundant`` zero, their effect absorbed into the base,
    the TCP and the other entries (e.g. a first-joint zero offset δ₁ and first-origin shift s₁
    become the base ``tracker_from_base · Trans(s₁) · O₁ · Rot(a₁, δ₁) · O₁⁻¹``).

    Found by fitting the re-parametrised model to the arm's noise-free TCP points at ``samples``
    seeded joint vectors over the whole joint range; a structurally redundant set is absorbed
    exactly (``rms_mm`` ~ 1e-12), an error the parametrisation does not have (a gear ratio)
    leaves ``rms_mm`` > 0. Entries not in ``redundant`` that are redundant all the same (e.g. an
    axis tilt the identification did not consider, its prior being 0) are absorbed likewise.
    This is how a simulated cell's truth is compared with an identification: the drawn base and
    the identified one differ by the renaming.
    """
    names = parameter_names(nominal)
    unknown = sorted(set(redundant) - set(names))
    if unknown:
        raise SolverError(f"reexpress: unknown error entries {unknown}")
    q = np.random.default_rng(seed).uniform(nominal.joint_limits_rad[:, 0], nominal.joint_limits_rad[:, 1],
                                            (samples, nominal.n_joints))
    p = np.asarray(tcp_mm, dtype=np.float64).reshape(3)
    rf, pf = fk_batch(arm, q)
    y = tracker_from_base.apply(np.einsum("nij,j->ni", rf, p) + pf)
    prob = PointModel(nominal, q)
    cols = _independent(prob, tracker_from_base, p, [i for i, nm in enumerate(names) if nm not in redundant])
    eye = np.broadcast_to(np.eye(3), (samples, 3, 3)).copy()
    res = _gauss_newton(prob, y, eye, eye, tracker_from_base.rotation,
                        tracker_from_base.translation_mm, p, np.zeros(len(names)), cols,
                        np.ones(samples, dtype=bool), max_iter=50)
    assert res.p is not None
    if not np.all(np.isfinite(res.residuals)):
        raise SolverError("reexpress: the fit diverged")
    rms = float(np.sqrt(np.mean(np.sum(res.residuals[0] ** 2, axis=1))))
    return Reexpressed(Pose(res.r[0], res.t[0]), readonly(res.p[0]), readonly(_x_of(res)), rms)


@dataclass(frozen=True)
class Observability:
    """Which error parameters the poses identify (at the linearisation point of the analysis)."""

    identified: BoolArray  # over the with_errors vector
    reason: tuple[str, ...]  # per entry: "identified", "redundant", "poorly observed", "zero prior"
    information: FloatArray  # |R_jj|² in pivot order mapped back per entry (prior units); 0 if zero prior
    combinations: tuple[dict[str, Any], ...]  # unidentifiable combinations (small singular values)
    info_threshold: float
    structural_rtol: float


@dataclass(frozen=True)
class Identification:
    """Result of :func:`identify`. Parameter vector order: δθ (rad, tracker frame), t (mm), TCP
    (mm, flange frame), then the identified error entries (``identified_names``)."""

    nominal: Kinematics
    tracker_from_base: Pose
    tcp_mm: FloatArray
    errors: FloatArray  # the full with_errors vector, fixed entries 0
    names: tuple[str, ...]
    observability: Observability
    covariance_fit: FloatArray  # (9 + k)²: tracker noise (and repeatability) only
    covariance_unidentified: FloatArray  # (9 + k)²: the fixed parameters' prior through the fit
    sensitivity_fixed: FloatArray  # (9 + k, n_fixed): d estimate / d fixed error
    prior_sigma: FloatArray  # the prior σ of every with_errors entry (rad, mm)
    covariance_poorly_observed: FloatArray  # (9 + k)²: the poorly observed entries' budget, model frame
    #: at the solution, per point: d point / d (δθ, δt, δp, identified) (n, 3, 9 + k), the fit's
    #: weights (n, 3, 3) and d point / d every fixed entry (n, 3, n_fixed; rad, mm): what a
    #: self-check of the identification's residuals needs (procedure/kinematics.py)
    jacobian: FloatArray = field(repr=False)
    weights: FloatArray = field(repr=False)
    jacobian_fixed: FloatArray = field(repr=False)
    residuals_mm: FloatArray  # (n, 3) measured − predicted, tracker frame
    used: BoolArray
    outliers: OutlierTest = field(repr=False)
    dof: int
    variance_factor: float
    noise_known: bool
    noise_p_value: float  # χ² upper tail of the weighted residuals under the stated noise (nan: none)
    noise_scale: float  # the variance factor applied to the fit covariance (1: the noise model held)
    condition_number: float
    observability_index: float
    iterations: int
    converged: bool
    start: JointFit = field(repr=False)

    @property
    def identified_names(self) -> list[str]:
        return [nm for nm, ok in zip(self.names, self.observability.identified, strict=True) if ok]

    @property
    def redundant_names(self) -> list[str]:
        """The entries no pose set identifies (absorbed into the base, the TCP or others)."""
        reason = self.observability.reason
        return [nm for nm, why in zip(self.names, reason, strict=True) if why == "redundant"]

    @property
    def fixed(self) -> dict[str, str]:
        """Every fixed parameter with the reason."""
        return {nm: why for nm, why, ok in zip(self.names, self.observability.reason,
                                                self.observability.identified, strict=True) if not ok}

    @property
    def covariance(self) -> FloatArray:
        """Fit covariance plus the fixed parameters' budget: what the truth lies inside."""
        c: FloatArray = self.covariance_fit + self.covariance_unidentified
        return c

    @property
    def covariance_model_frame(self) -> FloatArray:
        """Fit covariance plus the poorly observed entries' budget: what the truth expressed in
        the identified model's frames (:func:`reexpress`) lies inside."""
        c: FloatArray = self.covariance_fit + self.covariance_poorly_observed
        return c

    @property
    def model(self) -> Kinematics:
        """The identified arm (nominal with the identified errors)."""
        return self.nominal.with_errors(self.errors, name=f"{self.nominal.name} (identified)")

    @property
    def sigma(self) -> FloatArray:
        """1σ of every estimated parameter in the identified model's frames."""
        s: FloatArray = np.sqrt(np.clip(np.diag(self.covariance_model_frame), 0.0, None))
        return s

    def uncertainty(self, *, k: float = 2.0, nominal_frame: bool = False) -> Uncertainty:
        """Base and TCP uncertainties, in the identified model's frames or (``nominal_frame``)
        against the nominal first joint's and flange's (the redundant entries' budget added)."""
        c = self.covariance if nominal_frame else self.covariance_model_frame
        return uncertainty_from_covariance(c[:9, :9], k=k)

    @property
    def joint_offsets_deg(self) -> FloatArray:
        """Identified joint zero offsets per axis (deg): add to the controller's mastering."""
        return np.degrees(self.errors[:self.nominal.n_joints])

    @property
    def rmse_mm(self) -> float:
        r = self.residuals_mm[self.used]
        return float(np.sqrt(np.mean(np.sum(r * r, axis=1))))

    def predict(self, joints_rad: ArrayLike) -> FloatArray:
        """Tracker-frame points (n, 3) of the TCP at ``joints_rad`` by the identified model."""
        rf, pf = fk_batch(self.model, np.asarray(joints_rad, dtype=np.float64))
        b = np.einsum("nij,j->ni", rf, self.tcp_mm) + pf
        out: FloatArray = self.tracker_from_base.apply(b)
        return out

    def corrected_target(self, base_from_flange: Pose, q_seed_rad: ArrayLike | None = None) -> Pose:
        """The compensation for controllers that accept no model change: the nominal-model target
        to command so that the real (identified) arm's flange reaches ``base_from_flange``."""
        return corrected_target(self.nominal, self.model, base_from_flange, q_seed_rad)

    def as_dict(self) -> dict[str, Any]:
        n = self.nominal.n_joints
        sig = self.sigma
        ident = self.identified_names
        return {
            "tracker_from_base": {"matrix": self.tracker_from_base.matrix.tolist()},
            "tcp_mm": self.tcp_mm.tolist(),
            "sigma_rotation_rad": sig[0:3].tolist(), "sigma_translation_mm": sig[3:6].tolist(),
            "sigma_tcp_mm": sig[6:9].tolist(),
            "frames": "the identified model's: its base frame (the first joint's redundant errors absorbed) "
                      "and flange frame (the tool's); *_nominal_frame adds the budget of those renamings",
            "uncertainty": self.uncertainty().as_dict(),
            "uncertainty_nominal_frame": self.uncertainty(nominal_frame=True).as_dict(),
            "covariance_base_tcp": self.covariance_model_frame[:9, :9].tolist(),
            "covariance_base_tcp_nominal_frame": self.covariance[:9, :9].tolist(),
            # the whole model-frame covariance (rows: rotation, translation, TCP, then
            # parameter_order[9:]) and every entry's prior σ: what robcal compensate propagates
            "parameter_order": ["rot_x_rad", "rot_y_rad", "rot_z_rad", "t_x_mm", "t_y_mm", "t_z_mm",
                                "tcp_x_mm", "tcp_y_mm", "tcp_z_mm", *ident],
            "covariance_model_frame": self.covariance_model_frame.tolist(),
            "prior_sigma": self.prior_sigma.tolist(),
            "covariance_fit_model_frame": self.covariance_fit.tolist(),
            "sensitivity_poorly_observed": {  # d estimate (parameter_order) / d that fixed entry
                nm: self.sensitivity_fixed[:, j].tolist()
                for j, nm in enumerate(nm for nm in self.names if nm in self.fixed)
                if self.fixed[nm] == "poorly observed"},
            "identified": {nm: {"value": float(v), "sigma": float(s)}
                           for nm, v, s in zip(ident, self.errors[self.observability.identified], sig[9:],
                                               strict=True)},
            "joint_zero_offsets_deg": self.joint_offsets_deg.tolist(),
            "joint_zero_offsets_sigma_deg": [
                float(np.degrees(sig[9 + ident.index(f"j{i + 1}.offset_rad")]))
                if f"j{i + 1}.offset_rad" in ident else None for i in range(n)],
            "error_vector": {"names": list(self.names), "values": self.errors.tolist()},
            "fixed": self.fixed,
            "unidentifiable_combinations": list(self.observability.combinations),
            "info_threshold": self.observability.info_threshold,
            "condition_number": self.condition_number,
            "observability_index_o1": self.observability_index,
            "rmse_mm": self.rmse_mm, "dof": self.dof, "variance_factor": self.variance_factor,
            "noise_p_value": self.noise_p_value, "noise_scale": self.noise_scale,
            "points_used": int(self.used.sum()), "points_flagged": int(self.outliers.flagged.sum()),
            "iterations": self.iterations, "converged": self.converged,
        }


def corrected_target(nominal: Kinematics, model: Kinematics, base_from_flange: Pose,
                     q_seed_rad: ArrayLike | None = None) -> Pose:
    """The nominal-model flange pose to command so that an arm moving as ``model`` reaches
    ``base_from_flange``: the joints ``model`` needs there (the solution nearest ``q_seed_rad``),
    through the nominal forward kinematics a controller on its nominal model uses."""
    q = model.ik(base_from_flange, q_seed_rad)
    return nominal.fk(q)


def _whiten(j: FloatArray, lw: FloatArray, mask: BoolArray) -> FloatArray:
    """Rows Lᵀ J over the masked points, (3m, k)."""
    a = np.einsum("nji,njk->nik", lw, j)[mask]
    out: FloatArray = a.reshape(-1, j.shape[-1])
    return out


def analyse(a_base: FloatArray, a_kin: FloatArray, prior: FloatArray, names: Sequence[str], *,
            info_threshold: float = INFO_THRESHOLD, structural_rtol: float = STRUCTURAL_RTOL,
            max_combinations: int = 12) -> Observability:
    """Observability of the kinematic columns ``a_kin`` (whitened, unscaled) given the always-
    estimated ``a_base`` (whitened): pivoted QR on the prior-scaled, base-projected columns."""
    m = a_kin.shape[1]
    reason = ["zero prior"] * m
    info = np.zeros(m)
    ident = np.zeros(m, dtype=bool)
    live = np.flatnonzero(prior > 0)
    combos: list[dict[str, Any]] = []
    if live.size:
        qb, _ = np.linalg.qr(a_base)
        s = a_kin[:, live] * prior[live]
        s = s - qb @ (qb.T @ s)
        # structural redundancy first, in the preference order of the vector (joint offsets, then
        # link shifts, then tilts): a column that the base, the TCP and the columns kept before it
        # reproduce exactly is redundant, so a redundant set keeps its most meaningful member
        top = float(np.max(np.linalg.norm(s, axis=0)))
        basis = np.zeros((s.shape[0], 0))
        keep = []
        for col in range(s.shape[1]):
            v = s[:, col] - basis @ (basis.T @ s[:, col])
            nv = float(np.linalg.norm(v))
            if nv <= structural_rtol * top:
                reason[live[col]] = "redundant"
                continue
            keep.append(col)
            basis = np.column_stack([basis, v / nv])
        # then the information threshold, greedily (pivoted QR: |R_jj| non-increasing)
        _, rr, piv = scipy.linalg.qr(s[:, keep], mode="economic", pivoting=True)
        d = np.abs(np.diag(rr))
        for pos, kc in enumerate(piv):
            e = live[keep[kc]]
            dj = d[pos] if pos < d.size else 0.0
            info[e] = dj * dj
            if dj * dj < info_threshold:
                reason[e] = "poorly observed"
            else:
                reason[e] = "identified"
                ident[e] = True
        _, sv, vt = np.linalg.svd(s, full_matrices=False)
        for k in np.flatnonzero(sv * sv < info_threshold)[::-1][:max_combinations]:
            v = vt[k]
            big = np.flatnonzero(np.abs(v) >= 0.2)
            combos.append({
                "information": float(sv[k] ** 2),
                "redundant": bool(sv[k] <= structural_rtol * sv[0]),
                "combination": {names[live[i]]: round(float(v[i]), 3)
                                for i in big[np.argsort(-np.abs(v[big]))]},
            })
    ident.setflags(write=False)
    return Observability(ident, tuple(reason), readonly(info), tuple(combos), info_threshold,
                         structural_rtol)


def identify(
    nominal: Kinematics,
    joints_rad: ArrayLike,
    tracker_mm: ArrayLike,
    *,
    prior_sigma: ArrayLike,
    initial_tracker_from_base: ArrayLike | Pose,
    initial_tcp_mm: ArrayLike,
    noise: TrackerNoise | None = None,
    reject_outliers: bool = False,
    alpha: float = DEFAULT_ALPHA,
    info_threshold: float = INFO_THRESHOLD,
    structural_rtol: float = STRUCTURAL_RTOL,
    max_iter: int = 20,
) -> Identification:
    """Identify base pose, TCP and the arm's observable geometric errors (see the module doc).

    ``joints_rad`` (n, joints) are the recorded joints of every measured pose, ``tracker_mm``
    (n, 3) the tracker points; ``prior_sigma`` the σ of every entry of the with_errors vector
    (:func:`prior_sigmas`; a zero σ fixes the entry). The start is the joint adjustment of base +
    TCP on the nominal arm from the given initial values.
    """
    q = np.asarray(joints_rad, dtype=np.float64)
    y = np.asarray(tracker_mm, dtype=np.float64)
    nj = nominal.n_joints
    if q.ndim != 2 or q.shape[1] != nj:
        raise SolverError(f"identify: joints must have shape (n, {nj}), got {q.shape}")
    if y.shape != (q.shape[0], 3):
        raise SolverError(f"identify: {q.shape[0]} joint vectors but tracker points of shape {y.shape}")
    prior = np.asarray(prior_sigma, dtype=np.float64).reshape(-1)
    if prior.shape != (nominal.n_error_parameters,) or np.any(~np.isfinite(prior)) or np.any(prior < 0):
        raise SolverError(f"identify: prior_sigma must be {nominal.n_error_parameters} finite values >= 0")
    n = q.shape[0]
    names = parameter_names(nominal)
    rf0, pf0 = fk_batch(nominal, q)
    flanges = np.zeros((n, 4, 4))
    flanges[:, :3, :3], flanges[:, :3, 3], flanges[:, 3, 3] = rf0, pf0, 1.0
    start = adjust_joint(flanges, y, initial_tracker_from_base=initial_tracker_from_base,
                         initial_tcp_mm=initial_tcp_mm, noise=noise, reject_outliers=True, alpha=alpha)
    noise_known = noise is not None
    cov = np.broadcast_to(np.eye(3), (n, 3, 3)).copy() if noise is None else noise.covariance(y)
    w = weights_from_covariance(cov, what="tracker point")
    lw: FloatArray = np.asarray(np.linalg.cholesky(w), dtype=np.float64)  # W = L Lᵀ: whitened residual Lᵀ r

    r0 = start.tracker_from_base[:3, :3].copy()
    t0 = start.tracker_from_base[:3, 3].copy()
    p0 = np.asarray(start.tcp_mm, dtype=np.float64)
    x0 = np.zeros(nominal.n_error_parameters)
    allp = PointModel(nominal, q)
    _, j_all = allp.jacobian(r0, x0, p0, list(range(nominal.n_error_parameters)))
    a_all = _whiten(j_all, lw, np.asarray(start.used, dtype=bool))
    obs = analyse(a_all[:, :9], a_all[:, 9:], prior, names, info_threshold=info_threshold,
                  structural_rtol=structural_rtol)
    cols = [int(c) for c in np.flatnonzero(obs.identified)]
    fixed = [int(c) for c in np.flatnonzero(~obs.identified)]
    prob = allp
    k = 9 + len(cols)

    def fit_on(mask: BoolArray) -> GNResult:
        return _gauss_newton(prob, y, w, lw, r0, t0, p0, x0, cols, mask, max_iter=max_iter)

    try:
        first = fit_on(np.ones(n, dtype=bool))
        test = snoop(fit_on, first, w, cov, noise_known=noise_known, min_points=min(n, k + 3), alpha=alpha)
        used = ~test.flagged if reject_outliers else np.ones(n, dtype=bool)
        if test.last_fit is not None and test.last_mask is not None and np.array_equal(test.last_mask, used):
            res = test.last_fit
        else:
            res = fit_on(used)
    except DegenerateGeometryError as exc:
        raise DegenerateGeometryError(f"kinematic identification: {exc}") from None
    assert res.p is not None
    r, t, p = res.r[0], res.t[0], res.p[0]
    x = _x_of(res)
    m = int(used.sum())
    dof = 3 * m - k
    cost = float(res.cost[0])
    vf = cost / dof if dof > 0 else float("nan")
    # a stated noise model the residuals reject (χ² upper tail, p < NOISE_CHECK_ALPHA) is
    # scaled by the variance factor, so the fit covariance stays honest when the instrument is
    # noisier than its spec (as the headline fit's self-check does)
    p_noise = chi2_sf(cost, dof) if noise_known and dof > 0 else float("nan")
    noise_scale = vf if noise_known and p_noise < NOISE_CHECK_ALPHA and vf > 1.0 else 1.0
    s2 = noise_scale if noise_known else vf
    a = _whiten(res.jacobian[0], lw, used)
    d = np.concatenate([_BASE_SCALES, prior[cols]])
    u_, sv, vt = np.linalg.svd(a * d, full_matrices=False)
    if sv[-1] <= 1e-12 * sv[0]:
        raise DegenerateGeometryError("kinematic identification: the points used do not determine the "
                                      "identified parameters (singular information matrix)")
    c_fit = s2 * (vt.T / (sv * sv)) @ vt * d[:, None] * d[None, :]
    if fixed:
        _, j_fix = allp.jacobian(r, x, p, fixed)
        a_fix = _whiten(j_fix[..., 9:], lw, used)
        g = (c_fit / s2) @ (a.T @ a_fix)
        c_unid = g @ np.diag(prior[fixed] ** 2) @ g.T
        j_fixed = j_fix[..., 9:]
    else:
        g = np.zeros((k, 0))
        c_unid = np.zeros((k, k))
        j_fixed = np.zeros((n, 3, 0))
    c_poor = _poorly_observed_budget(obs, a_all, prior, fixed, g)
    cond = float(sv[0] / sv[-1])
    o1 = float(np.exp(np.mean(np.log(sv))) / np.sqrt(a.shape[0]))
    del u_
    return Identification(
        nominal=nominal, tracker_from_base=Pose(r, t), tcp_mm=readonly(p), errors=readonly(x),
        names=tuple(names), observability=obs, covariance_fit=readonly(c_fit),
        covariance_unidentified=readonly(c_unid), sensitivity_fixed=readonly(g),
        prior_sigma=readonly(prior.copy()), covariance_poorly_observed=readonly(c_poor),
        jacobian=readonly(res.jacobian[0]), weights=readonly(w), jacobian_fixed=readonly(j_fixed),
        residuals_mm=readonly(res.residuals[0]), used=used, outliers=test, dof=dof,
        variance_factor=vf, noise_known=noise_known, noise_p_value=p_noise, noise_scale=noise_scale,
        condition_number=cond, observability_index=o1,
        iterations=res.iterations, converged=res.converged, start=start,
    )


def _poorly_observed_budget(obs: Observability, a_all: FloatArray, prior: FloatArray, fixed: list[int],
                            g: FloatArray) -> FloatArray:
    """The poorly observed entries' prior through the fit, in the identified model's frames.

    A redundant entry's column is a combination of the base, TCP and kept columns (that is what
    redundant means): re-expressed, it renames the base and TCP and adds D·x_red to the kept
    entries. On an identified entry that is estimated with it; on a poorly observed one (fixed
    at 0) it is an error of the model like the entry's own, so the entry's budget is
    diag(σ_poor²) + D diag(σ_red²) Dᵀ.
    """
    reason = obs.reason
    red = [i for i in fixed if reason[i] == "redundant"]
    poor = [i for i in fixed if reason[i] == "poorly observed"]
    k = g.shape[0]
    if not poor:
        return np.zeros((k, k))
    keep = [i for i, why in enumerate(reason) if why in ("identified", "poorly observed")]
    cov_x = np.diag(prior[poor] ** 2)
    if red:
        a_k = np.column_stack([a_all[:, :9], a_all[:, 9:][:, keep]])
        scale = np.maximum(np.linalg.norm(a_k, axis=0), 1e-300)
        d, *_ = np.linalg.lstsq(a_k / scale, a_all[:, 9:][:, red], rcond=None)
        d = d / scale[:, None]
        d_poor = d[[9 + keep.index(i) for i in poor]]
        cov_x = cov_x + d_poor @ np.diag(prior[red] ** 2) @ d_poor.T
    g_poor = g[:, [fixed.index(i) for i in poor]]
    out: FloatArray = g_poor @ cov_x @ g_poor.T
    return out


@dataclass(frozen=True)
class _KinGN(GNResult):
    x: FloatArray = field(default_factory=lambda: np.zeros(0))


def _x_of(res: GNResult) -> FloatArray:
    assert isinstance(res, _KinGN)
    return res.x


def _gauss_newton(prob: PointModel, y: FloatArray, w: FloatArray, lw: FloatArray, r0: FloatArray,
                  t0: FloatArray, p0: FloatArray, x0: FloatArray, cols: list[int], mask: BoolArray, *,
                  max_iter: int) -> _KinGN:
    """Gauss-Newton on the whitened, column-scaled system over the points in ``mask``."""
    r, t, p, x = r0.copy(), t0.copy(), p0.copy(), x0.copy()
    it = 0
    converged = False
    scale = max(float(np.abs(y).max()), 1.0)
    lever = np.array([1.0 if prob.kinds[c] == "shift" else scale for c in cols])
    for it in range(1, max_iter + 1):  # noqa: B007
        u, j = prob.jacobian(r, x, p, cols)
        res = y - u - t
        a = _whiten(j, lw, mask)
        b = np.einsum("nji,nj->ni", lw, res)[mask].reshape(-1)
        d = np.sqrt(np.maximum(np.sum(a * a, axis=0), 1e-300))
        z, *_ = np.linalg.lstsq(a / d, b, rcond=1e-12)
        delta = z / d
        r = exp_so3(delta[0:3]) @ r
        t = t + delta[3:6]
        p = p + delta[6:9]
        x[cols] += delta[9:]
        step = float(np.abs(delta[0:3]).max() * scale + np.abs(delta[3:9]).max())
        if cols:
            step += float(np.abs(delta[9:] * lever).max())
        if step < 1e-9:
            converged = True
            break
    u, j = prob.jacobian(r, x, p, cols)
    res = y - u - t
    a = _whiten(j, lw, mask)
    wr = np.einsum("nij,nj->ni", w, res)
    cost = float(np.einsum("ni,ni->", res[mask], wr[mask]))
    return _KinGN(r=r[None], t=t[None], p=p[None], residuals=res[None], jacobian=j[None],
                  normal=(a.T @ a)[None], cost=np.array([cost]), iterations=it, converged=converged, x=x)


__all__ = [
    "INFO_THRESHOLD",
    "STRUCTURAL_RTOL",
    "Identification",
    "Observability",
    "Reexpressed",
    "analyse",
    "corrected_target",
    "design_jacobian",
    "fk_batch",
    "identify",
    "parameter_names",
    "prior_sigmas",
    "reexpress",
]
