"""result.json's ``cell_frame``: the tracker located from the monuments a run measured, and the
robot base in the cell frame (``cell_from_base``, mm) with its covariance from both fits."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from robcal.errors import RobcalError
from robcal.procedure.outputs.formats import kuka_frame
from robcal.procedure.setup.monuments import (
    MonumentsConfig,
    cell_from_base,
    locate_tracker,
    monuments_from_journal,
)
from robcal.solver import TrackerNoise
from robcal.solver.calibrate import Calibration


def cell_section(cell: MonumentsConfig, out: Path, cal: Calibration, covariance: Any,
                 noise: TrackerNoise | None) -> dict[str, Any]:
    """With ``[cell.monuments]`` (``cell``): the tracker located from the monuments journaled in
    ``out/journal.jsonl`` with the tracker's own ``noise``, and ``cell_from_base`` from the
    run's ``tracker_from_base`` (``cal``) and its ``covariance`` (the result's, 9×9)."""
    measured = monuments_from_journal(out / "journal.jsonl") if (out / "journal.jsonl").exists() else {}
    seen = {k: v.tolist() for k, v in measured.items()}
    try:
        loc = locate_tracker(cell, measured, noise)
    except RobcalError as exc:
        return {"located": False, "reason": str(exc), "measured": seen}
    cov6 = np.asarray(covariance, dtype=float)[:6, :6]
    pose, cov = cell_from_base(loc, cal.pose, cov6)
    return {"located": True, "location": loc.to_json(), "measured": seen,
            "cell_from_base": pose.matrix.tolist(), "cell_from_base_covariance": cov.tolist(),
            "cell_from_base_kuka": kuka_frame(pose), "warnings": list(loc.warnings)}


__all__ = ["cell_section"]
