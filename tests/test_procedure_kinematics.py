"""``[procedure.kinematics]`` on the shipped kinematics dry-run's procedure, measured in the simulated cell
in-process (no sockets; the cell's arm has the shipped mock's drawn geometric errors): the
identification's section of result.json, the verification both ways, the config's refusals."""

from __future__ import annotations

import copy
import itertools
from pathlib import Path

import numpy as np
import pytest
from incell import measure_in_cell

from robcal.errors import ConfigError
from robcal.kinematics import nominal
from robcal.procedure.design.reach import reach_filter
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.outputs.kinematics import kinematics_section
from robcal.procedure.outputs.result import noise_model, solve_points
from robcal.procedure.setup.config import load_config, parse_config

SHIPPED = Path(__file__).resolve().parents[1] / "configs" / "kr16_geocom_kinematics_dryrun.toml"


def _raw() -> dict:
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["solver"]["monte_carlo"] = 0
    raw["procedure"]["kinematics"] = {"info_threshold": 10.0, "count": 24}
    return raw


@pytest.fixture(scope="module")
def run():
    cfg = parse_config(_raw(), file="kin-test")
    points, truth = measure_in_cell(cfg)
    cal = solve_points(cfg, [p for p in points if p.phase != "verify"])
    return cfg, points, cal, truth


def test_result_section_names_fixed_parameters_and_gives_offsets(run) -> None:
    cfg, points, cal, _truth = run
    k = kinematics_section(cfg, points, cal, noise_model(cfg), nominal(cfg.robot.model))
    assert len(k["joint_zero_offsets_deg"]) == 6
    assert k["fixed"]["j1.offset_rad"] == "redundant"
    assert k["fixed"]["tool.x_mm"] == "redundant"
    assert k["condition_number"] > 1.0
    # every parameter of the model (per joint: the zero offset, the origin's x/y/z, two axis
    # tilts; the tool's x/y/z) is either identified or named as fixed, never both
    every = {f"j{j}.{p}" for j in range(1, 7)
             for p in ("offset_rad", "origin.x_mm", "origin.y_mm", "origin.z_mm", "tilt_u_rad", "tilt_v_rad")}
    every |= {"tool.x_mm", "tool.y_mm", "tool.z_mm"}
    assert set(k["identified"]) | set(k["fixed"]) == every and not set(k["identified"]) & set(k["fixed"])
    assert k["identified"] and set(k["fixed"].values()) <= {"redundant", "zero prior", "poorly observed"}
    assert all(v["sigma"] > 0 for v in k["identified"].values())
    model = k["identified_model"]
    assert np.array(model["origins"]).shape == (6, 4, 4) and np.array(model["tool"]).shape == (4, 4)
    assert "verification RMSE" in k["summary"]


def test_verification_on_fresh_points_improves_with_the_identified_kinematics(run) -> None:
    cfg, points, cal, _truth = run
    k = kinematics_section(cfg, points, cal, noise_model(cfg), nominal(cfg.robot.model))
    v = k["verification"]
    assert v["points"] == sum(p.phase == "verify" for p in points) > 0
    # the verification points are not in the fit: the identified model predicts them better
    assert v["identified"]["rmse_mm"] < v["base_tcp_only"]["rmse_mm"] / 3.0
    print(k["summary"])
    truth = run[3].tracker_from_base.translation_mm
    print("base error identified", np.linalg.norm(np.array(k["tracker_from_base"]["matrix"])[:3, 3] - truth),
          "base+TCP", np.linalg.norm(np.asarray(cal.tracker_from_base)[:3, 3] - truth))


def test_kinematics_needs_the_prior() -> None:
    raw = _raw()
    raw["solver"].pop("robot_errors")
    with pytest.raises(ConfigError, match=r"\[procedure.kinematics\] needs \[solver.robot_errors\]"):
        parse_config(raw, file="kin-test")


def test_kinematics_threshold_must_be_positive() -> None:
    raw = _raw()
    raw["procedure"]["kinematics"]["info_threshold"] = 0.0
    with pytest.raises(ConfigError, match="info_threshold"):
        parse_config(raw, file="kin-test")


def test_report_shows_the_identification_and_both_verifications(run, tmp_path) -> None:
    from robcal.procedure.outputs.report import write_report

    cfg, points, cal, _truth = run
    k = kinematics_section(cfg, points, cal, noise_model(cfg), nominal(cfg.robot.model))
    res = cal.as_dict() | {"name": "kin", "kinematics": k}
    html = write_report(res, tmp_path).read_text(encoding="utf-8")
    assert "Kinematic identification" in html and "j1.offset_rad (redundant)" in html
    assert (tmp_path / "plots" / "verify_base_tcp.png").stat().st_size > 1000
    assert (tmp_path / "plots" / "verify_kinematics.png").stat().st_size > 1000


def test_designed_poses_stay_in_the_envelope_and_inform_more_than_a_spread(run) -> None:
    """The identification's design: every pose inside the box, reachable, flange axis within
    tilt_deg of home's; its A-criterion beats the 30 verification points spread over the volume
    (more poses, home orientation) added to the same common poses."""
    from robcal.procedure.design.kindesign import generate_kinematics_poses, predicted_trace

    cfg = run[0]
    kin = cfg.procedure.kinematics
    accept = reach_filter(cfg)
    base = resolve_targets(cfg.procedure.__class__(**{**vars(cfg.procedure), "kinematics": None}),
                           accept=accept)
    common = [t.pose for ph in ("axis", "tcp", "sample") for t in base[ph]]
    poses = generate_kinematics_poses(kin, cfg.procedure.home, accept=accept, common=common)
    assert len(poses) == kin.count == 24
    lo, hi = np.array(cfg.safety.box_min_mm), np.array(cfg.safety.box_max_mm)
    z_home = cfg.procedure.home.rotation[:, 2]
    for p in poses:
        assert np.all(p.translation_mm >= lo) and np.all(p.translation_mm <= hi)
        assert accept(p)
        assert np.degrees(np.arccos(np.clip(p.rotation[:, 2] @ z_home, -1, 1))) <= kin.tilt_deg + 1e-9
        turn = np.arccos(np.clip((np.trace(cfg.procedure.home.rotation.T @ p.rotation) - 1) / 2, -1, 1))
        assert np.degrees(turn) <= kin.turn_deg + 1e-9
        reach = np.linalg.norm(p.translation_mm - cfg.procedure.home.translation_mm)
        assert reach <= cfg.safety.max_step_mm / 2
    tcp = np.array([0.0, 0.0, 100.0])
    spread = [t.pose for t in base["verify"]]
    assert predicted_trace(kin, common + poses, tcp) < predicted_trace(kin, common + spread, tcp)
    assert predicted_trace(kin, common + poses, tcp) < predicted_trace(kin, common, tcp)


def _kin_cfg(**kinematics):
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["procedure"]["kinematics"].update(kinematics)
    return parse_config(raw, file=str(SHIPPED))


def _design(cfg):
    designs: dict = {}
    targets = resolve_targets(cfg.procedure, accept=reach_filter(cfg), designs=designs)
    return targets, designs["kinematics"]


def test_design_reports_the_predicted_sigma_per_count_and_it_never_grows() -> None:
    """Adding a pose adds information: every predicted σ is non-increasing along the greedy
    choice, and the redundant entries (which only rename the frames) are left out by name."""
    _targets, kd = _design(_kin_cfg())
    assert len(kd.poses) == 30 and len(kd.predicted) == 30 and kd.needed is None
    for key in ("base_mm", "base_arcsec", "tcp_mm"):
        seq = [p[key] for p in kd.predicted]
        assert all(b <= a * (1 + 1e-9) for a, b in itertools.pairwise(seq)), (key, seq)
        assert seq[-1] < seq[0]
    assert "j1.offset_rad" in kd.redundant and "tool.z_mm" in kd.redundant
    assert "j2.offset_rad" not in kd.redundant


def test_a_target_sets_the_number_of_poses_needed() -> None:
    """With target_base_mm, the design stops at the first count whose predicted σ meets it: the
    same greedy choice, cut there (the plan measures exactly those)."""
    _t, full = _design(_kin_cfg())
    target = full.predicted[11]["base_mm"] * 1.0001  # what 12 poses reach
    targets, kd = _design(_kin_cfg(target_base_mm=target))
    assert kd.needed == len(kd.poses) == 12
    assert len(targets["sample"]) == 5 + 12
    assert "reached with 12" in kd.summary()


def test_an_unreachable_target_is_refused_before_anything_moves() -> None:
    cfg = _kin_cfg(target_base_mm=0.001)
    with pytest.raises(ConfigError, match=r"\[procedure.kinematics\]: target base 0.001 mm .* not reached "
                                          r"with count = 30 poses: they reach base 0\.0\d\d mm"):
        resolve_targets(cfg.procedure, accept=reach_filter(cfg))
