"""End to end: `robcal dry-run` of the shipped UR5e + T2SA configuration against the mocks in a
separate process (the mock UR controller on its own 127.0.0.N, the T2SA tracker), through the
production drivers (ur_rtde 1.6.5 in the ur-rtde driver's worker process), over real sockets.

The shipped configuration runs once (``shipped_run``, module scope); the scenarios (faults, resume,
refusals) run on tests/procedure_data/ur_small.toml, the same cell with 20 points and the mock
clocks at their fastest (docs/cell.md, "How fast the mock clocks may run"). Every command runs in
this process through robcal.cli.main (tests/inproc.py, cli_runs.robcal_here); ``robcal mock
serve`` runs as a child, its lifetime is under test."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_runs import measured as measured_responses
from cli_runs import records, result_of, robcal_here, with_text
from inproc import robcal_inproc
from ur_harness import needs_ur_rtde

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "ur5e_t2sa_dryrun.toml"
SMALL = Path(__file__).parent / "procedure_data" / "ur_small.toml"
SMALL_POINTS = 20  # ur_small.toml: home, x, y, z, 6 TCP poses, 5 sample points, 5 verification points

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400), needs_ur_rtde]


def robcal(*args: str) -> subprocess.CompletedProcess[str]:
    """``robcal ARGS`` in this process (cli_runs.robcal_here: the exit code, stdout and stderr a
    child would give; nothing here tests the process itself). The dry-run's mocks and the
    ur-rtde driver's worker still run in their own processes; the module's timeout bounds a hang."""
    return robcal_here(*args)


def measured(run: Path) -> int:
    return len(measured_responses(run))


def with_faults(tmp_path: Path, text: str, base: Path = SMALL) -> Path:
    return with_text(tmp_path, base, text)


@pytest.fixture(scope="module")
def shipped_run(tmp_path_factory: pytest.TempPathFactory,
                ) -> tuple[subprocess.CompletedProcess[str], Path, float]:
    """`robcal dry-run` of the shipped UR5e configuration, once for the module."""
    out = tmp_path_factory.mktemp("ur5e_shipped") / "run"
    t0 = time.monotonic()
    r = robcal("dry-run", str(SHIPPED), "--out", str(out), "--quiet")
    return r, out, time.monotonic() - t0


def test_shipped_ur5e_dry_run_recovers_the_truth(
        shipped_run: tuple[subprocess.CompletedProcess[str], Path, float]) -> None:
    r, out, wall = shipped_run
    assert r.returncode == 0, r.stderr[-3000:]
    res = result_of(out)
    dry = res["dry_run"]
    assert dry["truth_inside_95"] is True, dry
    assert res["counts"] == {"home": 1, "x": 1, "y": 1, "z": 1, "tcp": 10, "sample": 5, "verify": 30}
    assert res["verification"]["passed"] is True
    start = next(rec for rec in records(out) if rec["type"] == "start")
    robot = start["devices"]["robot"]
    assert robot["controller"].startswith("UR 5.11") and "TCP offset set to zero" in robot["tcp_mode"]
    assert robot["address"].startswith("127.0.0.")
    print(f"UR5e dry-run wall time {wall:.1f} s, measuring {dry.get('wall_time_s', 0):.1f} s")


def test_protective_stop_mid_run_stops_resumably_and_the_resume_completes(tmp_path: Path) -> None:
    cfg = with_faults(tmp_path, """
[[mock.faults]]
target = "robot"
kind = "protective_stop"
params = { after_moves = 10, after_move_s = 0.1 }
""")
    out = tmp_path / "run"
    r = robcal("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 3, (r.returncode, r.stderr[-3000:])
    assert "protective stop" in r.stderr and "resumable" in r.stderr and "Traceback" not in r.stderr
    n = measured(out)
    assert 0 < n < SMALL_POINTS
    faults = [rec for rec in records(out) if rec["type"] == "fault"]
    assert faults and faults[-1]["error"] == "ProtectiveStopError"
    assert not (out / "result.json").exists()
    # the operator has inspected and unlocked it; the world without the fault, same configuration
    r = robcal("dry-run", str(SMALL), "--out", str(out), "--resume", "--quiet")
    assert r.returncode == 0, r.stderr[-3000:]
    res = result_of(out)
    assert sum(res["counts"].values()) == SMALL_POINTS
    assert any(f["error"] == "ProtectiveStopError" for f in res["faults"])
    assert res["dry_run"]["truth_inside_95"] is True


def test_stalled_stream_is_detected_and_stops_the_run(tmp_path: Path) -> None:
    # for_s is robot time: 2000 s are 20 s of wall time at ur_small's 100x, ten times the driver's
    # stall_timeout_s there (2 s). call_timeout_s: once the stall is seen, the driver's stopL waits on a
    # controller that sends nothing; 2 s (default 8 s) bounds that wait; every call to the mock
    # is answered in milliseconds otherwise
    base = with_text(tmp_path, SMALL, "", name="stall_base.toml")
    base.write_text(base.read_text().replace("accel_mm_s2 = 1200.0\n",
                                             "accel_mm_s2 = 1200.0\ncall_timeout_s = 2.0\n", 1))
    assert "call_timeout_s = 2.0" in base.read_text()
    cfg = with_faults(tmp_path, """
[[mock.faults]]
target = "robot"
kind = "stall"
params = { after_moves = 10, for_s = 2000.0 }
""", base=base)
    out = tmp_path / "run"
    r = robcal("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 3, (r.returncode, r.stderr[-3000:])
    assert "stalled" in r.stderr and "resumable" in r.stderr and "Traceback" not in r.stderr
    faults = [rec for rec in records(out) if rec["type"] == "fault"]
    assert faults[-1]["error"] == "ConnectionLostError" and "timestamp stayed" in faults[-1]["message"]


def test_refused_script_upload_is_a_clear_error_before_anything_moves(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = with_faults(tmp_path, """
[[mock.faults]]
target = "robot"
kind = "refuse_script"
count = 1
""")
    out = tmp_path / "run"
    r = robcal_inproc(capsys, "dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode != 0
    assert "did not run ur_rtde's control script" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "journal.jsonl").exists() or measured(out) == 0


def test_preflight_refuses_an_unreachable_ur_pose_before_anything_moves(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    far = tmp_path / "far.toml"
    far.write_text(SMALL.read_text()
                   .replace("box_min_mm = [-800.0, -450.0, 250.0]", "box_min_mm = [-1300.0, -450.0, 250.0]")
                   .replace("max_step_mm = 700.0", "max_step_mm = 1500.0")
                   .replace("[-641.9, 16.7, 607.9, 2.22144, 2.22144, 0.0]",
                            "[-1250.0, 16.7, 607.9, 2.22144, 2.22144, 0.0]"))
    assert "[-1250.0, 16.7, 607.9" in far.read_text() and "max_step_mm = 1500.0" in far.read_text()
    out = tmp_path / "b"
    r = robcal_inproc(capsys, "dry-run", str(far), "--out", str(out))
    assert r.returncode == 2, r.stderr[-2000:]
    assert "sample[3] is not reachable by a nominal ur5e" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    assert not (out / "journal.jsonl").exists()


def test_mock_serve_starts_the_ur_mock_and_the_cli_reads_and_moves_it(
        capsys: pytest.CaptureFixture[str]) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "serve", str(SHIPPED), "--json",
                             "--loopback", "--exit-on-stdin-close"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert proc.stdout is not None and proc.stdin is not None
        line = json.loads(proc.stdout.readline())
        host = line["driver_options"]["robot"]["host"]
        assert host.startswith("127.0.0.") and line["robot"]["rtde"] == 30004
        r = robcal_inproc(capsys, "robot", "read", "--driver", "ur-rtde", "--option", f"host={host}",
                          "--pose-convention", "ur_rotvec_mm_rad", "--json")
        assert r.returncode == 0, r.stderr[-2000:]
        got = json.loads(r.stdout)
        # the cell's home: joints 0, -90, 90, -90, -90, 0 deg; UR5e tool0 at (-491.9, -133.3, 487.9) mm
        assert got["joints_deg"] == pytest.approx([0.0, -90.0, 90.0, -90.0, -90.0, 0.0], abs=1e-3)
        assert got["pose"][:3] == pytest.approx([-491.9, -133.3, 487.9], abs=1e-3)
        assert got["values"]["runtime_state"] == "PLAYING" and got["values"]["safety_status_bits"] == 1
        r = robcal_inproc(capsys, "robot", "move", "--driver", "ur-rtde", "--option", f"host={host}",
                          "--pose-convention", "ur_rotvec_mm_rad", "--pose=-450,-133.3,520,2.22144,2.22144,0",
                          "--speed", "100", "--json")
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads(r.stdout)["pose"][:3] == pytest.approx([-450.0, -133.3, 520.0], abs=0.01)
        r = robcal_inproc(capsys, "robot", "move", "--driver", "ur-rtde", "--option", f"host={host}",
                          "--pose-convention", "ur_rotvec_mm_rad",
                          "--pose=-450,-133.3,5200,2.22144,2.22144,0")
        assert r.returncode == 2 and "safety box" in r.stderr and "Traceback" not in r.stderr
        proc.stdin.close()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
