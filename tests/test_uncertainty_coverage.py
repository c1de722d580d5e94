"""Is the reported uncertainty honest when the user's prior is wrong? (issue 11)

The budget must not be checked against a world built from its own model. Every simulated cell
here differs from what the solver is told: the arm's errors 2× or 0.5× the
``[solver.robot_errors]`` prior, or of kinds the prior does not list (joint-axis tilts,
gear-ratio errors), the tracker noisier than ``[solver.noise]`` says, the tracker's systematics
larger than the cell's defaults. Over 150 such cells the truth must fall inside the reported
95 % region at a rate consistent with 95 % (two-sided), and the probability-integral transform
of each d² through the reported distribution must average ½ (two-sided). d² is computed here
from the truth and the reported covariance, not taken from the result.

The negative control, a prior 0.5× the arm's errors combined without the self-check (fit
covariance + kinematic covariance, as before the self-check existed), must fail the same bounds.

The measurements come straight from the simulated cell (no sockets: the dry-run tests cover
the devices; verify points are not measured, the fit does not use them); the solve and the
budget are the production code, on the shipped dry-run config's procedure.
"""

from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy import stats
from scipy.spatial.transform import Rotation

from robcal.mocks.serve import build_cell
from robcal.procedure.design.reach import kinematics_of
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.outputs.result import headline_covariance, noise_model, solve_points
from robcal.procedure.setup.config import RunConfig, load_config, parse_config
from robcal.procedure.setup.steps import MeasuredPoint, pose_to_json

SHIPPED = Path(__file__).resolve().parents[1] / "configs" / "kr16_geocom_dryrun.toml"

#: (name, number of cells, [mock.robot] overrides, [mock.tracker] overrides); the solver's
#: prior is the shipped one (joint offsets 0.01°, links 0.1 mm, no tilts, no gear errors) and its
#: noise model too (range 6 µm, angles 5 µrad, repeatability 11 µm)
WORLDS: list[tuple[str, int, dict[str, float], dict[str, float]]] = [
    ("arm 2x the prior", 30, {"joint_offset_sigma_deg": 0.02, "link_error_sigma_mm": 0.2}, {}),
    ("arm 0.5x the prior", 25, {"joint_offset_sigma_deg": 0.005, "link_error_sigma_mm": 0.05}, {}),
    ("joint offsets 2x, links 0.5x", 15, {"joint_offset_sigma_deg": 0.02, "link_error_sigma_mm": 0.05}, {}),
    ("axis tilts 0.01 deg (not in the prior)", 20, {"axis_tilt_sigma_deg": 0.01}, {}),
    ("gear-ratio errors 100 ppm (not in the prior)", 20, {"gear_ratio_sigma_ppm": 100.0}, {}),
    ("tracker noise 2x the model", 20, {},
     {"range_sigma_um": 10.0, "range_sigma_um_per_m": 0.3, "transverse_sigma_um": 15.0,
      "transverse_sigma_um_per_m": 6.0}),
    ("tracker systematics 3x, arm 1.5x", 20,
     {"joint_offset_sigma_deg": 0.015, "link_error_sigma_mm": 0.15}, {"systematics_scale": 3.0}),
]


def _config(robot: dict[str, float], tracker: dict[str, float], prior_scale: float = 1.0) -> RunConfig:
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["solver"]["monte_carlo"] = 0
    raw["procedure"].pop("verify_generate", None)
    raw["mock"]["robot"].update(robot)
    raw["mock"].setdefault("tracker", {}).update(tracker)
    for key in ("joint_offset_sigma_deg", "link_error_sigma_mm"):
        raw["solver"]["robot_errors"][key] *= prior_scale
    return parse_config(raw, file="coverage-world")


def _simulate(cfg: RunConfig, seed: int) -> tuple[list[MeasuredPoint], Any]:
    mock = copy.deepcopy(cfg.mock)
    mock["seed"] = seed
    cell = build_cell(mock)
    targets = resolve_targets(cfg.procedure)
    points = []
    for phase in ("axis", "tcp", "sample"):
        for t in targets[phase]:
            q = cell.robot.move_to(t.pose)
            cell.clock.advance(2.0)
            r = cell.tracker.measure(cfg.tracker.measure_duration_s)
            assert r.status == "ok", r.message
            flange = cell.robot.flange_nominal()
            rec = {"base_from_flange": pose_to_json(flange), "joints_rad": list(q)}
            points.append(MeasuredPoint(t.phase, t.index, t.label, 0, flange, np.asarray(q),
                                        np.asarray(r.xyz_mm), rec, {}))
    return points, cell.truth


def _d2(cal: Any, truth: Any, cov: np.ndarray) -> float:
    """The truth's squared Mahalanobis distance from the estimate under ``cov`` (9 dof)."""
    r_hat = np.asarray(cal.tracker_from_base)[:3, :3]
    e = np.concatenate([
        Rotation.from_matrix(truth.tracker_from_base.rotation @ r_hat.T).as_rotvec(),  # R_true = exp(δθ) R̂
        truth.tracker_from_base.translation_mm - np.asarray(cal.tracker_from_base)[:3, 3],
        np.asarray(truth.tcp_mm) - np.asarray(cal.tcp_mm)])
    return float(e @ np.linalg.solve(cov, e))


def _cells(robot: dict[str, float], tracker: dict[str, float], n: int, seed0: int, *,
           prior_scale: float = 1.0) -> list[tuple[float, float, float, float]]:
    """Per cell: (d² with the reported covariance, its PIT through the reported distribution,
    d² with fit + prior unscaled (no self-check), its PIT through χ²₉)."""
    cfg = _config(robot, tracker, prior_scale)
    out = []
    for s in range(n):
        points, truth = _simulate(cfg, seed0 + s)
        cal = solve_points(cfg, points)
        h = headline_covariance(cfg, points, cal, arm=kinematics_of(cfg.robot.model),
                               noise=noise_model(cfg))
        d2 = _d2(cal, truth, np.array(h["covariance"]))
        nu = h["uncertainty_self_check"]["dof_eff"]
        pit = stats.chi2.cdf(d2, 9) if nu is None else stats.f.cdf(d2 / 9.0, 9, nu)
        # the reported 95 % region is exactly the 0.95 level of that distribution
        assert (pit <= 0.95) == (d2 <= h["region_d2_95"]) or abs(d2 - h["region_d2_95"]) < 1e-6
        naive = np.array(h["covariance_fit"]) + np.array(h["covariance_robot_kinematics"])
        d2n = _d2(cal, truth, naive)
        out.append((d2, float(pit), d2n, float(stats.chi2.cdf(d2n, 9))))
    return out


def _honest(pits: np.ndarray) -> tuple[bool, str]:
    """Coverage of the 95 % region consistent with 95 % (binomial, two-sided, 0.1 % each side)
    and the mean PIT within 0.5 ± 3.5σ (σ = 1/√(12 n)); a slightly conservative budget (unknown
    error types are absorbed into the scales) is allowed 1σ more on the low side."""
    n = len(pits)
    inside = int(np.sum(pits <= 0.95))
    sd = 1.0 / np.sqrt(12 * n)
    mean = float(np.mean(pits))
    ok_cov = stats.binom.cdf(inside, n, 0.95) > 1e-3 and stats.binom.sf(inside - 1, n, 0.95) > 1e-3
    ok_mean = 0.5 - 4.5 * sd < mean < 0.5 + 3.5 * sd
    return ok_cov and ok_mean, f"{inside}/{n} inside, mean PIT {mean:.3f} (0.5 ± {sd:.3f})"


@pytest.mark.slow
@pytest.mark.timeout(900)  # about 25 s of CPU; the wall time follows the machine's load
def test_reported_uncertainty_is_honest_when_the_prior_is_wrong() -> None:
    pits: list[float] = []
    lines = []
    for k, (name, n, robot, tracker) in enumerate(WORLDS):
        cells = _cells(robot, tracker, n, 20000 + 1000 * k)
        p = np.array([c[1] for c in cells])
        pits += p.tolist()
        lines.append(f"{name}: {int(np.sum(p <= 0.95))}/{n} inside, mean PIT {p.mean():.2f}, "
                     f"without the self-check {sum(c[3] <= 0.95 for c in cells)}/{n}")
    assert len(pits) >= 150
    ok, what = _honest(np.array(pits))
    assert ok, what + "\n" + "\n".join(lines)
    print(what, *lines, sep="\n")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_negative_control_a_halved_prior_without_the_self_check_fails_the_same_bounds() -> None:
    """The arm as the shipped mock draws it, the prior halved: fit + prior as stated (the budget
    before the self-check) is over-confident and must fail; with the self-check it must not."""
    cells = _cells({}, {}, 40, 40000, prior_scale=0.5)
    ok_naive, what_naive = _honest(np.array([c[3] for c in cells]))
    assert not ok_naive, "the negative control passed: the bounds cannot tell a wrong budget: " + what_naive
    ok, what = _honest(np.array([c[1] for c in cells]))
    assert ok, what
    print("without the self-check:", what_naive, "| with it:", what)
