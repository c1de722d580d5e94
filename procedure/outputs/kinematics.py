"""``[procedure.kinematics]``: the arm's geometric errors identified with the base and the TCP.

After the calibration (base + TCP on the nominal arm) the run's measured poses, with the joints
the controller reported at each, are fitted again with the arm's observable geometric errors
(:func:`robcal.solver.identify.identify`): the prior of ``[solver.robot_errors]`` scales the
identifiability test and is the budget of what stays unidentified; the noise model is the fit's
(``[solver.noise]`` with the robot's repeatability). The verification points, not used in either
fit, are predicted both ways: base + TCP on the nominal arm (today's calibration) and with the
identified kinematics; both errors per point go into result.json (``kinematics.verification``)
and the report.

Outputs a user takes to the controller: the joint zero offsets per axis in degrees (a mastering
correction), the full identified model as data (every chain parameter, and the error vector by
name), and for controllers that accept no model change the compensation
:meth:`robcal.solver.identify.Identification.corrected_target` (the nominal target to command).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.kinematics import Kinematics
from robcal.procedure.outputs.budget import (
    ScaleTest,
    SelfCheck,
    budget_self_check,
    propagated,
    scaled_terms,
    self_check,
)
from robcal.procedure.outputs.compare import compare_with_truth
from robcal.procedure.outputs.formats import kuka_frame
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver import Calibration, uncertainty_from_covariance
from robcal.solver.identify import Identification, identify, parameter_kinds, prior_sigmas


def identify_run(cfg: RunConfig, points: list[MeasuredPoint], cal: Calibration,
                 noise: Any, arm: Kinematics) -> Identification:
    """The identification on the run's fit points (every phase but ``verify``), of ``arm``, the
    nominal arm of ``[robot].model``."""
    kin, prior = cfg.procedure.kinematics, cfg.solver.robot_errors
    if kin is None or prior is None or cfg.robot.model is None:
        raise ConfigError(f"{cfg.path}: [procedure.kinematics] needs [solver.robot_errors] and [robot].model")
    nom = arm
    sig = prior_sigmas(nom, joint_offset_rad=math.radians(prior.joint_offset_sigma_deg),
                       link_mm=prior.link_error_sigma_mm,
                       axis_tilt_rad=math.radians(prior.axis_tilt_sigma_deg))
    fit = [p for p in points if p.phase != "verify"]
    return identify(nom, np.array([p.joints_rad for p in fit]), np.array([p.tracker_mm for p in fit]),
                    prior_sigma=sig, initial_tracker_from_base=np.asarray(cal.tracker_from_base),
                    initial_tcp_mm=np.asarray(cal.tcp_mm), noise=noise,
                    reject_outliers=cfg.solver.reject_outliers,
                    info_threshold=kin.info_threshold)


def verification(points: list[MeasuredPoint], cal: Calibration, ident: Identification) -> dict[str, Any]:
    """Errors at the verification points (mm, tracker frame): base + TCP only vs identified."""
    ver = [p for p in points if p.phase == "verify"]
    if not ver:
        return {"points": 0}
    y = np.array([p.tracker_mm for p in ver])
    t_fb = np.asarray(cal.tracker_from_base)
    flange = np.array([p.base_from_flange.matrix for p in ver])
    b = np.einsum("nij,j->ni", flange[:, :3, :3], np.asarray(cal.tcp_mm)) + flange[:, :3, 3]
    d_bt = y - (b @ t_fb[:3, :3].T + t_fb[:3, 3])
    d_id = y - ident.predict(np.array([p.joints_rad for p in ver]))
    e_bt, e_id = np.linalg.norm(d_bt, axis=1), np.linalg.norm(d_id, axis=1)

    def rmse(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e * e)))

    return {
        "points": len(ver),
        "labels": [p.label for p in ver],
        "base_tcp_only": {"errors_mm": e_bt.tolist(), "errors_xyz_mm": d_bt.tolist(), "rmse_mm": rmse(e_bt),
                          "max_mm": float(e_bt.max())},
        "identified": {"errors_mm": e_id.tolist(), "errors_xyz_mm": d_id.tolist(), "rmse_mm": rmse(e_id),
                       "max_mm": float(e_id.max())},
    }


def model_data(ident: Identification) -> dict[str, Any]:
    """The identified arm as data: every chain parameter (mm, rad, URDF-style: joint origins in
    the parent joint frame, unit axes in the joint frame, the tool transform to the flange)."""
    g = ident.model.geometry
    return {"model": ident.nominal.name, "origins": g["origins"].tolist(), "axes": g["axes"].tolist(),
            "tool": g["tool"].tolist(), "joint_offsets_rad": g["joint_offsets_rad"].tolist()}


#: what the identification's own self-check calls its two scales (terminal, report)
_CHECK_TERMS = ("noise σ × {a:.2f}, the fixed entries' σ × {b:.2f} (test of their stated σ: p = {p:.2g})"
                "{claim}")


def checked(ident: Identification, check: SelfCheck | None) -> tuple[Identification, dict[str, Any]]:
    """The identification with self-checked covariances in both frames, and what the checks gave
    (result.json ``kinematics.self_check``); docs/solver.md, "Honest in both frames".

    The same self-check as the base + TCP fit's (:func:`robcal.procedure.outputs.budget.self_check`),
    run on the identification's own residuals: its fit is the identification's (base, TCP and
    the identified entries), its "prior" the entries it leaves fixed that leave a trace there:
    the poorly observed ones at their prior σ, and the ones the prior omits (zero σ, e.g. axis
    tilts) at the prior's σ of their kind, so that an arm with errors the prior does not list
    widens the region instead of leaving the truth outside it. It gives the noise scale a and
    that prior scale b with their degrees of freedom. The redundant entries only rename the
    frames and leave no trace in these residuals: their budget (the nominal frame's extra term)
    takes the prior scale of the base + TCP fit's self-check (``check``), where the arm's errors
    do show. :func:`robcal.procedure.outputs.budget.scaled_terms` combines the terms as for the headline
    result (Welch-Satterthwaite ν_eff, Student-t k, p·F region, no coverage claimed below
    ν_eff = 3)."""
    obs = ident.observability
    fixed = [int(i) for i in np.flatnonzero(~np.asarray(obs.identified))]
    kinds = parameter_kinds(ident.nominal)
    prior = np.asarray(ident.prior_sigma)

    def kind_sigma(kind: str) -> float:
        same = [prior[i] for i, k in enumerate(kinds) if (k == "shift") == (kind == "shift")]
        return float(max(same, default=0.0))

    sig = np.array([prior[i] if prior[i] > 0 else kind_sigma(kinds[i]) for i in fixed])
    why = [obs.reason[i] for i in fixed]
    poor = [c for c, w in enumerate(why) if w == "poorly observed"]
    extra = [c for c, w in enumerate(why) if w == "zero prior" and sig[c] > 0]
    red = [c for c, w in enumerate(why) if w == "redundant"]
    used = np.asarray(ident.used, dtype=bool)
    jac, wts = np.asarray(ident.jacobian)[used], np.asarray(ident.weights)[used]
    jf = np.asarray(ident.jacobian_fixed)[used]
    s2 = ident.noise_scale if ident.noise_known else ident.variance_factor
    unit = np.asarray(ident.covariance_fit) / max(float(s2), 1e-300)
    s_extra = jf[..., extra] * sig[extra]
    own = self_check(propagated(jac, wts, np.concatenate([jf[..., poor] * sig[poor], s_extra], axis=-1)),
                     np.asarray(ident.residuals_mm)[used], unit, noise_known=ident.noise_known)
    c_extra = propagated(jac, wts, s_extra).covariance
    c_poor_nominal = propagated(jac, wts, jf[..., poor] * sig[poor]).covariance
    g = np.asarray(ident.sensitivity_fixed)[:, red]
    c_red = g @ np.diag(sig[red] ** 2) @ g.T
    c_model = np.asarray(ident.covariance_poorly_observed) + c_extra
    c_nominal = c_poor_nominal + c_extra
    red_scale = check.prior if check is not None else ScaleTest(
        "prior", 1.0, (1.0, 1.0), float("inf"), float("nan"), False, 1.0, float("inf"))
    a, b, b_red = own.noise.used, own.prior.used, red_scale.used
    scaled = dataclasses.replace(ident, covariance_fit=a * unit, covariance_poorly_observed=b * c_model,
                                 covariance_unidentified=b * c_nominal + b_red * c_red)
    q = slice(0, 9)
    frames = {
        "model_frame": scaled_terms([(unit[q, q], own.noise), (c_model[q, q], own.prior)]),
        "nominal_frame": scaled_terms([(unit[q, q], own.noise), (c_nominal[q, q], own.prior),
                                       (c_red[q, q], red_scale)]),
    }
    claim = "" if all(f.coverage_claimed for f in frames.values()) else "; NO coverage probability claimed"
    p_val = own.prior.p_value if np.isfinite(own.prior.p_value) else float("nan")
    return scaled, {
        "applied": True,
        "identification": own.as_dict() | {
            "entries": {ident.names[fixed[c]]: float(sig[c]) for c in poor + extra},
            "summary": _CHECK_TERMS.format(a=np.sqrt(a), b=np.sqrt(b), p=p_val, claim=claim)},
        "redundant_prior_scale": b_red,
        "redundant_prior_scale_source": ("the base + TCP fit's self-check (uncertainty_self_check)"
                                         if check is not None else "none (stated prior)"),
        **{k: v.as_dict() for k, v in frames.items()},
        "_regions": frames}


def kinematics_section(cfg: RunConfig, points: list[MeasuredPoint], cal: Calibration,
                       noise: Any, arm: Kinematics, *, design: Any = None,
                       check: SelfCheck | None = None) -> dict[str, Any]:
    """result.json's ``kinematics``: the identification, the model, the verification both ways,
    and the pose design (``design``, the run's :class:`~robcal.procedure.design.kindesign.KinematicsDesign`,
    handed in by whoever resolved the targets; no ``design`` key without it). ``check``: the base +
    TCP fit's self-check (computed here when not given), applied to both frames' covariances
    (:func:`checked`). ``arm``: the nominal arm of ``[robot].model`` (the session's, handed
    down)."""
    ident = identify_run(cfg, points, cal, noise, arm)
    if check is None and cal.joint is not None and cfg.solver.robot_errors is not None:
        check = budget_self_check(cfg, points, cal, noise, arm)[1]
    stated = ident
    ident, sc = checked(ident, check)
    regions = sc.pop("_regions")
    ver = verification(points, cal, ident)
    out = ident.as_dict() | {"identified_model": model_data(ident), "verification": ver}
    out["covariance_base_tcp_as_stated"] = stated.covariance_model_frame[:9, :9].tolist()
    out["covariance_base_tcp_nominal_frame_as_stated"] = stated.covariance[:9, :9].tolist()
    out["self_check"] = sc
    for frame, key in (("model_frame", "uncertainty"), ("nominal_frame", "uncertainty_nominal_frame")):
        reg = regions[frame]
        out[key] = uncertainty_from_covariance(reg.covariance, k=reg.k).as_dict() | {
            "region_d2_95": reg.region_d2_95, "coverage_claimed": reg.coverage_claimed}
    n_id, n_fix = len(ident.identified_names), len(ident.fixed)
    s = (f"kinematics: {n_id} error parameters identified, {n_fix} fixed to nominal "
         f"(condition number {ident.condition_number:.3g}); fit RMSE {ident.rmse_mm:.4f} mm "
         f"(base + TCP only {ident.start.rmse_mm:.4f} mm)")
    if ver["points"]:
        s += (f"; verification RMSE {ver['identified']['rmse_mm']:.4f} mm with the identified "
              f"kinematics, {ver['base_tcp_only']['rmse_mm']:.4f} mm base + TCP only")
    out["tracker_from_base_kuka"] = kuka_frame(ident.tracker_from_base)
    if design is not None:
        out["design"] = design.as_dict() | {"summary": design.summary()}
    out["summary"] = s
    return out


def truth_comparison(section: dict[str, Any], truth: Any, cal: Calibration,
                     base_tcp: dict[str, Any]) -> dict[str, Any]:
    """A dry-run's identification against the simulated cell's truth (result.json
    ``dry_run.kinematics``).

    The identified base and TCP are the identified model's frames, so the truth is re-expressed in
    that model (:func:`robcal.solver.identify.reexpress`: the drawn arm with the redundant entries
    absorbed) and compared within the model-frame covariance; against the drawn base (the nominal
    first joint's frame) with the renaming budget added. ``base_tcp`` is the base + TCP fit's
    (``cal``) comparison with the drawn truth; the improvement factor divides the smaller of that
    fit's errors against either truth by the identification's against the re-expressed one.
    """
    from robcal.solver.identify import reexpress

    red = [nm for nm, why in section["fixed"].items() if why == "redundant"]
    tr = reexpress(truth.robot_nominal, truth.robot_true, truth.tracker_from_base, truth.tcp_mm, red)
    est, tcp = np.asarray(section["tracker_from_base"]["matrix"]), np.asarray(section["tcp_mm"])
    model = compare_with_truth(est, tcp, tr.tracker_from_base, tr.tcp_mm, section["covariance_base_tcp"],
                               section["uncertainty"].get("region_d2_95"))
    model["reexpressed_rms_mm"] = tr.rms_mm
    drawn = compare_with_truth(est, tcp, truth.tracker_from_base, truth.tcp_mm,
                               section["covariance_base_tcp_nominal_frame"],
                               section["uncertainty_nominal_frame"].get("region_d2_95"))
    bt_model = compare_with_truth(cal.tracker_from_base, cal.tcp_mm, tr.tracker_from_base, tr.tcp_mm,
                                  cal.covariance)
    e_bt = min(base_tcp["base_error_mm"], bt_model["base_error_mm"])
    a_bt = min(base_tcp["base_error_arcsec"], bt_model["base_error_arcsec"])
    return {
        "model_frame": model, "nominal_frame": drawn,
        "base_tcp_fit_vs_model_frame": {k: bt_model[k] for k in ("base_error_mm", "base_error_arcsec",
                                                                 "tcp_error_mm")},
        "base_improvement": {"translation": e_bt / max(model["base_error_mm"], 1e-12),
                             "rotation": a_bt / max(model["base_error_arcsec"], 1e-12)},
    }


__all__ = ["checked", "identify_run", "kinematics_section", "model_data", "truth_comparison", "verification"]
