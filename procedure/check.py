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
import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from robcal.errors import InputFileError
from robcal.procedure.config import RunConfig
from robcal.procedure.outputs import write_result_json
from robcal.procedure.steps import MeasuredPoint
from robcal.solver.verify import verify

HISTORY_HEADER = ["utc", "config", "calibration_sha256", "n_points", "rmse_mm", "max_error_mm",
                  "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm", "passed"]


def load_calibration(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read the calibration: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{p}: line {exc.lineno}: not JSON ({exc.msg})") from exc
    for key in ("tracker_from_base", "tcp_mm"):
        if key not in data:
            raise InputFileError(f"{p}: no {key!r}: expected a robcal result.json")
    m = np.asarray(data["tracker_from_base"], dtype=float)
    if m.shape != (4, 4) or np.asarray(data["tcp_mm"], dtype=float).shape != (3,):
        raise InputFileError(f"{p}: tracker_from_base must be 4×4 and tcp_mm 3 numbers")
    data["_sha256"] = hashlib.sha256(p.read_bytes()).hexdigest()
    data["_path"] = str(p)
    return data


def evaluate(cfg: RunConfig, points: list[MeasuredPoint], calibration: dict[str, Any]) -> dict[str, Any]:
    tfb = np.asarray(calibration["tracker_from_base"], dtype=float)
    tcp = np.asarray(calibration["tcp_mm"], dtype=float)
    robot = np.array([p.base_from_flange.apply(tcp) for p in points])
    tracker = np.array([p.tracker_mm for p in points])
    v = verify(tfb, robot, tracker, tolerance_mm=cfg.solver.tolerance_mm)
    mean = v.errors_xyz_mm.mean(axis=0)
    calib_ver = calibration.get("verification") or {}
    return {
        "check": {
            "calibration": calibration["_path"], "calibration_sha256": calibration["_sha256"],
            "calibration_created_utc": calibration.get("created_utc"),
            "labels": [p.label for p in points], **v.as_dict(),
            "mean_error_xyz_mm": mean.tolist(),
            "calibration_verification_rmse_mm": calib_ver.get("rmse_mm"),
            "verdict": ("holds" if v.passed else "recalibrate") + f": RMSE {v.rmse_mm:.4f} mm, max "
                       f"{v.max_error_mm:.4f} mm (tolerance {cfg.solver.tolerance_mm:g} mm on every point)",
        },
        "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "config": cfg.path, "config_sha256": cfg.sha256,
    }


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
                 history: str | Path | None) -> tuple[dict[str, Any], Path]:
    res = evaluate(cfg, outcome.points, calibration)
    res["devices"] = outcome.devices
    out = write_result_json(res, Path(outcome.out_dir) / "check.json")
    if history is not None:
        append_history(history, res)
    return res, out
