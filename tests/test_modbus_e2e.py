"""End to end over real sockets: `robcal dry-run` through the modbus driver and the Modbus
mock (in its own process, `robcal mock serve`), with the faults a Modbus link has."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from cli_runs import journal, result_of, robcal_here, slower_clock, with_text

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "kr16_modbus_dryrun.toml"
SMALL = Path(__file__).parent / "procedure_data" / "modbus_small.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_shipped_modbus_dry_run_recovers_the_truth(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(SHIPPED), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    assert res["dry_run"]["truth_inside_95"] is True, res["dry_run"]
    assert res["counts"] == {"home": 1, "x": 1, "y": 1, "z": 1, "tcp": 10, "sample": 5, "verify": 30}
    assert res["verification"]["passed"] is True
    robot = res["devices"]["robot"]
    assert robot["driver"] == "modbus" and robot["profile"] == "robcal-mailbox"
    # the map's resolution went into the noise model: 1 µm and 0.0001° at a ~96 mm lever
    assert res["devices"]["robot_resolution"]["pose_mm"] == pytest.approx(0.001)
    assert 2.8e-4 < res["robot_reading_sigma_mm"] < 3.1e-4
    link = res["robot_link_stats"][0]
    assert link["moves"] >= 49 and link["reconnects"] == 0


def test_busy_and_exception_storm_is_ridden_out(tmp_path: Path) -> None:
    cfg = with_text(tmp_path, SMALL, """
[[mock.faults]]
target = "robot"
kind = "modbus_busy"
at_s = 0.0
duration_s = 100000.0
params = { rate = 0.3 }
[[mock.faults]]
target = "robot"
kind = "modbus_exception"
count = 5
at_s = 10.0
params = { code = 6, when = "moving" }
""".replace("[mock.modbus]\nlatency_ms = 1.0\n", ""))
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    assert sum(res["counts"].values()) == 20
    assert res["faults"] == []  # absorbed by the driver's busy retries
    assert res["robot_link_stats"][0]["busy_retries"] > 20
    assert res["dry_run"]["truth_inside_95"] is True


def test_dropped_connection_mid_move_is_resumable_and_nothing_is_measured_twice(tmp_path: Path) -> None:
    world = tmp_path / "world.toml"  # the fault's move must span a poll: the clock at 20×
    world.write_text(slower_clock(SMALL.read_text()))
    cfg = with_text(tmp_path, world, """
[[mock.faults]]
target = "robot"
kind = "modbus_drop"
params = { when = "moving", after_moves = 6 }
""")  # in the 7th move (after home, x, y and z were measured), whatever the machine's load
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    assert "not repeated" in r.stderr and "Traceback" not in r.stderr
    faults = [rec for rec in journal(out) if rec["type"] == "fault"]
    assert [f["error"] for f in faults] == ["MoveInterruptedError"]
    assert faults[0]["during"] == "move"
    first = [rec["response"] for rec in journal(out) if rec["type"] == "done"
             and isinstance(rec.get("response"), dict) and "phase" in rec["response"]]
    assert 0 < len(first) < 20
    # the world without the fault has the same configuration hash: the resume is accepted
    r = robcal_here("dry-run", str(world), "--out", str(out), "--resume", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    with open(out / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 20 and len(set(res["point_labels"])) == 20
    for m in first:  # measured before the drop: kept as measured, not measured again
        i = res["point_labels"].index(m["label"])
        assert float(rows[i]["tracker_x"]) == pytest.approx(m["tracker"]["x_mm"], abs=1e-5)
    measures = [rec for rec in journal(out) if rec["type"] == "step" and rec["step"]["kind"] == "measure"]
    assert len({m["step"]["label"] for m in measures}) == len(measures) == 20
    assert res["dry_run"]["truth_inside_95"] is True


def test_profile_with_an_error_is_refused_before_anything_moves(tmp_path: Path, capsys) -> None:
    """In-process (robcal.cli.main): the drivers are built before the targets, the pre-flight and
    the mocks, so the refusal starts nothing (no output folder, not even the mocks' log)."""
    from robcal.cli import main
    from robcal.drivers.modbus.profile import profile_path

    text, _ = profile_path("robcal-mailbox")
    bad = tmp_path / "bad_map.toml"
    bad.write_text(text.replace("[values.ty]\naddress = 142", "[values.ty]\naddress = 141"))
    line = next(i for i, s in enumerate(bad.read_text().splitlines(), 1) if s == "address = 141")
    cfg = tmp_path / "bad.toml"
    cfg.write_text(SMALL.read_text().replace('profile = "robcal-mailbox"', f'profile = "{bad}"'))
    out = tmp_path / "a"
    rc = main(["dry-run", str(cfg), "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2, err
    want = f"bad_map.toml:{line}: [values.ty].address: 'ty' (holding registers 141-142) overlaps 'tx'"
    assert want in err
    assert "Traceback" not in err
    assert not (out / "journal.jsonl").exists()
    assert not out.exists()  # refused before the mocks started (they would have left mocks.log)
    # a map too coarse for calibration: refused with the reason and what to use instead
    coarse = tmp_path / "coarse.toml"
    coarse.write_text(SMALL.read_text().replace('profile = "robcal-mailbox"', 'profile = "ur-modbus"'))
    rc = main(["dry-run", str(coarse), "--out", str(tmp_path / "b")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "too coarse for calibration" in err and "ur-rtde" in err
    assert not (tmp_path / "b" / "journal.jsonl").exists()
    assert not (tmp_path / "b").exists()
