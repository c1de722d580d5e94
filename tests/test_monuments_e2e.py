"""End to end: monuments in the simulated cell. A calibration dry-run measures the nests and
stores cell_from_base; checks with the tracker set up anew (a seeded placement), with a bumped
nest, and with the base moved 0.2 mm, through the production drivers (GeoCOM over TCP, Modbus)
against the mocks in their own process."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from cli_runs import robcal as _robcal

from robcal.geometry import Pose

ROOT = Path(__file__).resolve().parents[1]
# the small Modbus cell (the clock at 100x; configs/kr16_modbus_dryrun.toml itself runs end to end
# in test_modbus_e2e.py) with 10 verification points instead of its 5: a check's base refit from
# home + 5 points at one orientation is too loose for the drift asserts' margins (an unmoved
# check's χ² 15.0 of the 16.8 limit, the 0.2 mm move measured as 0.16); with these 10 (those
# [procedure.verify_generate] count 10 over the small cell's region, seed 7, picks) χ² 6.9, 0.19 mm
BASE = Path(__file__).parent / "procedure_data" / "modbus_small.toml"
VERIFY = """verify_poses = [
  [1132.273, 77.120, 1268.104, 180.0, 60.0, 180.0],
  [917.126, 225.731, 1233.865, 180.0, 60.0, 180.0],
  [972.095, 67.524, 1021.971, 180.0, 60.0, 180.0],
  [913.630, -287.871, 1126.384, 180.0, 60.0, 180.0],
  [922.817, -172.255, 1457.732, 180.0, 60.0, 180.0],
  [1227.529, -290.741, 1479.175, 180.0, 60.0, 180.0],
  [1314.257, -225.971, 1045.905, 180.0, 60.0, 180.0],
  [1332.032, 212.405, 1025.355, 180.0, 60.0, 180.0],
  [1347.913, 233.220, 1458.162, 180.0, 60.0, 180.0],
  [962.017, 156.224, 1496.474, 180.0, 60.0, 180.0],
]
"""
NESTS = {"M1": [-500.0, -1500.0, 200.0], "M2": [3500.0, -1200.0, 0.0], "M3": [3000.0, 3000.0, 1500.0],
         "M4": [-800.0, 2500.0, 2200.0], "M5": [1500.0, 4000.0, 300.0]}
CELL_FROM_BASE = Pose.from_kuka(1000.0, 500.0, 0.0, 10.0, 0.0, 0.0)

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def config(tmp: Path, name: str, *, placement: int = 0, bumped: dict | None = None,
           moved: list[float] | None = None) -> Path:
    t = BASE.read_text()
    start, end = t.index("verify_poses = ["), t.index("[procedure.settle]")
    t = t[:start] + VERIFY + t[end:]
    t += ("\n[cell]\nmonument_sigma_mm = 0.01\n"
          "base_in_cell_approx = [1004.0, 497.0, 3.0, 10.3, 0.2, -0.1]   # from the layout drawing\n"
          "[cell.monuments]\n" + "".join(f"{k} = {v}\n" for k, v in NESTS.items()))
    t += ("\n[mock.monuments]\ncell_from_base = { translation_mm = [1000.0, 500.0, 0.0], "
          "kuka_abc_deg = [10.0, 0.0, 0.0] }\n" f"placement = {placement}\n")
    if moved:
        t += f"base_moved_mm = {moved}\n"
    t += "[mock.monuments.points]\n" + "".join(f"{k} = {v}\n" for k, v in NESTS.items())
    if bumped:
        t += "[mock.monuments.bumped_mm]\n" + "".join(f"{k} = {v}\n" for k, v in bumped.items())
    p = tmp / f"{name}.toml"
    p.write_text(t)
    return p


def robcal(*args: str):
    return _robcal(*args, timeout=300)


@pytest.fixture(scope="module")
def calibration(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("mon")
    r = robcal("dry-run", str(config(tmp, "cal")), "--out", str(tmp / "cal"), "--quiet", "--no-db")
    assert r.returncode == 0, r.stderr[-2000:]
    return tmp / "cal" / "result.json"


def check(tmp: Path, calibration: Path, name: str, **kw) -> dict:
    r = robcal("check", str(config(tmp, name, **kw)), "--calibration", str(calibration), "--dry-run",
               "--out", str(tmp / name), "--quiet", "--no-db", "--json")
    assert r.returncode in (0, 4), r.stderr[-2000:]
    return json.loads((tmp / name / "check.json").read_text())


def test_calibration_measures_the_nests_and_stores_cell_from_base(calibration):
    cf = json.loads(calibration.read_text())["cell_frame"]
    assert cf["located"] and sorted(cf["location"]["used"]) == sorted(NESTS)
    got = np.asarray(cf["cell_from_base"])
    # the base's own fit error (the arm's kinematic errors, ~0.5 mm) dominates
    assert np.linalg.norm(got[:3, 3] - CELL_FROM_BASE.translation_mm) < 1.5
    assert cf["location"]["rmse_mm"] < 0.05


def test_a_tracker_set_up_anew_holds_and_is_not_drift(tmp_path, calibration):
    res = check(tmp_path, calibration, "anew", placement=5)
    assert res["exit_code"] == 0 and res["check"]["passed"]
    d = res["drift"]
    assert d["tracker"].startswith("located from 5 monuments") and d["verdict_short"] == "not moved"


def test_a_bumped_nest_is_named(tmp_path, calibration):
    d = check(tmp_path, calibration, "bumped", placement=6, bumped={"M3": [0.0, 0.0, 1.5]})["drift"]
    assert d["tracker_location"]["bumped"] == ["M3"] and "M3 moved" in d["tracker"]
    assert d["verdict_short"] == "not moved"


def test_a_0p2_mm_base_move_is_found_with_the_tracker_set_up_anew(tmp_path, calibration):
    d = check(tmp_path, calibration, "moved", placement=7, moved=[0.0, 0.2, 0.0])["drift"]
    assert d["verdict_short"] == "moved, significant", d["verdict"]
    assert d["shift_xyz_mm"][1] == pytest.approx(0.2, abs=max(0.05, d["shift_expanded_mm"][1]))


def test_exit_codes_of_an_unattended_check(tmp_path, calibration, capsys):
    """0 holds (above), 4 recalibrate, 3 a device fault (and the history says so), 2 bad input."""
    from robcal.cli import main
    from robcal.procedure.history.history import History

    # 3: the beam stays broken beyond the retries: the check stops, resumable, and is recorded
    p = config(tmp_path, "fault", placement=5)
    fault = '\n[[mock.faults]]\ntarget = "tracker"\nkind = "beam_break"\ncount = 50\n'
    p.write_text(p.read_text() + fault)
    db = tmp_path / "h.sqlite"
    r = robcal("check", str(p), "--calibration", str(calibration), "--dry-run", "--out",
               str(tmp_path / "fault"), "--quiet", "--db", str(db))
    assert r.returncode == 3, r.stderr[-2000:]
    assert "resum" in r.stderr
    with History(str(db)) as h:
        (rec,) = h.rows()
    assert rec["exit_code"] == 3 and rec["verdict"].startswith("device fault: ")
    assert rec["source"] == "stopped"
    # 4: the base moved beyond the tolerance
    res = check(tmp_path, calibration, "far", placement=5, moved=[0.9, 0.0, 0.0])
    assert res["exit_code"] == 4
    assert res["drift"]["verdict_short"] == "moved beyond the tolerance: recalibrate"
    # 2: bad input, before anything moves (refused in-process: robcal.cli.main)
    rc = main(["check", str(config(tmp_path, "bad")), "--calibration", str(tmp_path / "missing.json"),
               "--dry-run", "--out", str(tmp_path / "bad"), "--quiet", "--no-db"])
    assert rc == 2 and "cannot read the calibration" in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()
