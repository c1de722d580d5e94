"""The check's drift assessment: tracker noise is not drift, a 0.2 mm shift is, a shift beyond
the tolerance asks for a recalibration; the calibration's measurements are the reference.

Uses the object-level fakes (fast, many seeds); the end-to-end check against the mocks is in
test_dryrun_e2e.py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import TRUE_TCP_MM, TRUE_TRACKER_FROM_BASE, FakeRobot, FakeTracker

from robcal.geometry import Pose, exp_so3
from robcal.procedure.check.check import calibration_warnings, finish_check
from robcal.procedure.outputs.formats import load_calibration
from robcal.procedure.outputs.result import finish_run
from robcal.procedure.run.session import execute
from robcal.procedure.setup.config import load_config

DATA = Path(__file__).parent / "procedure_data"


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory) -> Path:
    cfg = load_config(DATA / "minimal.toml")
    robot = FakeRobot(cfg.safety)
    out = tmp_path_factory.mktemp("cal") / "run"
    outcome = execute(cfg, out, tracker=FakeTracker(robot, seed=100), robot=robot, quiet=True)
    finish_run(cfg, outcome)
    return out


def run_check(tmp_path: Path, cal_dir: Path, *, seed: int, moved: Pose | None = None, tcp=None,
              name: str = "chk") -> dict:
    cfg = load_config(DATA / "minimal.toml")
    robot = FakeRobot(cfg.safety)
    tfb = (moved or Pose.identity()) @ TRUE_TRACKER_FROM_BASE
    tracker = FakeTracker(robot, seed=seed, tracker_from_base=tfb,
                          tcp_mm=TRUE_TCP_MM if tcp is None else tcp)
    out = tmp_path / f"{name}{seed}"
    outcome = execute(cfg, out, tracker=tracker, robot=robot, quiet=True, check=True)
    res, _ = finish_check(cfg, outcome, load_calibration(cal_dir / "result.json"), None)
    return res


def shift(dx=0.0, dy=0.0, dz=0.0, rot=(0.0, 0.0, 0.0)) -> Pose:
    """A change of the base in the tracker frame, about the working area (≈ the home point)."""
    c = TRUE_TRACKER_FROM_BASE.apply([1200.0, 0.0, 1000.0])
    r = exp_so3(rot)
    return Pose(r, c - r @ c + np.array([dx, dy, dz]))


def test_tracker_noise_is_not_drift(tmp_path, calibrated):
    verdicts = [run_check(tmp_path, calibrated, seed=s)["drift"] for s in range(20)]
    assert all(d["assessed"] for d in verdicts)
    assert all(d["reference"].startswith("the calibration's measurements") for d in verdicts)
    # α = 1 %: among 20 unmoved checks expect 0.2 false alarms; allow one
    assert sum(d["significant"] for d in verdicts) <= 1
    assert sum(d["verdict_short"] == "not moved" for d in verdicts) >= 19
    # and each says what it tested
    d = verdicts[0]
    assert d["test"]["dof"] == 6 and d["test"]["alpha"] == 0.01
    assert d["tcp_observable"] is False  # the verification poses share one orientation


def test_a_real_0p2_mm_shift_is_reported_as_significant_and_measured(tmp_path, calibrated):
    res = run_check(tmp_path, calibrated, seed=7, moved=shift(dy=0.2))
    d = res["drift"]
    assert d["verdict_short"] == "moved, significant" and d["significant"]
    assert d["shift_xyz_mm"][1] == pytest.approx(0.2, abs=3 * d["shift_expanded_mm"][1] / 2)
    assert abs(d["shift_xyz_mm"][0]) < 0.05 and abs(d["shift_xyz_mm"][2]) < 0.05
    assert res["exit_code"] == 0 and res["check"]["passed"]  # moved, but within the tolerance
    assert d["verdict"].startswith("moved, significant: shift 0.") and "χ²(6 dof, 99%)" in d["verdict"]


def test_a_small_rotation_is_seen_and_the_refit_base_follows(tmp_path, calibrated):
    rot = np.radians([0.0, 0.0, 100.0 / 3600.0])  # 100 arcsec about the tracker's z: 0.2 mm at 400 mm
    d = run_check(tmp_path, calibrated, seed=8, moved=shift(rot=rot))["drift"]
    assert d["significant"]
    assert d["rotation_arcsec"] == pytest.approx(100.0, abs=1.5 * d["rotation_expanded_arcsec"][2])
    refit = np.array(d["refit"]["tracker_from_base_now"])
    truth = (shift(rot=rot) @ TRUE_TRACKER_FROM_BASE).matrix
    assert np.abs(refit[:3, 3] - truth[:3, 3]).max() < 0.5


def test_beyond_the_tolerance_asks_for_a_recalibration(tmp_path, calibrated):
    res = run_check(tmp_path, calibrated, seed=9, moved=shift(dx=0.8))
    assert res["drift"]["verdict_short"] == "moved beyond the tolerance: recalibrate"
    assert res["exit_code"] == 4 and res["check"]["verdict"].startswith("recalibrate")


def test_without_reference_measurements_the_prediction_is_used_and_said(tmp_path, calibrated):
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(calibrated / "result.json", bare / "result.json")
    d = run_check(tmp_path, bare, seed=3)["drift"]
    assert d["assessed"] and "prediction" in d["reference"]
    # and the check says so loudly, before anything moves (stderr, check.json's warnings)
    cfg = load_config(DATA / "minimal.toml")
    (w,) = [w for w in calibration_warnings(cfg, load_calibration(bare / "result.json"))
            if "measurements.csv" in w]
    assert str(bare / "result.json") in w and "prediction" in w and "run folder" in w
    assert not [w for w in calibration_warnings(cfg, load_calibration(calibrated / "result.json"))
                if "measurements.csv" in w]
    assert d["verdict_short"] == "not moved"
    d = run_check(tmp_path, bare, seed=4, moved=shift(dz=1.0), name="b")["drift"]
    assert d["verdict_short"] == "moved beyond the tolerance: recalibrate"


def test_check_json_and_history_carry_the_drift(tmp_path, calibrated):
    from robcal.procedure.history.history import record_from_check

    res = run_check(tmp_path, calibrated, seed=11, moved=shift(dy=0.2), name="h")
    path = tmp_path / "h11" / "check.json"
    assert json.loads(path.read_text())["drift"]["verdict_short"] == res["drift"]["verdict_short"]
    rec = record_from_check(path)
    assert rec["moved"] == "moved, significant" and rec["base_shift_mm"] == pytest.approx(0.2, abs=0.03)


def test_summary_json_for_a_mes(tmp_path, calibrated):
    from robcal.procedure.check.check import check_summary_json

    res = run_check(tmp_path, calibrated, seed=12, moved=shift(dx=0.8), name="j")
    js = check_summary_json(res, tmp_path / "j12" / "check.json", None)
    assert js["exit_code"] == 4 and js["holds"] is False
    assert js["moved"] == "moved beyond the tolerance: recalibrate"
    assert js["max_displacement_mm"] == pytest.approx(0.8, abs=0.05)
    assert json.loads(json.dumps(js, allow_nan=False)) == js


def test_a_tcp_change_is_measured_where_the_check_turns_the_flange(tmp_path):
    """Verification poses with clearly different flange orientations make a TCP change
    observable: a reflector 0.3 mm off its calibrated place on the flange is measured."""
    text = (DATA / "minimal.toml").read_text()
    start = text.index("[procedure.verify_generate]")
    end = text.index("[procedure.settle]")
    poses = ("verify_poses = [\n  [1100.0, -300.0, 900.0, 20.0, 80.0, 10.0],\n"
             "  [1100.0, 300.0, 900.0, -20.0, 70.0, -10.0],\n  [1300.0, -200.0, 1100.0, 30.0, 90.0, 40.0],\n"
             "  [1300.0, 200.0, 1100.0, -30.0, 75.0, -40.0],\n  [1000.0, 0.0, 1200.0, 0.0, 65.0, 25.0],\n"
             "  [1250.0, 0.0, 800.0, 10.0, 95.0, -30.0],\n  [1200.0, 100.0, 1000.0, 60.0, 60.0, 60.0],\n"
             "  [1150.0, -100.0, 950.0, -60.0, 100.0, -60.0],\n]\n")
    text = text[:start].replace("[procedure]\n", "[procedure]\n" + poses, 1) + text[end:]
    p = tmp_path / "turning.toml"
    p.write_text(text)
    cfg = load_config(p)
    robot = FakeRobot(cfg.safety)
    cal = execute(cfg, tmp_path / "cal", tracker=FakeTracker(robot, seed=40), robot=robot, quiet=True)
    finish_run(cfg, cal)
    robot = FakeRobot(cfg.safety)
    moved_tcp = TRUE_TCP_MM + np.array([0.0, 0.3, 0.0])
    out = execute(cfg, tmp_path / "chk", tracker=FakeTracker(robot, seed=41, tcp_mm=moved_tcp), robot=robot,
                  quiet=True, check=True)
    d, _ = finish_check(cfg, out, load_calibration(tmp_path / "cal" / "result.json"), None)
    d = d["drift"]
    assert d["tcp_observable"] is True and d["test"]["dof"] == 9
    assert d["significant"]
    assert d["tcp_change_xyz_mm"] == pytest.approx([0.0, 0.3, 0.0], abs=0.08)
    assert d["refit"]["tcp_mm"] == pytest.approx(list(moved_tcp), abs=0.3)
