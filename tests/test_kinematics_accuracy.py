"""What the identification buys, measured on the shipped kinematics dry-run's cell and on held-out
cells (the same config with other ``[mock].seed``), in-process (no sockets: the simulated cell is
driven directly, the same cell the mocks serve).

Expected values come from the cell's truth and the config's stated noise, never from the code
under test: the base error against the truth re-expressed in the identified model (the drawn
arm's redundant first-joint and tool errors absorbed into its frames, which no measurement can
tell apart), the base + TCP fit's error against the drawn truth, and the noise floor: the RMS
at the verification points of the measured point minus the true arm's (the repeatability and
the tracker's noise as they fell in that cell).
"""

from __future__ import annotations

import copy
import math
from pathlib import Path

import numpy as np
import pytest
from incell import measure_in_cell
from scipy import stats

from robcal.kinematics import nominal
from robcal.procedure.outputs.kinematics import kinematics_section, truth_comparison
from robcal.procedure.outputs.result import noise_model, solve_points
from robcal.procedure.setup.config import load_config, parse_config

SHIPPED = Path(__file__).resolve().parents[1] / "configs" / "kr16_geocom_kinematics_dryrun.toml"


def _measure(seed: int | None = None, **kinematics):
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["solver"]["monte_carlo"] = 0
    raw["procedure"]["kinematics"].update(kinematics)
    if seed is not None:
        raw["mock"]["seed"] = seed
    cfg = parse_config(raw, file=str(SHIPPED))
    points, truth = measure_in_cell(cfg)
    cal = solve_points(cfg, [p for p in points if p.phase != "verify"])
    section = kinematics_section(cfg, points, cal, noise_model(cfg), nominal(cfg.robot.model))
    base_tcp = _drawn(cal, truth)
    return cfg, points, cal, section, truth_comparison(section, truth, cal, base_tcp), truth


def _drawn(cal, truth) -> dict:
    from robcal.procedure.outputs.compare import truth_comparison as base_tcp_truth

    return base_tcp_truth(cal, truth.tracker_from_base, truth.tcp_mm)


def _noise_floor_mm(cell_truth, points) -> float:
    """RMS over the verification points of measured − the true arm's point (truth side only)."""
    from robcal.solver.identify import fk_batch

    ver = [p for p in points if p.phase == "verify"]
    rf, pf = fk_batch(cell_truth.robot_true, np.array([p.joints_rad for p in ver]))
    true = cell_truth.tracker_from_base.apply(np.einsum("nij,j->ni", rf, cell_truth.tcp_mm) + pf)
    d = np.array([p.tracker_mm for p in ver]) - true
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))))


@pytest.fixture(scope="module")
def shipped():
    return _measure()


def test_shipped_cell_base_is_3x_closer_to_the_truth_than_the_base_and_tcp_fit(shipped) -> None:
    _cfg, _points, cal, section, cmp, _truth = shipped
    m, bt = cmp["model_frame"], cmp["base_tcp_fit_vs_model_frame"]
    assert m["reexpressed_rms_mm"] < 1e-6  # the drawn arm is exactly the identified parametrisation
    # against the truth of its own model, and the base + TCP fit against either truth
    drawn = _drawn(cal, _truth)
    assert min(drawn["base_error_mm"], bt["base_error_mm"]) >= 3.0 * m["base_error_mm"], (drawn, m)
    assert min(drawn["base_error_arcsec"], bt["base_error_arcsec"]) >= 3.0 * m["base_error_arcsec"]
    assert m["truth_inside_95"], m
    assert cmp["nominal_frame"]["truth_inside_95"]
    assert section["uncertainty"]["translation_expanded_mm"] < section["uncertainty_nominal_frame"][
        "translation_expanded_mm"]


def test_shipped_cell_verification_is_within_1_5x_of_the_noise(shipped) -> None:
    _cfg, points, _cal, section, _cmp, truth = shipped
    v = section["verification"]
    floor = _noise_floor_mm(truth, points)
    assert v["identified"]["rmse_mm"] <= 1.5 * floor, (v["identified"]["rmse_mm"], floor)
    # and the base + TCP fit is not: the arm's own errors dominate it (what the phase is for)
    assert v["base_tcp_only"]["rmse_mm"] > 1.5 * floor


@pytest.mark.slow
def test_held_out_cells_base_3x_closer_and_truth_inside_at_the_nominal_rate() -> None:
    """Eight cells drawn anew (arm errors, repeatability and tracker noise): RMS over the cells
    of the base errors, the verification within 1.5× of the noise in each, coverage at 95 %."""
    e_id, e_bt, a_id, a_bt = [], [], [], []
    inside = 0
    seeds = range(1, 9)
    for seed in seeds:
        _cfg, points, _cal, section, cmp, truth = _measure(seed)
        m, bt = cmp["model_frame"], cmp["base_tcp_fit_vs_model_frame"]
        e_id.append(m["base_error_mm"])
        a_id.append(m["base_error_arcsec"])
        e_bt.append(bt["base_error_mm"])
        a_bt.append(bt["base_error_arcsec"])
        inside += m["truth_inside_95"]
        assert section["verification"]["identified"]["rmse_mm"] <= 1.5 * _noise_floor_mm(truth, points)

    def rms(v: list[float]) -> float:
        return math.sqrt(float(np.mean(np.square(v))))

    print(f"base RMS over {len(seeds)} cells: identified {rms(e_id) * 1000:.0f} µm / {rms(a_id):.1f}″, "
          f"base + TCP fit {rms(e_bt) * 1000:.0f} µm / {rms(a_bt):.1f}″; inside 95 %: {inside}")
    assert rms(e_bt) >= 3.0 * rms(e_id)
    assert rms(a_bt) >= 3.0 * rms(a_id)
    assert inside >= stats.binom.ppf(0.005, len(seeds), 0.95)
