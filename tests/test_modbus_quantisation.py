"""Is the uncertainty honest for a coarse register map? The robot's reported poses are rounded
to a map's steps (0.05 mm, 0.5 mrad: coarser than the tracker's noise); over many simulated
cells the truth must fall inside the reported 95 % region at the nominal rate when the
quantisation term q/√12 is in the noise model, and not without it.

The cells have no kinematic errors and no tracker systematics (only the tracker's noise, the
arm's repeatability and the rounding), so the fit's own covariance is the whole budget. The
targets are moved off the map's grid by a random fraction of a millimetre and a few mrad (as
generated poses are): a target on the grid is reported with no rounding error, and targets that
share a coordinate's fraction share its rounding error, which no per-point noise term models.
The solve is the production code (procedure.result), fed the resolution the way a run
journals it (``devices.robot_resolution``).
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest

from robcal.geometry import Pose, exp_so3, kuka_abc_deg_to_matrix, matrix_to_kuka_abc_deg
from robcal.mocks.serve import build_cell
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.outputs.compare import truth_comparison
from robcal.procedure.outputs.result import reading_sigma_mm, solve_points
from robcal.procedure.setup.config import load_config, parse_config
from robcal.procedure.setup.steps import MeasuredPoint, pose_to_json

SMALL = Path(__file__).parent / "procedure_data" / "modbus_small.toml"
Q_MM, Q_RAD = 0.05, 5e-4
N_CELLS = 30


def rounded(pose: Pose) -> Pose:
    """The pose as a map with 0.05 mm and 0.5 mrad steps (A, B, C) reports it."""
    t = np.round(pose.translation_mm / Q_MM) * Q_MM
    abc = np.radians(matrix_to_kuka_abc_deg(pose.rotation))
    abc = np.degrees(np.round(abc / Q_RAD) * Q_RAD)
    return Pose(kuka_abc_deg_to_matrix(*abc), t)


def simulate(cfg, seed: int):
    mock = copy.deepcopy(cfg.mock)
    mock["seed"] = seed
    cell = build_cell(mock)
    rng = np.random.default_rng(seed)
    points = []
    targets = resolve_targets(cfg.procedure)
    for phase in ("axis", "tcp", "sample", "verify"):
        for t in targets[phase]:
            off_grid = Pose(exp_so3(rng.normal(0.0, 0.003, 3)) @ t.pose.rotation,
                            t.pose.translation_mm + rng.uniform(-0.5, 0.5, 3))
            q = cell.robot.move_to(off_grid)
            cell.clock.advance(2.0)
            r = cell.tracker.measure(1.0)
            assert r.status == "ok"
            flange = rounded(cell.robot.flange_nominal())
            rec = {"base_from_flange": pose_to_json(flange), "joints_rad": list(q)}
            trk = {"x_mm": r.xyz_mm[0], "y_mm": r.xyz_mm[1], "z_mm": r.xyz_mm[2]}
            points.append(MeasuredPoint(t.phase, t.index, t.label, 0, flange, np.asarray(q),
                                        np.asarray(r.xyz_mm), rec, trk))
    return points, cell.truth


@pytest.mark.slow
def test_quantisation_term_keeps_the_coverage_honest() -> None:
    raw = copy.deepcopy(load_config(SMALL).raw)
    raw["solver"].pop("robot_errors")
    raw["mock"]["robot"].update(joint_offset_sigma_deg=0.0, link_error_sigma_mm=0.0)
    raw["mock"]["tracker"] = {"systematics_scale": 0.0}
    cfg = parse_config(raw, file="no-kinematic-errors")
    devices = {"robot_resolution": {"pose_mm": Q_MM, "angle_rad": Q_RAD}}
    d2_with, d2_without = [], []
    for seed in range(N_CELLS):
        points, truth = simulate(cfg, 7000 + seed)
        with_q = solve_points(cfg, points, devices)
        without_q = solve_points(cfg, points)
        d2_with.append(truth_comparison(with_q, truth.tracker_from_base, truth.tcp_mm)["mahalanobis_d2"])
        d2_without.append(truth_comparison(without_q, truth.tracker_from_base, truth.tcp_mm)
                          ["mahalanobis_d2"])
    sigma_q = reading_sigma_mm(devices, 96.0)
    assert 0.015 < sigma_q < 0.025  # comparable to the tracker's noise at 3.6 m
    # with the term the squared Mahalanobis distance of the truth averages its 9 degrees of
    # freedom (the mean of 30 χ²₉ has σ ≈ 0.77: bounds at about −3σ / +4σ) ...
    assert 6.7 < float(np.mean(d2_with)) < 12.1, np.round(sorted(d2_with), 1)
    # ... without it the fit claims more than the rounded readings can give
    assert float(np.mean(d2_without)) > 1.5 * float(np.mean(d2_with)), (np.mean(d2_without), np.mean(d2_with))
