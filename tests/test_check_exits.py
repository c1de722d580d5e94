"""`robcal check`'s exit codes, driven through the CLI (fast: the devices are the object-level
fakes, put in at the one seam where the session opens them): 0 the calibration holds, 4 it
must be redone (the stored base is 1 mm off), 3 a device fault stopped the check (resumable,
the message names the command that resumes it), 2 bad input. The slow end-to-end tests drive
the same command against the mock devices."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from procedure_fakes import TRUE_TCP_MM, TRUE_TRACKER_FROM_BASE, FakeRobot, FakeTracker

from robcal.cli import main
from robcal.procedure.run import session

DATA = Path(__file__).parent / "procedure_data"
CFG = DATA / "minimal.toml"


def _calibration(tmp_path: Path, shift_mm: float = 0.0) -> Path:
    m = TRUE_TRACKER_FROM_BASE.matrix.copy()
    m[1, 3] += shift_mm
    p = tmp_path / f"cal{shift_mm:g}.json"
    p.write_text(json.dumps({"tracker_from_base": m.tolist(), "tcp_mm": TRUE_TCP_MM.tolist()}))
    return p


@pytest.fixture
def fakes(monkeypatch: pytest.MonkeyPatch) -> dict:
    made: dict = {}

    def build(cfg):
        robot = FakeRobot(cfg.safety, fail_on_move=made.get("fail_on_move"))
        tracker = FakeTracker(robot)
        made.update(robot=robot, tracker=tracker)
        return tracker, robot

    monkeypatch.setattr(session, "build_devices", build)
    return made


def _check(tmp_path: Path, cal: Path, capsys: pytest.CaptureFixture[str], *extra: str):
    out = tmp_path / f"check-{cal.stem}"
    rc = main(["check", str(CFG), "--calibration", str(cal), "--out", str(out), "--quiet", "--no-db",
               "--history", str(tmp_path / "history.csv"), *extra])
    o, e = capsys.readouterr()
    return rc, o, e, out


def test_check_exit_0_when_the_calibration_holds(tmp_path: Path, fakes: dict,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err, d = _check(tmp_path, _calibration(tmp_path), capsys)
    assert rc == 0, err
    res = json.loads((d / "check.json").read_text())
    assert res["exit_code"] == 0 and res["check"]["passed"] is True
    assert res["check"]["verdict"] in out  # the terminal says it
    # home, the 6 verification points of [procedure.verify_generate] (count = 6), home at the end
    assert fakes["robot"].moves == 1 + 6 + 1


def test_check_exit_4_when_the_base_moved(tmp_path: Path, fakes: dict,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err, d = _check(tmp_path, _calibration(tmp_path, 1.0), capsys)
    assert rc == 4, err
    res = json.loads((d / "check.json").read_text())
    assert res["exit_code"] == 4 and res["check"]["passed"] is False
    assert res["check"]["verdict"] in out
    # measured − predicted: the stored base is 1 mm too far in +y of the tracker frame
    assert res["check"]["mean_error_xyz_mm"][1] == pytest.approx(-1.0, abs=0.05)
    rows = (tmp_path / "history.csv").read_text().splitlines()
    assert len(rows) == 2 and rows[1].endswith(",no")


def test_check_exit_3_when_a_device_fault_stops_it_and_it_resumes(tmp_path: Path, fakes: dict,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    cal = _calibration(tmp_path)
    fakes["fail_on_move"] = 3
    rc, _, err, d = _check(tmp_path, cal, capsys)
    assert rc == 3, err
    assert "robcal check" in err and "--resume" in err and "Traceback" not in err
    assert not (d / "check.json").exists()
    fakes["fail_on_move"] = None
    rc, _, err, d = _check(tmp_path, cal, capsys, "--resume")
    assert rc == 0, err


def test_check_exit_2_on_a_calibration_that_is_not_json(tmp_path: Path, fakes: dict,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "result.json"
    bad.write_text("{not json")
    rc, _, err, d = _check(tmp_path, bad, capsys)
    assert rc == 2
    assert str(bad) in err and "not JSON" in err and "Traceback" not in err
    assert "robot" not in fakes and not d.exists()  # refused before any device was made
