"""``robcal init``: commissioning a cell against the mocks (``--dry-run CONFIG``).

The in-process tests (tests/inproc.py) run the command through ``robcal.cli.main`` on the small
Modbus cell (the KR 16-2 at 100×, no ur_rtde): the prompts (``--yes``, a refused prompt), a home
near the wrist singularity and a tracker that cannot see most targets. The end-to-end tests
(slow) commission the UR5e and the Modbus arm from a home other than the shipped one and run
``robcal dry-run`` on what init wrote, in this process too (cli_runs.robcal_here: the same exit
code and output; the mocks still run in their own process).
"""

from __future__ import annotations

import io
import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
from cli_runs import result_of, robcal_here
from inproc import robcal_inproc

from robcal.kinematics import nominal
from robcal.procedure.setup.config import load_config

DATA = Path(__file__).parent / "procedure_data"
MODBUS = DATA / "modbus_small.toml"
UR = DATA / "ur_small.toml"
SHIPPED_KR = "home_joints_deg = [0.0, -90.0, 90.0, 0.0, 30.0, 0.0]"
SHIPPED_UR = "home_joints_deg = [0.0, -90.0, 90.0, -90.0, -90.0, 0.0]"
SMALL = ("--tcp-poses", "5", "--samples", "4", "--verify", "4", "--box-size", "500")


def at_home(tmp_path: Path, base: Path, shipped: str, joints_deg: list[float], name: str) -> Path:
    """A copy of ``base`` whose simulated arm stands at ``joints_deg`` (the operator's home)."""
    text = base.read_text()
    assert shipped in text
    p = tmp_path / name
    p.write_text(text.replace(shipped, f"home_joints_deg = {joints_deg}"))
    return p


def journal(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line]


KR_HOME = [10.0, -85.0, 80.0, 0.0, 35.0, 0.0]


def test_init_yes_writes_a_config_the_reader_takes(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, KR_HOME, "cell.toml")
    out = tmp_path / "site.toml"
    r = robcal_inproc(capsys, "init", "--dry-run", str(cfg_in), "--out", str(out), "--yes", *SMALL)
    assert r.returncode == 0, r.stderr
    assert "locate the tracker? yes (--yes)" in r.stdout
    assert f"next: robcal dry-run {out}" in r.stdout
    cfg = load_config(out)  # the strict reader takes the file as it is
    # home is what the arm reports at the joints it stands at (its nominal kinematics)
    expect = nominal("kr16_2").fk(np.radians(KR_HOME))
    assert np.allclose(cfg.procedure.home.translation_mm, expect.translation_mm, atol=0.2)
    assert len(cfg.procedure.tcp_poses) == 5 and len(cfg.procedure.sample_poses) == 4
    assert len(cfg.procedure.verify_poses) == 4
    lo, hi = np.array(cfg.safety.box_min_mm), np.array(cfg.safety.box_max_mm)
    assert np.all(hi - lo <= 500.0 + 1e-6)
    for p in (*cfg.procedure.tcp_poses, *cfg.procedure.sample_poses, *cfg.procedure.verify_poses):
        assert np.all(p.translation_mm >= lo) and np.all(p.translation_mm <= hi)
    text = out.read_text()
    # every setting says where it came from: a comment on its line, or on its table
    table_comment = False
    prev = ""
    for line in text.splitlines():
        if line.startswith("["):
            table_comment = prev.startswith("#")
        elif "=" in line.split("#", 1)[0] and not line.startswith(" "):
            assert table_comment or "#" in line, line
        prev = line
    assert "read from the robot" in text and "designed" in text
    assert cfg.mock == load_config(cfg_in).mock
    recs = journal(tmp_path / "site.init.jsonl")
    assert [r["type"] for r in recs].count("locate_measured") == 3
    m = re.search(r"predicted 1σ .*: base ([\d.]+) µm, ([\d.]+)″; TCP ([\d.]+) µm", r.stdout)
    assert m and all(float(v) > 0 for v in m.groups())


def test_init_refused_prompt_moves_nothing_and_writes_nothing(tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str],
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, KR_HOME, "cell.toml")
    out = tmp_path / "site.toml"
    monkeypatch.setattr("sys.stdin", io.StringIO("n\n"))
    r = robcal_inproc(capsys, "init", "--dry-run", str(cfg_in), "--out", str(out), *SMALL)
    assert r.returncode == 1, r.stderr
    assert "[y/N]" in r.stdout
    assert "declined the locate moves" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists()
    types = [rec["type"] for rec in journal(tmp_path / "site.init.jsonl")]
    assert "home_measured" in types and "locate_measured" not in types  # measured, never moved


def test_init_refuses_a_home_near_the_wrist_singularity(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, [0.0, -90.0, 90.0, 0.0, 2.0, 0.0], "singular.toml")
    out = tmp_path / "site.toml"
    r = robcal_inproc(capsys, "init", "--dry-run", str(cfg_in), "--out", str(out), "--yes", *SMALL)
    assert r.returncode == 2
    assert "near a singularity" in r.stderr and "turn joint 5 by" in r.stderr and "jog the arm" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()
    assert "locate the tracker" not in r.stdout  # refused before the first question, nothing moved
    assert "locate_measured" not in [rec["type"] for rec in journal(tmp_path / "site.init.jsonl")]


def test_init_refuses_a_tracker_that_cannot_see_most_targets(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    """A reflector that accepts the beam only within ±6° (--acceptance-deg): seen from the
    tracker, most poses around home turn it away (tilts and parallax of a few degrees)."""
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, KR_HOME, "cell.toml")
    out = tmp_path / "site.toml"
    r = robcal_inproc(capsys, "init", "--dry-run", str(cfg_in), "--out", str(out), "--yes", *SMALL,
                      "--acceptance-deg", "6")
    assert r.returncode == 2
    m = re.search(r"the tracker can see only (\d+) of the (\d+) candidate poses in the box", r.stderr)
    assert m and 2 * int(m.group(1)) < int(m.group(2)), r.stderr
    assert "reflector turned away" in r.stderr and "turn the reflector" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_init_refuses_bad_options_before_connecting(tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    r = robcal_inproc(capsys, "init", "--out", str(tmp_path / "s.toml"), "--robot", "modbus")
    assert r.returncode == 2 and "give --tracker, --dialect" in r.stderr
    r = robcal_inproc(capsys, "init", "--dry-run", str(MODBUS), "--out", str(tmp_path / "s.toml"),
                      "--tool", "1,2")
    assert r.returncode == 2 and "--tool '1,2': expected 3 comma-separated numbers" in r.stderr
    assert not (tmp_path / "s.toml").exists()


def test_init_on_devices_that_do_not_answer_is_a_device_fault(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The real-device path (--robot/--tracker): a tracker that refuses the connection is exit 3
    with the driver's reason, nothing written."""
    out = tmp_path / "site.toml"
    r = robcal_inproc(capsys, "init", "--robot", "modbus", "--option", "url=modbus://127.0.0.1:1",
                      "--option", "profile=robcal-mailbox", "--tracker", "socket://127.0.0.1:1",
                      "--dialect", "geocom", "--model", "kr16_2", "--out", str(out), "--yes")
    assert r.returncode == 3, r.stderr
    assert "socket://127.0.0.1:1" in r.stderr and "Traceback" not in r.stderr
    assert not out.exists() and "locate the tracker" not in r.stdout


def _sigma_within_spread(site: Path, stdout: str, run: Path) -> None:
    m = re.search(r"predicted 1σ .*: base ([\d.]+) µm, ([\d.]+)″; TCP ([\d.]+) µm", stdout)
    assert m, stdout
    pred = {"translation_mm": float(m.group(1)) / 1000, "rotation_arcsec": float(m.group(2)),
            "tcp_mm": float(m.group(3)) / 1000}
    assert f"# predicted 1σ (root of the three axes): base {m.group(1)} µm" in site.read_text()
    res = result_of(run)
    u = res["uncertainty"]
    got = {"translation_mm": math.hypot(*u["translation_std_mm"]),
           "rotation_arcsec": math.hypot(*u["rotation_std_arcsec"]), "tcp_mm": math.hypot(*u["tcp_std_mm"])}
    # the run rescales the predicted noise and prior terms by what its residuals say; each
    # scale's own 95 % interval is the spread the achieved σ may take around the predicted one
    sc = res["uncertainty_self_check"]
    lo = math.sqrt(min(sc["noise"]["interval_95"][0], sc["robot_prior"]["interval_95"][0]))
    hi = math.sqrt(max(sc["noise"]["interval_95"][1], sc["robot_prior"]["interval_95"][1]))
    for k in pred:
        assert lo <= got[k] / pred[k] <= hi, (k, pred, got, lo, hi)


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize(("base", "shipped", "home", "extra"), [
    (MODBUS, SHIPPED_KR, KR_HOME, ()),
    (UR, SHIPPED_UR, [0.0, -85.0, 80.0, -85.0, -90.0, 0.0], ("--facing", "0,-1,0")),
], ids=["modbus-kr16", "ur5e"])
def test_init_from_another_home_then_dry_run_passes(tmp_path: Path, base: Path, shipped: str,
                                                    home: list[float], extra: tuple[str, ...]) -> None:
    if base == UR:
        pytest.importorskip("rtde_control")
    cfg_in = at_home(tmp_path, base, shipped, home, "cell.toml")
    site = tmp_path / "site.toml"
    r = robcal_here("init", "--dry-run", str(cfg_in), "--out", str(site), "--yes", "--tcp-poses", "6",
                     "--samples", "5", "--verify", "5", "--box-size", "600", *extra)
    assert r.returncode == 0, r.stderr[-3000:]
    assert tomllib.loads(site.read_text())["procedure"]["home"] != \
        tomllib.loads(base.read_text())["procedure"]["home"]
    run = tmp_path / "run"
    d = robcal_here("dry-run", str(site), "--out", str(run), "--quiet", "--no-db")
    assert d.returncode == 0, d.stderr[-3000:]
    res = result_of(run)
    assert res["verification"]["passed"] is True
    assert res["dry_run"]["truth_inside_95"] is True, res["dry_run"]
    _sigma_within_spread(site, r.stdout, run)


def test_writer_round_trips_a_parsed_table() -> None:
    """What init copies ([mock], driver options) reads back as it was parsed."""
    from robcal.procedure.commission.writer import raw_tables, render

    data = {"seed": 5, "time_scale": 100.0, "name": 'a "q" ü', "flag": True,
            "robot": {"model": "ur5e", "home_joints_deg": [0.0, -90.0, 90.5], "big": 1e-7},
            "faults": [{"at_s": 3.0, "kind": "beam_break"}, {"at_s": 9.5, "kind": "no_target"}],
            "truth": {"tracker_from_base": {"translation_mm": [1.0, 2.0, 3.0]}}}
    text = render(["header"], raw_tables("mock", data, "copied"))
    assert tomllib.loads(text) == {"mock": data}
    assert "# copied" in text and "# (part of [mock]: copied)" in text


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_check_sight_replaces_the_targets_the_tracker_does_not_see(tmp_path: Path) -> None:
    """The simulated reflector accepts the beam within ±14° only; init designs for ±30° (its
    default), visits every target once, drops what the tracker does not see, designs within the
    angle it did see, and writes only targets it saw; the dry-run of that file loses none. (With
    joint 1 turned 10° more the reflector faces the tracker worse at home, and the tracker then
    sees too few of the targets: init refuses, with the acceptance to give.)"""
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, [0.0, -85.0, 80.0, 0.0, 35.0, 0.0], "cell.toml")
    text = cfg_in.read_text()
    facing = "reflector_facing = [0.0, 0.0, 1.0]"
    assert facing in text
    cfg_in.write_text(text.replace(facing, facing + "\nacceptance_half_angle_deg = 14.0"))
    site = tmp_path / "site.toml"
    r = robcal_here("init", "--dry-run", str(cfg_in), "--out", str(site), "--yes", "--check-sight", *SMALL)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "(--check-sight)? yes (--yes)" in r.stdout and "replaced, visiting the new ones" in r.stdout
    sights = [rec for rec in journal(tmp_path / "site.init.jsonl") if rec["type"] == "sight"]
    assert any(not rec["seen"] for rec in sights)
    seen = np.array([rec["base_from_flange"]["translation_mm"] for rec in sights if rec["seen"]])
    cfg = load_config(site)
    for p in (*cfg.procedure.tcp_poses, *cfg.procedure.sample_poses, *cfg.procedure.verify_poses):
        assert np.min(np.linalg.norm(seen - p.translation_mm, axis=1)) < 0.01  # measured once, seen
    d = robcal_here("dry-run", str(site), "--out", str(tmp_path / "run"), "--quiet", "--no-db")
    assert d.returncode == 0, d.stderr[-3000:]
    assert result_of(tmp_path / "run")["dry_run"]["truth_inside_95"] is True
