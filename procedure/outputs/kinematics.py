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

import math
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.kinematics import nominal
from robcal.procedure.outputs.compare import compare_with_truth
from robcal.procedure.outputs.formats import kuka_frame
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver import Calibration
from robcal.solver.identify import Identification, identify, prior_sigmas


def identify_run(cfg: RunConfig, points: list[MeasuredPoint], cal: Calibration,
                 noise: Any) -> Identification:
    """The identification on the run's fit points (every phase but ``verify``)."""
    kin, prior = cfg.procedure.kinematics, cfg.solver.robot_errors
    if kin is None or prior is None or cfg.robot.model is None:
        raise ConfigError(f"{cfg.path}: [procedure.kinematics] needs [solver.robot_errors] and [robot].model")
    nom = nominal(cfg.robot.model)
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


def kinematics_section(cfg: RunConfig, points: list[MeasuredPoint], cal: Calibration,
                       noise: Any, *, design: Any = None) -> dict[str, Any]:
    """result.json's ``kinematics``: the identification, the model, the verification both ways,
    and the pose design (``design``, the run's :class:`~robcal.procedure.design.kindesign.KinematicsDesign`,
    handed in by whoever resolved the targets; no ``design`` key without it)."""
    ident = identify_run(cfg, points, cal, noise)
    ver = verification(points, cal, ident)
    out = ident.as_dict() | {"identified_model": model_data(ident), "verification": ver}
    n_id, n_fix = len(ident.identified_names), len(ident.fixed)
    s = (f"kinematics: {n_id} error parameters identified, {n_fix} fixed to nominal "
         f"(condition number {ident.condition_number:.3g}); fit RMSE {ident.rmse_mm:.4f} mm "
         f"(base + TCP only {ident.start.rmse_mm:.4f} mm)")
    if ver["points"]:
        s += (f"; verification RMSE {ver['identified']['rmse_mm']:.4f} mm with the identified "
              f"kinematics, {ver['base_tcp_only']['rmse_mm']:.4f} mm base + TCP only")
    out["tracker_from_base_kuka"] = kuka_frame(ident.tracker_from_base)
    if design is not None:
        out["design"] = design.as_dict() | {"summary": design.summary(cfg.procedure.kinematics)}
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
    model = compare_with_truth(est, tcp, tr.tracker_from_base, tr.tcp_mm, section["covariance_base_tcp"])
    model["reexpressed_rms_mm"] = tr.rms_mm
    drawn = compare_with_truth(est, tcp, truth.tracker_from_base, truth.tcp_mm,
                               section["covariance_base_tcp_nominal_frame"])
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


__all__ = ["identify_run", "kinematics_section", "model_data", "truth_comparison", "verification"]
