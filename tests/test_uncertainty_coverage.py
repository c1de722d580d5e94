"""Is the reported uncertainty honest? Over many simulated cells (different true arms drawn from
the kinematic error model, tracker noise drawn fresh), the truth must fall inside the reported
95 % region about 95 % of the time — with the robot-error budget. Without it (tracker noise
only), the same fits are shown to be over-confident.

The measurements come straight from the simulated cell (no sockets: the dry-run tests cover
the devices); the procedure, the solve and the budget are the production code.
"""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from robcal.mocks.serve import build_cell
from robcal.procedure.config import load_config, parse_config
from robcal.procedure.plans import resolve_targets
from robcal.procedure.result import headline_covariance, solve_points, truth_comparison
from robcal.procedure.steps import MeasuredPoint, pose_to_json

SMALL = Path(__file__).parent / "procedure_data" / "dryrun_small.toml"
N_CELLS = 40


def _simulate(cfg, seed: int) -> tuple[list[MeasuredPoint], object]:
    mock = copy.deepcopy(cfg.mock)
    mock["seed"] = seed
    cell = build_cell(mock)
    targets = resolve_targets(cfg.procedure)
    points = []
    for phase in ("axis", "tcp", "sample", "verify"):
        for t in targets[phase]:
            q = cell.robot.move_to(t.pose)
            cell.clock.advance(2.0)
            r = cell.tracker.measure(1.0)
            assert r.status == "ok", r.message
            flange = cell.robot.flange_nominal()
            rec = {"base_from_flange": pose_to_json(flange), "joints_rad": list(q)}
            trk = {"x_mm": r.xyz_mm[0], "y_mm": r.xyz_mm[1], "z_mm": r.xyz_mm[2]}
            points.append(MeasuredPoint(t.phase, t.index, t.label, 0, flange, np.asarray(q),
                                        np.asarray(r.xyz_mm), rec, trk))
    return points, cell.truth


@pytest.mark.slow
def test_truth_inside_the_reported_95_percent_region_at_the_nominal_rate() -> None:
    cfg = load_config(SMALL)
    raw = copy.deepcopy(cfg.raw)
    raw["solver"].pop("robot_errors")
    cfg_noise_only = parse_config(raw, file="noise-only")
    inside, inside_noise_only = 0, 0
    d2 = []
    for seed in range(N_CELLS):
        points, truth = _simulate(cfg, 5000 + seed)
        cal = solve_points(cfg, points)
        budget = headline_covariance(cfg, points, cal)["covariance"]
        cmp = truth_comparison(cal, truth.tracker_from_base, truth.tcp_mm, budget)
        inside += cmp["truth_inside_95"]
        d2.append(cmp["mahalanobis_d2"])
        naive = headline_covariance(cfg_noise_only, points, cal)["covariance"]
        inside_noise_only += truth_comparison(cal, truth.tracker_from_base, truth.tcp_mm,
                                              naive)["truth_inside_95"]
    # with the budget: the squared Mahalanobis distance of the truth averages its 9 degrees of
    # freedom (the mean of 40 χ²₉ has a standard deviation of 0.67; bounds at about −3σ / +4σ)
    assert 7.0 < float(np.mean(d2)) < 11.7, np.round(sorted(d2), 1)
    # and the coverage is consistent with 95 % (reject only if P(X <= k) < 0.1 % at p = 0.95)
    assert binom.cdf(inside, N_CELLS, 0.95) > 1e-3, (inside, N_CELLS)
    # tracker noise alone (even scaled by the variance factor) misses the robot's systematic errors
    assert inside_noise_only < inside
    print(f"coverage with budget {inside}/{N_CELLS} (mean d² {np.mean(d2):.2f} for 9 dof), "
          f"tracker noise only {inside_noise_only}/{N_CELLS}")
