"""Shared by the in-process tests of the identification: measure a procedure's targets in the
simulated cell directly (no sockets, no drivers): the arm moves to each target, the tracker
measures for the spec's base measurement time (1 s, as ``[solver.noise]`` states the noise),
and each point is recorded as the procedure records it (flange pose, joints, tracker point)."""

from __future__ import annotations

import copy
from typing import Any

import numpy as np

from robcal.mocks.serve import build_cell
from robcal.procedure.design.reach import reach_filter
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.setup.steps import MeasuredPoint, pose_to_json


def measure_in_cell(cfg: Any) -> tuple[list[MeasuredPoint], Any]:
    """(every phase's points in plan order, the cell's truth) for the run config ``cfg``."""
    cell = build_cell(copy.deepcopy(cfg.mock))
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg))
    points = []
    for phase in ("axis", "tcp", "sample", "verify"):
        for t in targets[phase]:
            q = cell.robot.move_to(t.pose)
            cell.clock.advance(2.0)
            r = cell.tracker.measure(1.0)
            assert r.status == "ok", r.message
            flange = cell.robot.flange_nominal()
            rec = {"base_from_flange": pose_to_json(flange), "joints_rad": list(q)}
            points.append(MeasuredPoint(t.phase, t.index, t.label, 0, flange, np.asarray(q),
                                        np.asarray(r.xyz_mm), rec, {}))
    return points, cell.truth
