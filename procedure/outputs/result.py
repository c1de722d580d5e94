"""Turn a run's measured points into its result: solve, then write measurements.csv,
result.json and report.html into RUN_DIR (docs/outputs.md lists every key)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from robcal import __version__
from robcal.kinematics import Kinematics
from robcal.procedure.design.reach import ArmReach
from robcal.procedure.design.targets import run_designs
from robcal.procedure.outputs.budget import budget_self_check, describe
from robcal.procedure.outputs.cellframe import cell_section
from robcal.procedure.outputs.controller_files import controller_frames
from robcal.procedure.outputs.formats import kuka_frame, write_json, write_measurements_csv
from robcal.procedure.outputs.report import write_report
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.journal import read_journal
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver import TrackerNoise, uncertainty_from_covariance
from robcal.solver.calibrate import Calibration, Measurements, calibrate
from robcal.solver.distributions import chi2_ppf

ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0


def tracker_noise(cfg: RunConfig) -> TrackerNoise | None:
    """The tracker's own noise from ``[solver.noise]`` (without the robot's repeatability)."""
    n = cfg.solver.noise
    if n is None:
        return None
    if n.sigma_mm is not None:
        return TrackerNoise(isotropic_mm=n.sigma_mm)
    if not (n.range_sigma_mm or n.angle_sigma_rad):
        return None
    return TrackerNoise(range_mm=n.range_sigma_mm, angle_rad=n.angle_sigma_rad)


def noise_model(cfg: RunConfig, reading_sigma_mm: float = 0.0) -> TrackerNoise | None:
    """The fit's noise model: the tracker's, plus the robot's repeatability and the quantisation
    of its reported pose (``reading_sigma_mm``, see :func:`reading_sigma_mm`) as isotropic terms."""
    n = cfg.solver.noise
    if n is None:
        return None
    robot = float(np.hypot(n.repeatability_sigma_mm, reading_sigma_mm))
    if n.sigma_mm is not None:
        return TrackerNoise(isotropic_mm=float(np.hypot(n.sigma_mm, robot)))
    return TrackerNoise(range_mm=n.range_sigma_mm, angle_rad=n.angle_sigma_rad, isotropic_mm=robot)


def reading_sigma_mm(devices: dict[str, Any] | None, lever_mm: float) -> float:
    """σ per axis (mm) that the rounding of the robot's reported pose adds at the reflector,
    ``lever_mm`` from the flange: q/√12 of the position step and (2/3)^½·lever·q_θ/√12 of the
    rotation step, from the resolution the driver declared (journaled as
    ``devices.robot_resolution``; 0 when unknown)."""
    res = (devices or {}).get("robot_resolution") or {}
    qp = float(res.get("pose_mm", 0.0))
    qa = float(res.get("angle_rad", 0.0))
    return float(np.sqrt(qp**2 / 12.0 + (2.0 / 3.0) * (lever_mm * qa) ** 2 / 12.0))


def solve_points(cfg: RunConfig, points: list[MeasuredPoint],
                 devices: dict[str, Any] | None = None) -> Calibration:
    """Solve the run. With ``devices`` (the journaled identities and the robot's resolution) the
    quantisation of the robot's readings enters the noise model; its rotation part needs the
    reflector's lever arm, taken from a first fit's TCP."""
    meas = Measurements.from_poses([p.phase for p in points], [p.base_from_flange for p in points],
                                   np.array([p.tracker_mm for p in points]))

    def fit(reading: float, mc: int) -> Calibration:
        return calibrate(meas, noise=noise_model(cfg, reading), method=cfg.solver.method,
                         reject_outliers=cfg.solver.reject_outliers,
                         tolerance_mm=cfg.solver.tolerance_mm, monte_carlo=mc, seed=cfg.solver.seed)

    res = (devices or {}).get("robot_resolution") or {}
    if cfg.solver.noise is not None and float(res.get("angle_rad", 0.0)) > 0.0:
        lever = float(np.linalg.norm(fit(reading_sigma_mm(devices, 0.0), 0).tcp_mm))
        return fit(reading_sigma_mm(devices, lever), cfg.solver.monte_carlo)
    return fit(reading_sigma_mm(devices, 0.0), cfg.solver.monte_carlo)


def build_result(cfg: RunConfig, points: list[MeasuredPoint], cal: Calibration,
                 devices: dict[str, Any], out_dir: Path,
                 findings: list[Any] | None = None,
                 targets: dict[str, Any] | None = None,
                 designs: dict[str, Any] | None = None, *, reach: ArmReach) -> dict[str, Any]:
    """result.json of a solved run. ``reach``: the run's arm, filter and limiter (the session's
    :attr:`~robcal.procedure.run.session.RunOutcome.reach`), which the design and kinematics
    sections use instead of deriving them again. What is derived here comes first (the robot's
    reading σ, the fit's noise model, the headline covariance), then the sections handed it."""
    reading = reading_sigma_mm(devices, float(np.linalg.norm(cal.tcp_mm)))
    noise = noise_model(cfg, reading)  # the fit's, with the reading at the fitted TCP's lever
    kept: dict[str, Any] = {}
    head = headline_covariance(cfg, points, cal, arm=reach.arm, noise=noise, keep=kept)
    # what the design sections read
    targets, designs = run_designs(cfg.procedure, targets, designs, accept=reach.accept, arm=reach.arm)
    res = cal.as_dict()
    res.update({
        "name": cfg.name,
        "robcal_version": __version__,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "units": "mm, rad unless a key says otherwise; tracker_from_base maps base coordinates "
                 "into the tracker frame",
        "tracker_from_base_kuka": kuka_frame(cal.pose),
        "base_from_tracker_kuka": kuka_frame(cal.pose.inverse()),
        "controller_frames": controller_frames(cal),
        "provenance": {"config_path": cfg.path, "config_sha256": cfg.sha256,
                       "journal": str(out_dir / "journal.jsonl"), "devices": devices,
                       # which robot and cell: robcal check refuses a calibration of another one
                       "robot": {"driver": cfg.robot.driver, "model": cfg.robot.model},
                       "cell": cfg.name},
        "devices": devices,
        "point_labels": [p.label for p in points],
        "verify_labels": [p.label for p in points if p.phase == "verify"],
        "outlier_points": [{"index": i, "label": points[i].label, "phase": points[i].phase}
                           for i in cal.outliers],
        "preflight": [f.to_json() for f in (findings or [])],
    })
    res["robot_reading_sigma_mm"] = reading
    res.update(head)
    kin = cfg.procedure.kinematics
    if kin is not None:
        from robcal.procedure.outputs.kinematics import kinematics_section

        assert reach.arm is not None  # [procedure.kinematics] needs [robot].model (setup.config)
        res["kinematics"] = kinematics_section(cfg, points, cal, noise, reach.arm,
                                               design=(designs or {}).get("kinematics"),
                                               check=kept.get("self_check"))
    if cfg.procedure.tcp_generate is not None and cfg.procedure.tcp_generate.criterion == "paper":
        pd = designs["tcp"]
        res["design"] = {"criterion": "paper", "poses": len(pd.poses), "points": pd.points,
                         "reference_points": pd.reference_points, "reached": pd.reached,
                         "sigmas": pd.sigmas, "reference_sigmas": pd.reference_sigmas,
                         "sigma_mm": pd.sigma_mm, "summary": pd.sentence()}
    elif cfg.procedure.tcp_generate is not None:
        from robcal.procedure.design.design import compare_with_paper

        accept = reach.accept
        sample = targets["sample"]  # type: ignore[index]
        # the number of poses needed does not depend on σ (isotropic design), only the σ quoted
        cmp = compare_with_paper(cfg.procedure, cfg.procedure.tcp_generate, sample,
                                 sigma_mm=0.02, tcp_guess_mm=cal.tcp_mm, accept=accept)
        res["design"] = cmp.to_json() | {"summary": cmp.sentence()}
    jpath = out_dir / "journal.jsonl"
    if jpath.exists():
        state = read_journal(jpath)
        res["faults"] = [{k: r.get(k) for k in ("seq", "during", "error", "message", "attempt")}
                         for r in state.faults]
        link = [r["robot"] for r in state.records if r["type"] == "link_stats"]
        if link:
            res["robot_link_stats"] = link  # one per session (a resumed run has several)
    return res


def headline_covariance(cfg: RunConfig, points: list[MeasuredPoint],
                        cal: Calibration, *, arm: Kinematics | None, noise: TrackerNoise | None,
                        keep: dict[str, Any] | None = None) -> dict[str, Any]:
    """The covariance a user should rely on, with its components and the reason.

    - With ``[solver.robot_errors]``: the fit's covariance plus the robot's kinematic errors
      propagated through the fit (procedure/outputs/budget.py).
    - Else, with a noise model whose χ² test says the residuals are larger than it explains:
      the model covariance scaled by the a-posteriori variance factor (conservative).
    - Else: the fit's covariance as it is.

    ``keep`` receives the self-check (``"self_check"``: a :class:`SelfCheck`, None when there is
    none), which the kinematic identification scales its covariances with. ``arm``: the nominal
    arm of ``[robot].model`` (None without one), the budget's; ``noise``: the fit's noise model
    (:func:`noise_model`), which the budget weights its points with.
    """
    cov_fit = np.asarray(cal.covariance, dtype=float)
    fit = cal.joint if cal.joint is not None else cal.sequential.fit
    chi2 = fit.chi2
    out: dict[str, Any] = {"covariance_fit": cov_fit.tolist(),
                           "uncertainty_fit": cal.uncertainty.as_dict()}
    prior = cfg.solver.robot_errors
    region = chi2_ppf(0.95, 9)
    k = 2.0
    if prior is not None and arm is not None:
        budget, check = budget_self_check(cfg, points, cal, noise, arm)
        cov_kin = budget.covariance
        out["covariance_robot_kinematics"] = cov_kin.tolist()
        out["uncertainty_robot_kinematics"] = uncertainty_from_covariance(cov_kin).as_dict()
        if keep is not None:
            keep["self_check"] = check
        if check is not None:
            total = check.covariance
            k, region = check.k, check.region_d2_95
            out["uncertainty_self_check"] = check.as_dict()
            policy = ("fit covariance × noise scale + the robot's kinematic errors propagated through "
                      f"the fit × prior scale ({describe(prior)}), both checked against the residuals: "
                      + check.verdict)
        else:
            total = cov_fit + cov_kin
            policy = ("fit covariance (tracker noise and repeatability) + the robot's kinematic errors "
                      f"propagated through the fit ({describe(prior)}); not checked against the "
                      f"residuals (method {cal.method}: only the joint fit has the budget's model)")
    elif cfg.solver.noise is not None and chi2 is not None and not chi2.passed and fit.variance_factor > 1:
        total = cov_fit * fit.variance_factor
        policy = (f"noise-model covariance scaled by the a-posteriori variance factor "
                  f"{fit.variance_factor:.3g}: the residuals are larger than the noise model explains "
                  "(robot positioning errors); set [solver.robot_errors] for a budget instead")
    else:
        total = cov_fit
        policy = ("noise-model covariance (χ² test passed)" if cfg.solver.noise is not None
                  else "covariance scaled by the a-posteriori variance factor (no noise model given)")
    out.update({"covariance": total.tolist(),
                "uncertainty": uncertainty_from_covariance(total, k=k).as_dict() | {"basis": policy},
                "covariance_policy": policy, "region_d2_95": region})
    return out


def finish_run(cfg: RunConfig, outcome: Any, *, extra: dict[str, Any] | None = None) -> Path:
    """Solve the run's points and write measurements.csv, result.json and report.html."""
    out = Path(outcome.out_dir)
    write_measurements_csv(outcome.points, out / "measurements.csv")
    tracker = tracker_noise(cfg)  # the tracker's own noise, which locates it from the monuments
    cal = solve_points(cfg, outcome.points, outcome.devices)
    res = build_result(cfg, outcome.points, cal, outcome.devices, out, outcome.findings,
                       outcome.targets, outcome.designs, reach=outcome.reach)
    if cfg.cell is not None:
        res["cell_frame"] = cell_section(cfg.cell, out, cal, res["covariance"], tracker)
        if res["cell_frame"].get("cell_from_base") is not None:
            res["cell_from_base"] = res["cell_frame"]["cell_from_base"]
    if extra:
        res.update(extra(cal, res) if callable(extra) else extra)
    write_json(res, out / "result.json")
    return write_report(res, out)


def points_from_journal(journal_path: str | Path) -> list[MeasuredPoint]:
    """The measured points of a (possibly resumed) run, each the last one journaled for its step
    (a step re-measured after a resume counts once)."""
    state = read_journal(journal_path)
    by_seq: dict[int, MeasuredPoint] = {}
    for rec in state.records:
        if rec["type"] == "done" and isinstance(rec.get("response"), dict) and "phase" in rec["response"]:
            by_seq[int(rec["seq"])] = MeasuredPoint.from_json(rec["response"])
    return [by_seq[k] for k in sorted(by_seq)]
