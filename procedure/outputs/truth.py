"""A dry-run's result against the simulated cell's truth: result.json's ``dry_run``."""

from __future__ import annotations

from typing import Any

from robcal.procedure.outputs.compare import truth_comparison
from robcal.procedure.outputs.kinematics import truth_comparison as kinematics_truth
from robcal.solver.calibrate import Calibration


def dry_run_comparison(truth: Any, *, wall_time_s: float | None = None) -> Any:
    """The ``extra`` of :func:`robcal.procedure.outputs.result.finish_run` for a simulated cell:
    result.json's ``dry_run``, the estimate against ``truth`` (``tracker_from_base``, ``tcp_mm``;
    with ``robot_nominal`` and ``robot_true`` also the identified kinematics,
    :func:`robcal.procedure.outputs.kinematics.truth_comparison`)."""

    def extra(cal: Calibration, res: dict[str, Any]) -> dict[str, Any]:
        cmp = truth_comparison(cal, truth.tracker_from_base, truth.tcp_mm, res["covariance"],
                               res.get("region_d2_95"))
        if res.get("kinematics") and getattr(truth, "robot_true", None) is not None:
            cmp["kinematics"] = kinematics_truth(res["kinematics"], truth, cal, cmp)
        if wall_time_s is not None:
            cmp["wall_time_s"] = wall_time_s
        return {"dry_run": cmp}

    return extra


__all__ = ["dry_run_comparison"]
