"""End to end over a real bus between processes: `robcal dry-run` through the cia402-can driver
and the six-drive mock in its own process (`robcal mock serve`), on python-can's udp_multicast
bus in an interface-local IPv6 group; a drive fault mid-run, the resume, the pre-flight's joint
limits, and `robcal robot read/move --driver cia402-can` for commissioning."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from cli_runs import journal, result_of, robcal_here
from inproc import robcal_inproc

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "kr16_cia402_dryrun.toml"
SMALL = Path(__file__).parent / "procedure_data" / "cia402_small.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_shipped_cia402_dry_run_recovers_the_truth(tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(SHIPPED), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    assert res["dry_run"]["truth_inside_95"] is True, res["dry_run"]
    assert res["counts"] == {"home": 1, "x": 1, "y": 1, "z": 1, "tcp": 10, "sample": 5, "verify": 30}
    assert res["verification"]["passed"] is True
    assert res["devices"]["robot"]["driver"] == "cia402-can"
    link = res["robot_link_stats"][0]
    assert link["moves"] >= 49 and link["emcy"] == 0


def test_drive_fault_mid_run_stops_and_the_resume_completes(tmp_path: Path) -> None:
    cfg = tmp_path / "faulty.toml"
    cfg.write_text(SMALL.read_text() + """
[[mock.faults]]
target = "robot"
kind = "drive_fault"
at_s = 0.0
params = { joint = 3, code = 0x2310, when = "moving", after_moves = 12 }   # during the 12th move
""")
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    # the EMCY frame names it, or (the EMCY lost on the UDP bus) the drive's Fault state and 0x603F
    assert "A3 (node 3)" in r.stderr and "0x2310" in r.stderr and "over-current" in r.stderr
    assert "Traceback" not in r.stderr
    faults = [rec for rec in journal(out) if rec["type"] == "fault"]
    assert [f["error"] for f in faults] == ["DriveFaultError"]
    measured = [rec for rec in journal(out) if rec["type"] == "step" and rec["step"]["kind"] == "measure"]
    assert 0 < len(measured) < 20
    r = robcal_here("dry-run", str(SMALL), "--out", str(out), "--resume", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    assert len(set(res["point_labels"])) == 20
    measures = [rec for rec in journal(out) if rec["type"] == "step" and rec["step"]["kind"] == "measure"]
    assert len({m["step"]["label"] for m in measures}) == len(measures) == 20
    assert res["dry_run"]["truth_inside_95"] is True


def test_preflight_refuses_a_target_outside_a_joint_limit(tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "limits.toml"
    cfg.write_text(SMALL.read_text().replace(
        "[safety]\n", "[safety]\njoint_limits_deg = [[-10, 10], [-185, 35], [-120, 156], [-350, 350], "
                      "[-130, 130], [-350, 350]]\n", 1))
    assert "joint_limits_deg = [[-10, 10]" in cfg.read_text()
    out = tmp_path / "run"
    r = robcal_inproc(capsys, "dry-run", str(cfg), "--out", str(out))
    assert r.returncode == 2, r.stderr[-2000:]
    assert "joint A1 target" in r.stderr and "outside its limits [-10.0°, 10.0°]" in r.stderr
    assert "Traceback" not in r.stderr
    assert not (out / "journal.jsonl").exists()


def test_robot_read_and_move_commission_the_arm(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    serve = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "serve", str(SMALL), "--json",
                              "--loopback"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                             stdin=subprocess.PIPE)
    try:
        assert serve.stdout is not None
        line = json.loads(serve.stdout.readline())
        bus = line["driver_options"]["robot"]
        assert bus["interface"] == "udp_multicast" and bus["channel"].startswith("ff01:")
        opts = ["--option", f"interface={bus['interface']}", "--option", f"channel={bus['channel']}",
                "--option", f"bus={json.dumps(bus['bus'])}", "--option", "model=kr16_2",
                "--option", "counts_per_rev=[1048576,1048576,1048576,1048576,1048576,1048576]"]
        r = robcal_inproc(capsys, "robot", "read", "--driver", "cia402-can", *opts, "--json")
        assert r.returncode == 0, r.stderr[-2000:]
        read = json.loads(r.stdout)
        assert read["joints_deg"] == pytest.approx([0.0, -90.0, 90.0, 0.0, 30.0, 0.0], abs=1e-3)
        assert read["values"]["A1 (node 1)"]["state"] == "operation_enabled"
        x, y, z, a, b, c = read["pose"]
        target = f"{x + 20},{y - 10},{z + 15},{a},{b},{c}"
        r = robcal_inproc(capsys, "robot", "move", "--driver", "cia402-can", *opts, "--pose", target,
                          "--speed", "100", "--json")
        assert r.returncode == 0, r.stderr[-2000:]
        r = robcal_inproc(capsys, "robot", "read", "--driver", "cia402-can", *opts, "--json")
        assert r.returncode == 0, r.stderr[-2000:]
        got = json.loads(r.stdout)["pose"]
        assert got[:3] == pytest.approx([x + 20, y - 10, z + 15], abs=0.02)
    finally:
        serve.terminate()
        serve.wait(timeout=10)
