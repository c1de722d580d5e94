"""Monuments: a tracker set up anew for each check is located from fixed nests; the base is then
compared in the cell frame; a bumped nest is named and left out.

Object-level fakes (FakeTracker with fixed reflectors that it measures when aimed at)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import TRUE_TRACKER_FROM_BASE, FakeRobot, FakeTracker

from robcal.errors import ConfigError
from robcal.geometry import Pose, exp_so3
from robcal.procedure.check.check import finish_check
from robcal.procedure.outputs.formats import load_calibration
from robcal.procedure.outputs.result import finish_run
from robcal.procedure.run.session import execute
from robcal.procedure.setup.config import load_config
from robcal.procedure.setup.monuments import locate_tracker, propagate
from robcal.solver import TrackerNoise

DATA = Path(__file__).parent / "procedure_data"
NESTS = {"M1": [0.0, 0.0, 0.0], "M2": [3000.0, 0.0, 200.0], "M3": [0.0, 2500.0, 1500.0],
         "M4": [3000.0, 2500.0, 0.0], "M5": [1500.0, -500.0, 2000.0]}
CELL_FROM_BASE = Pose.from_kuka(1500.0, 800.0, 0.0, 30.0, 0.0, 0.0)
TRACKER_THEN = TRUE_TRACKER_FROM_BASE @ CELL_FROM_BASE.inverse()   # tracker_from_cell at calibration
TRACKER_NOW = Pose(exp_so3([0.0, 0.0, np.radians(40.0)]), [-900.0, 1200.0, 300.0]) @ TRACKER_THEN


def cell_config(tmp_path: Path, nests=NESTS) -> object:
    lines = ["[cell]", "monument_sigma_mm = 0.005",
             "base_in_cell_approx = [1505.0, 797.0, 2.0, 30.3, 0.1, -0.1]", "[cell.monuments]"]
    lines += [f"{k} = [{', '.join(str(v) for v in p)}]" for k, p in nests.items()]
    p = tmp_path / "cell.toml"
    p.write_text((DATA / "minimal.toml").read_text() + "\n" + "\n".join(lines) + "\n")
    return load_config(p)


def fixed(tracker_from_cell: Pose, bump: dict[str, list[float]] | None = None) -> dict[str, np.ndarray]:
    out = {}
    for k, p in NESTS.items():
        q = np.asarray(p) + np.asarray((bump or {}).get(k, [0.0, 0.0, 0.0]))
        out[k] = tracker_from_cell.apply(q)
    return out


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> tuple[Path, object]:
    tmp = tmp_path_factory.mktemp("mon")
    cfg = cell_config(tmp)
    robot = FakeRobot(cfg.safety)
    tracker = FakeTracker(robot, seed=21, fixed_mm=fixed(TRACKER_THEN))
    out = tmp / "cal"
    finish_run(cfg, execute(cfg, out, tracker=tracker, robot=robot, quiet=True))
    return out, cfg


def check(tmp_path, calibrated, *, seed, tracker_from_cell=TRACKER_NOW, base_move: Pose | None = None,
          bump=None, name="c") -> dict:
    cal_dir, cfg = calibrated
    cfb = (base_move or Pose.identity()) @ CELL_FROM_BASE
    robot = FakeRobot(cfg.safety)
    tracker = FakeTracker(robot, seed=seed, tracker_from_base=tracker_from_cell @ cfb,
                          fixed_mm=fixed(tracker_from_cell, bump))
    out = execute(cfg, tmp_path / f"{name}{seed}", tracker=tracker, robot=robot, quiet=True, check=True,
                  calibration=load_calibration(cal_dir / "result.json"))
    res, _ = finish_check(cfg, out, load_calibration(cal_dir / "result.json"), None)
    return res


def test_the_calibration_stores_cell_from_base_with_its_covariance(calibrated):
    import json

    res = json.loads((calibrated[0] / "result.json").read_text())
    cell = res["cell_frame"]
    assert cell["located"] and sorted(cell["location"]["used"]) == sorted(NESTS)
    got = Pose.from_matrix(cell["cell_from_base"])
    cov = np.asarray(cell["cell_from_base_covariance"])
    err = got.translation_mm - CELL_FROM_BASE.translation_mm
    assert np.all(np.abs(err) < 3 * np.sqrt(np.diag(cov)[3:]) + 0.05), (err, np.sqrt(np.diag(cov)[3:]))
    assert np.degrees(np.linalg.norm(exp_so3(np.zeros(3)) - got.rotation @ CELL_FROM_BASE.rotation.T)) < 0.01
    assert res["cell_from_base"] == cell["cell_from_base"]  # for robcal export


def test_a_tracker_set_up_anew_is_not_a_moved_base(tmp_path, calibrated):
    res = check(tmp_path, calibrated, seed=31)
    d = res["drift"]
    assert d["tracker"].startswith("located from 5 monuments") and d["frame"] == "cell"
    assert d["verdict_short"] == "not moved", d["verdict"]
    # the verification predicts through the located tracker and the stored cell_from_base
    assert res["check"]["passed"] is True and "monuments" in res["check"]["predicted_through"]
    assert res["exit_code"] == 0


def test_a_real_0p2_mm_base_shift_in_the_cell_is_seen(tmp_path, calibrated):
    move = Pose(np.eye(3), [0.0, 0.2, 0.0])  # 0.2 mm along the cell's y
    d = check(tmp_path, calibrated, seed=32, base_move=move, name="m")["drift"]
    assert d["verdict_short"] == "moved, significant", d["verdict"]
    assert d["shift_xyz_mm"][1] == pytest.approx(0.2, abs=0.05)


def test_a_bumped_nest_is_named_and_left_out(tmp_path, calibrated):
    d = check(tmp_path, calibrated, seed=33, bump={"M3": [0.0, 0.0, 1.5]}, name="b")["drift"]
    assert "M3 moved" in d["tracker"] and "M3" not in d["tracker_location"]["used"]
    assert d["tracker_location"]["bumped"] == ["M3"]
    assert d["verdict_short"] == "not moved", d["verdict"]


def test_three_nests_cannot_name_the_bumped_one():
    from robcal.procedure.setup.monuments import parse_monuments

    three = {k: NESTS[k] for k in ("M1", "M2", "M3")}
    mc = parse_monuments({"monuments": three, "monument_sigma_mm": 0.005}, file="x.toml")
    rng = np.random.default_rng(4)
    meas = {k: TRACKER_NOW.apply(np.asarray(p)) + rng.normal(0, 0.02, 3) for k, p in three.items()}
    meas["M2"] = meas["M2"] + np.array([0.0, 2.0, 0.0])
    loc = locate_tracker(mc, meas, TrackerNoise(isotropic_mm=0.02))
    assert loc.bumped == () and loc.chi2_passed is False
    assert any("cannot be named" in w for w in loc.warnings)


def test_location_recovers_the_placement_within_its_uncertainty():
    from robcal.procedure.setup.monuments import parse_monuments

    mc = parse_monuments({"monuments": NESTS, "monument_sigma_mm": 0.0}, file="x.toml")
    inside = 0
    for seed in range(40):
        rng = np.random.default_rng(seed)
        meas = {k: TRACKER_NOW.apply(np.asarray(p)) + rng.normal(0, 0.02, 3) for k, p in NESTS.items()}
        loc = locate_tracker(mc, meas, TrackerNoise(isotropic_mm=0.02))
        truth = TRACKER_NOW.inverse()
        from robcal.geometry import log_so3

        e = np.concatenate([log_so3(truth.rotation @ loc.cell_from_tracker.rotation.T),
                            truth.translation_mm - loc.cell_from_tracker.translation_mm])
        inside += float(e @ np.linalg.solve(loc.covariance, e)) <= 12.59  # χ²(6) 95 %
    assert inside >= 34  # 95 % of 40 = 38; allow sampling spread


def test_propagate_of_the_identity_keeps_the_covariance():
    c = np.diag([1e-8, 2e-8, 3e-8, 0.01, 0.02, 0.03])
    p = Pose.from_kuka(100.0, 200.0, 300.0, 10.0, 20.0, 30.0)
    assert np.allclose(propagate(lambda x: x, [p], [c]), c, rtol=1e-5, atol=1e-14)


def test_config_errors(tmp_path):
    with pytest.raises(ConfigError, match=r"\[cell\].monuments: expected at least 3"):
        cell_config(tmp_path, {k: NESTS[k] for k in ("M1", "M2")})
    with pytest.raises(ConfigError, match="collinear"):
        cell_config(tmp_path, {"A": [0, 0, 0], "B": [1000, 0, 0], "C": [2000, 0, 0]})
    with pytest.raises(ConfigError, match=r"M2: expected \[x, y, z\]"):
        cell_config(tmp_path, {"M1": [0, 0, 0], "M2": [1, 2], "M3": [0, 1000, 0]})
