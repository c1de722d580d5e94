"""The scheduled recalibration check: does a stored calibration still hold?

``robcal check CONFIG --calibration RUN_DIR/result.json`` moves the robot to home and to the
configuration's verification points, measures each, and maps the controller's flange pose
through the stored ``tracker_from_base`` and TCP: the per-point error (measured − predicted,
tracker frame), its RMSE and maximum, pass/fail against ``[solver].tolerance_mm``, and the
mean error vector (a moved tracker or base shows as a common offset). Each check appends one row
to a history CSV, so drift shows over time. Nothing is refitted.
"""

from __future__ import annotations

import csv
import time
from pathlib import Path
from typing import Any

import numpy as np

from robcal import __version__
from robcal.errors import ConfigError
from robcal.procedure.outputs.formats import write_json
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver.verify import verify

# exit codes of `robcal check` (stable; docs/check.md): 0 the calibration holds, 4 recalibrate,
# 3 a device fault stopped the check (RunStopped), 2 bad input (RobcalError's default)
EXIT_HOLDS = 0
EXIT_RECALIBRATE = 4

HISTORY_HEADER = ["utc", "config", "calibration_sha256", "n_points", "rmse_mm", "max_error_mm",
                  "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm", "passed"]


def calibration_identity(calibration: dict[str, Any]) -> dict[str, Any]:
    """Which robot (driver, model) and cell a stored calibration was made for: its
    ``provenance.robot`` / ``provenance.cell`` (written since issue 22), else the configuration
    its provenance names when that file is still there with the same SHA-256, else its ``name``."""
    prov = calibration.get("provenance")
    prov = prov if isinstance(prov, dict) else {}
    robot = prov.get("robot") if isinstance(prov.get("robot"), dict) else {}
    ident = {"driver": robot.get("driver"), "model": robot.get("model"),
             "cell": prov.get("cell") if isinstance(prov.get("cell"), str) else None,
             "source": f"{calibration['_path']} provenance"}
    if ident["driver"] is None and isinstance(prov.get("config_path"), str):
        from robcal.errors import RobcalError
        from robcal.procedure.setup.config import load_config

        try:
            made = load_config(prov["config_path"])
        except (RobcalError, OSError):
            made = None
        if made is not None and made.sha256 == prov.get("config_sha256"):
            ident.update(driver=made.robot.driver, model=made.robot.model, cell=ident["cell"] or made.name,
                         source=f"{made.path}, the configuration that made {calibration['_path']}")
    if ident["cell"] is None and isinstance(calibration.get("name"), str):
        ident["cell"] = calibration["name"]
    return ident


def refuse_foreign_calibration(cfg: RunConfig, calibration: dict[str, Any]) -> None:
    """A calibration of another robot (driver or model) or another cell is refused before
    anything moves (exit 2): its base and TCP say nothing about this robot. Naming both."""
    ident = calibration_identity(calibration)
    mine = {"driver": cfg.robot.driver, "model": cfg.robot.model, "cell": cfg.name}
    what = {"driver": "robot driver", "model": "robot model", "cell": "cell ([run].name)"}
    diffs = [f"{what[k]} {ident[k]!r} vs {mine[k]!r}" for k in ("driver", "model", "cell")
             if ident[k] not in (None, "") and mine[k] not in (None, "") and ident[k] != mine[k]]
    if diffs:
        raise ConfigError(f"{calibration['_path']} is a calibration of another robot or cell: "
                          f"{'; '.join(diffs)} (the calibration's, from {ident['source']}, vs "
                          f"{cfg.path}'s); check it with the configuration of that robot")


def calibration_warnings(cfg: RunConfig, calibration: dict[str, Any]) -> list[str]:
    """What is suspicious but not wrong about checking ``calibration`` with ``cfg``."""
    out = []
    ver = calibration.get("verification")
    if isinstance(ver, dict) and ver.get("n_points") and ver.get("passed") is False:
        rmse = ver.get("rmse_mm")
        out.append(f"{calibration['_path']}: the calibration's own verification failed"
                   + (f" (RMSE {rmse:.4f} mm" if isinstance(rmse, int | float) else " (")
                   + f", tolerance {ver.get('tolerance_mm')} mm): a check that 'holds' only says "
                   "the cell still matches a calibration that never met its tolerance")
    beside = Path(calibration["_path"]).parent / "measurements.csv"
    if not beside.exists() or not isinstance(calibration.get("point_labels"), list):
        why = (f"no measurements.csv beside it ({beside})" if not beside.exists()
               else "no point_labels in it to match its measurements.csv by")
        out.append(f"{calibration['_path']}: {why}: the drift is compared with the calibration's "
                   "prediction, not its measured points, so the arm's kinematic residuals add to the "
                   "scatter and only larger changes are significant; give --calibration the "
                   "result.json inside the calibration's whole run folder")
    prov = calibration.get("provenance")
    made_with = prov.get("config_sha256") if isinstance(prov, dict) else None
    if made_with is None:
        out.append(f"{calibration['_path']}: no provenance.config_sha256: cannot tell which "
                   "configuration made this calibration")
    elif made_with != cfg.sha256:
        where = prov.get("config_path") if isinstance(prov, dict) else None
        out.append(f"{calibration['_path']} was made with another configuration"
                   f"{f' ({where})' if isinstance(where, str) else ''}, config sha256 "
                   f"{str(made_with)[:12]}…; {cfg.path} has {cfg.sha256[:12]}…: make sure it is the "
                   "same robot, tool and tracker set-up")
    return out


def evaluate(cfg: RunConfig, points: list[MeasuredPoint], calibration: dict[str, Any],
             journal: Path | None = None) -> dict[str, Any]:
    from robcal.procedure.check.iso9283 import evaluate_iso9283
    from robcal.procedure.design.generate import iso9283_poses

    all_points = points
    points = [p for p in points if p.phase in ("home", "verify")]
    drift = assess_drift(cfg, points, calibration, journal)
    # with the tracker located from the monuments, the stored base is predicted through its new
    # place: tracker_from_base now = tracker_from_cell (located) · cell_from_base (stored)
    tfb = np.asarray(calibration["tracker_from_base"], dtype=float)
    stored_cfb = (calibration.get("cell_frame") or {}).get("cell_from_base")
    located = (drift.get("tracker_location") or {}).get("cell_from_tracker")
    predicted_through = "the stored tracker_from_base (tracker assumed fixed)"
    if located is not None and stored_cfb is not None:
        from robcal.geometry import Pose

        tfb = (Pose.from_matrix(np.asarray(located, dtype=float)).inverse()
               @ Pose.from_matrix(np.asarray(stored_cfb, dtype=float))).matrix
        predicted_through = "the tracker located from the monuments and the stored cell_from_base"
    effective = {**calibration, "tracker_from_base": tfb.tolist()}
    iso = evaluate_iso9283(cfg, all_points, effective, iso9283_poses(cfg))
    tcp = np.asarray(calibration["tcp_mm"], dtype=float)
    robot = np.array([p.base_from_flange.apply(tcp) for p in points])
    tracker = np.array([p.tracker_mm for p in points])
    v = verify(tfb, robot, tracker, tolerance_mm=cfg.solver.tolerance_mm)
    mean = v.errors_xyz_mm.mean(axis=0)
    calib_ver = calibration.get("verification") or {}
    recalibrate = (not v.passed) or bool(drift.get("beyond_tolerance"))
    return {
        "check": {
            "calibration": calibration["_path"], "calibration_sha256": calibration["_sha256"],
            "calibration_created_utc": calibration.get("created_utc"),
            "labels": [p.label for p in points], **v.as_dict(),
            "mean_error_xyz_mm": mean.tolist(), "predicted_through": predicted_through,
            "tracker_from_base_used": tfb.tolist(),
            "calibration_verification_rmse_mm": calib_ver.get("rmse_mm"),
            "warnings": list(calibration.get("_warnings", [])),
            "verdict": ("recalibrate" if recalibrate else "holds") + f": RMSE {v.rmse_mm:.4f} mm, max "
                       f"{v.max_error_mm:.4f} mm (tolerance {cfg.solver.tolerance_mm:g} mm on every point)"
                       + ("; base moved beyond the tolerance" if v.passed and recalibrate else "")
                       + ("; but the calibration's own verification failed" if calib_ver.get("n_points")
                          and calib_ver.get("passed") is False else ""),
        },
        "drift": drift,
        "iso9283": iso,
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "cell": cfg.name, "robcal_version": __version__,
        "config": cfg.path, "config_sha256": cfg.sha256,
        "exit_code": EXIT_RECALIBRATE if recalibrate else EXIT_HOLDS,
    }


def assess_drift(cfg: RunConfig, points: list[MeasuredPoint], calibration: dict[str, Any],
                 journal: Path | None = None) -> dict[str, Any]:
    """The change of the base (and TCP) since the calibration, with its significance
    (procedure/check/drift.py): in the cell frame when the monuments located the tracker both then
    and now, else assuming a fixed tracker (and saying so)."""
    from robcal.errors import RobcalError
    from robcal.procedure.check.drift import Frame, assess, reference_from_run
    from robcal.procedure.outputs.result import noise_model, tracker_noise
    from robcal.procedure.setup.monuments import Location, locate_tracker, monuments_from_journal

    noise = noise_model(cfg)
    then = now = None
    tracker = ("assumed fixed since the calibration (no [cell.monuments]): a tracker that was "
               "moved shows as a moved base")
    location: dict[str, Any] | None = None
    if cfg.cell is not None:
        stored = (calibration.get("cell_frame") or {}).get("location")
        measured = monuments_from_journal(journal) if journal is not None and journal.exists() else {}
        try:
            if not stored:
                raise RobcalError("the calibration has no monument location (made without [cell.monuments]?)")
            loc_then = Location.from_json(stored)
            loc_now = locate_tracker(cfg.cell, measured, tracker_noise(cfg))
            then = Frame(loc_then.cell_from_tracker, loc_then.covariance)
            now = Frame(loc_now.cell_from_tracker, loc_now.covariance)
            location = loc_now.to_json()
            tracker = (f"located from {len(loc_now.used)} monuments ({', '.join(loc_now.used)}), RMSE "
                       f"{loc_now.rmse_mm:.3f} mm; the change is in the cell frame")
            if loc_now.warnings:
                tracker += "; " + "; ".join(loc_now.warnings)
        except RobcalError as exc:
            tracker = (f"NOT located from the monuments ({exc}): assumed fixed since the calibration; "
                       "a moved tracker shows as a moved base")
    out = assess(points, calibration, noise=noise, tolerance_mm=cfg.solver.tolerance_mm,
                 reference=reference_from_run(calibration), frame_then=then, frame_now=now,
                 alpha=cfg.check.alpha)
    out["tracker"] = tracker
    if location is not None:
        out["tracker_location"] = location
    return out


def append_history(path: str | Path, result: dict[str, Any]) -> Path:
    p = Path(path)
    new = not p.exists() or p.stat().st_size == 0
    c = result["check"]
    with open(p, "a", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        if new:
            w.writerow(HISTORY_HEADER)
        w.writerow([result["utc"], result["config"], c["calibration_sha256"][:16], c["n_points"],
                    f"{c['rmse_mm']:.5f}", f"{c['max_error_mm']:.5f}",
                    *(f"{x:.5f}" for x in c["mean_error_xyz_mm"]), c["tolerance_mm"],
                    "yes" if c["passed"] else "no"])
    return p


def finish_check(cfg: RunConfig, outcome: Any, calibration: dict[str, Any],
                 history: str | Path | None, *, simulated: bool = False) -> tuple[dict[str, Any], Path]:
    res = evaluate(cfg, outcome.points, calibration, Path(outcome.out_dir) / "journal.jsonl")
    res["devices"] = outcome.devices
    res["simulated"] = simulated
    out = write_json(res, Path(outcome.out_dir) / "check.json")
    if history is not None:
        append_history(history, res)
    return res, out


def check_summary_lines(res: dict[str, Any]) -> list[str]:
    """The check's outcome for the terminal (the first line starts with holds / recalibrate)."""
    lines = [f"check: {res['check']['verdict']}"]
    drift = res.get("drift") or {}
    if drift.get("assessed"):
        lines.append(f"drift: {drift['verdict']}")
    elif drift:
        lines.append(f"drift: not assessed: {drift.get('reason')}")
    if drift.get("tracker"):
        lines.append(f"tracker: {drift['tracker']}")
    from robcal.procedure.check.iso9283 import iso_lines

    return lines + iso_lines(res.get("iso9283"))


def check_summary_json(res: dict[str, Any], path: Path, stored: str | None) -> dict[str, Any]:
    """``robcal check --json``: one object for a plant's MES (the full record is check.json)."""
    c, d, iso = res["check"], res.get("drift") or {}, res.get("iso9283") or {}
    return {
        "cell": res.get("cell"), "utc": res.get("utc"), "exit_code": res["exit_code"],
        "holds": res["exit_code"] == EXIT_HOLDS, "verdict": c["verdict"],
        "passed": c["passed"], "rmse_mm": c["rmse_mm"], "max_error_mm": c["max_error_mm"],
        "tolerance_mm": c["tolerance_mm"], "n_points": c["n_points"],
        "moved": d.get("verdict_short"), "drift": d.get("verdict"),
        "shift_mm": d.get("translation_mm"), "rotation_arcsec": d.get("rotation_arcsec"),
        "max_displacement_mm": d.get("max_displacement_mm"), "tcp_change_mm": d.get("tcp_change_mm"),
        "ap_mm": iso.get("ap_mm"), "rp_mm": iso.get("rp_mm"), "rp_tracker_mm": iso.get("rp_tracker_mm"),
        "warnings": list(c.get("warnings", [])) + list(iso.get("warnings", [])),
        "check_json": str(path), "history": stored,
        "calibration_sha256": c.get("calibration_sha256"), "config_sha256": res.get("config_sha256"),
    }
