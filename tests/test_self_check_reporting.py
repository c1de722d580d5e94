"""What the budget's self-check reports, for one simulated cell whose arm is 2× worse than the
prior (fast; the statistics are in test_uncertainty_coverage.py): result keys with numbers,
the terminal line and the report section; and a prior too large is reported as such."""

from __future__ import annotations

import copy

import numpy as np
import pytest
from scipy import stats
from test_uncertainty_coverage import _config, _simulate

from robcal.procedure.design.reach import kinematics_of
from robcal.procedure.outputs.report import _self_check_html
from robcal.procedure.outputs.result import headline_covariance, noise_model, solve_points
from robcal.procedure.outputs.summary import summary_lines


def _headline(robot: dict[str, float], seed: int) -> dict:
    cfg = _config(robot, {})
    points, _ = _simulate(cfg, seed)
    cal = solve_points(cfg, points)
    head = headline_covariance(cfg, points, cal, arm=kinematics_of(cfg.robot.model),
                               noise=noise_model(cfg))
    return copy.deepcopy(head) | {"tcp_mm": cal.tcp_mm.tolist()}


def test_an_arm_worse_than_the_prior_is_reported_with_its_numbers() -> None:
    h = _headline({"joint_offset_sigma_deg": 0.03, "link_error_sigma_mm": 0.3}, 7)  # 3×
    sc = h["uncertainty_self_check"]
    assert sc["robot_prior"]["rejected"] is True and sc["robot_prior"]["estimate"] > 2.0
    assert sc["robot_prior"]["p_value"] < 0.05
    assert sc["observed_weighted_cost"] > sc["expected_weighted_cost"]
    assert sc["dof_residuals"] == 3 * 19 - 9 and 0 < sc["dof_outside_prior"] < sc["dof_residuals"]
    assert "LARGER than [solver.robot_errors]" in sc["verdict"]
    # the headline is the scaled budget: the kinematic term × the scale, the fit's × the noise's
    cov = np.array(h["covariance"])
    expect = (sc["noise"]["scale_used"] * np.array(h["covariance_fit"])
              + sc["robot_prior"]["scale_used"] * np.array(h["covariance_robot_kinematics"]))
    np.testing.assert_allclose(cov, expect, rtol=1e-9, atol=1e-15)
    # k and the region from the effective degrees of freedom (Student t, F)
    nu = sc["dof_eff"]
    assert h["uncertainty"]["k"] == pytest.approx(stats.t.ppf(0.975, nu))
    assert h["region_d2_95"] == pytest.approx(9 * stats.f.ppf(0.95, 9, nu))
    assert h["uncertainty"]["translation_expanded_mm"] == pytest.approx(
        (h["uncertainty"]["k"] * np.sqrt(np.diag(cov)[3:6])).tolist())
    line = [ln for ln in summary_lines(h) if ln.startswith("uncertainty self-check: ")]
    assert line == ["uncertainty self-check: " + sc["verdict"]]
    html = _self_check_html(h)
    assert "robot kinematic prior" in html and "disagrees" in html and f"{nu:.1f} effective dof" in html


def test_a_prior_larger_than_the_arm_is_reported_too() -> None:
    h = _headline({"joint_offset_sigma_deg": 0.002, "link_error_sigma_mm": 0.02}, 3)  # 0.2×
    sc = h["uncertainty_self_check"]
    assert sc["robot_prior"]["rejected"] is True and sc["robot_prior"]["estimate"] < 0.5
    assert "SMALLER than [solver.robot_errors]" in sc["verdict"]
