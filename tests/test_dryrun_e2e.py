"""End to end: `robcal dry-run` against the mocks in separate processes, over real sockets.

These run the production drivers (GeoCOM over TCP; KUKA RSI over UDP or Modbus TCP) against the
mock devices started by `robcal mock serve`, and compare with the simulated cell's truth.
The shipped configs/kr16_geocom_dryrun.toml itself runs once, with all but one core busy, in
tests/test_kuka_rsi_busy_e2e.py, which checks its result, report and offline re-solve too.

The scenarios that do not depend on the robot's link (a recalibration check, a kill and resume,
beam breaks, an arm worse than its prior) run on the same 20-point cell driven through Modbus
(``FAST``: its mock runs at the cell clock's 20×, where RSI is bound to 3× by its 4 ms wall
cycle: docs/cell.md); the RSI-specific ones (the controller's own stop) on ``SMALL``.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_runs import measured, result_of, robcal, robcal_here, with_text

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "kr16_geocom_dryrun.toml"
SMALL = Path(__file__).parent / "procedure_data" / "dryrun_small.toml"
FAST = Path(__file__).parent / "procedure_data" / "modbus_small.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def _arm_worse_than_the_prior(tmp_path: Path, factor: float, shipped: Path = SHIPPED) -> Path:
    """The shipped config with only the simulated arm changed ([mock.robot] joint offsets and
    link errors × factor); the solver's [solver.robot_errors] prior stays as shipped."""
    head, tail = shipped.read_text().split("[mock.robot]", 1)
    section, rest = tail.split("\n[", 1)
    for key, base in (("joint_offset_sigma_deg", 0.01), ("link_error_sigma_mm", 0.1)):
        assert f"{key} = {base}" in section, key
        section = section.replace(f"{key} = {base}", f"{key} = {base * factor:g}")
    p = tmp_path / "arm_worse.toml"
    p.write_text(head + "[mock.robot]" + section + "\n[" + rest)
    return p


def test_an_arm_2x_worse_than_its_prior_stays_honest(tmp_path: Path) -> None:
    """Issue 11: with the arm 2× worse than [solver.robot_errors], the budget sees it in the
    residuals, scales the prior, and the truth lies in the reported region (or the result says
    plainly that it claims no coverage). The statistics of the self-check over many cells are in
    tests/test_uncertainty_coverage.py; this run shows it through the drivers, the CLI and the
    report."""
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(_arm_worse_than_the_prior(tmp_path, 2.0, FAST)), "--out", str(out),
                    "--quiet", "--no-db")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    sc = res["uncertainty_self_check"]
    # the arm's errors are 2× the prior's σ: the variance scale is 4. The estimate is a
    # variance ratio on ν (Satterthwaite) degrees of freedom, ŝ ~ 4·χ²_ν/ν: 4 lies inside the
    # 99 % interval computed here from ŝ and ν, and the reported 95 % interval is that same
    # interval at 95 % (recomputed here, not read back)
    from scipy.stats import chi2

    prior = sc["robot_prior"]
    est, nu = prior["estimate"], prior["dof"]
    assert 2.0 < nu < 40.0, prior
    lo99, hi99 = nu * est / chi2.ppf(0.995, nu), nu * est / chi2.ppf(0.005, nu)
    assert lo99 < 4.0 < hi99, (lo99, hi99, prior)
    np.testing.assert_allclose(prior["interval_95"], [nu * est / chi2.ppf(0.975, nu),
                                                      nu * est / chi2.ppf(0.025, nu)], rtol=1e-6)
    # the prior was judged too small (the 1× prior is outside the interval), and scaled by ŝ
    assert prior["rejected"] is True and prior["interval_95"][0] > 1.0, prior
    assert sc["robot_prior"]["scale_used"] == pytest.approx(sc["robot_prior"]["estimate"])
    cov = np.array(res["covariance"])
    kin = np.array(res["covariance_robot_kinematics"])
    assert np.trace(cov) > 1.5 * (np.trace(kin) + np.trace(np.array(res["covariance_fit"])))
    # the terminal says what happened, with the numbers
    assert "uncertainty self-check:" in r.stdout and "LARGER than [solver.robot_errors]" in r.stdout
    assert f"{sc['k']:.2f}" in r.stdout
    dry = res["dry_run"]
    if sc["coverage_claimed"]:
        # d² of the truth computed here from the truth comparison's errors and the reported
        # covariance, against the reported region
        e = np.concatenate([np.radians(np.array(dry["base_error_rot_arcsec"]) / 3600.0),
                            dry["base_error_xyz_mm"], dry["tcp_error_xyz_mm"]])
        d2 = float(e @ np.linalg.solve(cov, e))
        assert d2 == pytest.approx(dry["mahalanobis_d2"], rel=1e-3)
        assert d2 <= res["region_d2_95"] and dry["truth_inside_95"] is True, (d2, res["region_d2_95"])
    else:
        assert "NO coverage probability is claimed" in r.stdout
    html = (out / "report.html").read_text()
    assert "The uncertainty checked against the residuals" in html


def _kill_after(cmd: list[str], run_dir: Path, n_points: int, timeout: float = 120.0) -> None:
    """Start a dry-run and SIGKILL it once its journal holds ``n_points`` measurements."""
    proc = subprocess.Popen([sys.executable, "-m", "robcal", *cmd], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            if (run_dir / "journal.jsonl").exists() and len(measured(run_dir)) >= n_points:
                break
            if proc.poll() is not None:
                raise AssertionError(f"the run ended (rc {proc.returncode}) before it could be killed")
            time.sleep(0.05)
        else:
            raise AssertionError("the run never reached the kill point")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)


@pytest.fixture(scope="module")
def small_ref(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One uninterrupted run of the 20-point cell (Modbus), shared by the tests that compare
    with it."""
    ref = tmp_path_factory.mktemp("small") / "ref"
    r = robcal_here("dry-run", str(FAST), "--out", str(ref), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    return ref


def test_recalibration_check_holds_and_detects_a_moved_tracker(tmp_path: Path, small_ref: Path) -> None:
    history = tmp_path / "history.csv"
    r = robcal_here("check", str(FAST), "--calibration", str(small_ref / "result.json"), "--dry-run",
                    "--out", str(tmp_path / "c1"), "--history", str(history), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith("check: holds")
    assert "warning" not in r.stderr  # the calibration was made with this configuration
    moved = json.loads((small_ref / "result.json").read_text())
    moved["tracker_from_base"][1][3] += 1.0  # as if the tracker had been bumped 1 mm along y
    moved["provenance"]["config_sha256"] = "0" * 64  # and made with another configuration
    bad = tmp_path / "moved.json"
    bad.write_text(json.dumps(moved))
    r = robcal_here("check", str(FAST), "--calibration", str(bad), "--dry-run",
                    "--out", str(tmp_path / "c2"), "--history", str(history), "--quiet")
    assert r.returncode == 4, r.stderr[-2000:]
    assert r.stdout.startswith("check: recalibrate")
    assert "robcal: warning:" in r.stderr and "another configuration" in r.stderr
    c2_doc = json.loads((tmp_path / "c2" / "check.json").read_text())
    c2 = c2_doc["check"]
    assert any("another configuration" in w for w in c2["warnings"])
    # each check against the mocks measured with fresh noise, its seed kept (docs/check.md)
    seeds = [json.loads((tmp_path / d / "check.json").read_text())["simulated_noise_seed"]
             for d in ("c1", "c2")]
    assert all(isinstance(x, int) for x in seeds) and seeds[0] != seeds[1], seeds
    assert c2_doc["simulated"] is True
    # measured − predicted: the prediction moved +1 mm in y, so the common error is about −1 mm
    assert c2["mean_error_xyz_mm"][1] == pytest.approx(-1.0, abs=0.2)
    with open(history) as fh:
        rows = list(csv.DictReader(fh))
    assert [row["passed"] for row in rows] == ["yes", "no"]
    # both checks are in the history database beside their folders, with provenance
    from robcal.procedure.history.history import History

    with History(str(tmp_path / "history.sqlite")) as db:
        recs = db.rows()
    assert [(r["kind"], r["passed"], r["exit_code"], r["simulated"]) for r in recs] == [
        ("check", True, 0, True), ("check", False, 4, True)]
    assert recs[1]["calibration_sha256"] == hashlib.sha256(bad.read_bytes()).hexdigest()
    assert recs[0]["config_sha256"] and json.loads(recs[0]["devices"])["tracker"]
    assert recs[1]["mean_dy_mm"] == pytest.approx(c2["mean_error_xyz_mm"][1])
    # and so is the calibration the dry-run made (the shift check below writes to its own db)
    with History(str(small_ref.parent / "history.sqlite")) as db:
        (cal,) = db.rows(kind="calibration")
    assert cal["run_dir"] == str(small_ref.resolve()) and cal["simulated"] is True


def test_killed_twice_and_resumed_run_loses_and_duplicates_nothing(tmp_path: Path, small_ref: Path) -> None:
    ref = small_ref
    run = tmp_path / "killed"
    cmd = ["dry-run", str(FAST), "--out", str(run), "--quiet"]
    _kill_after(cmd, run, 3)
    before_first = measured(run)
    _kill_after([*cmd, "--resume"], run, 12)
    before_second = measured(run)
    r = robcal_here(*cmd, "--resume")
    assert r.returncode == 0, r.stderr[-2000:]
    final = result_of(run)
    with open(run / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    with open(ref / "measurements.csv") as fh:
        ref_rows = list(csv.DictReader(fh))
    # same plan, every point once, in order
    assert [row["phase"] for row in rows] == [row["phase"] for row in ref_rows]
    assert final["point_labels"] == result_of(ref)["point_labels"]
    # what was measured before each kill is used as measured, not measured again: the whole row
    # (phase, the controller's flange pose, the tracker point) as journaled
    for before in (before_first, before_second):
        for m in before[:-1]:  # the last one may not have reached its checkpoint
            i = final["point_labels"].index(m["label"])
            flange = m["robot"]["base_from_flange"]  # the settled reading the plan was answered with
            expect = [m["phase"], *flange["translation_mm"], *flange["quat_wxyz"],
                      m["tracker"]["x_mm"], m["tracker"]["y_mm"], m["tracker"]["z_mm"]]
            got = [rows[i][c] for c in ("phase", "robot_x", "robot_y", "robot_z", "robot_qw", "robot_qx",
                                        "robot_qy", "robot_qz", "tracker_x", "tracker_y", "tracker_z")]
            assert got[0] == expect[0]
            np.testing.assert_allclose([float(v) for v in got[1:]], expect[1:], atol=1e-6)
    # and the result agrees with the uninterrupted run within the fit-only σ (tracker noise and
    # repeatability): the robot's kinematic errors are common to both runs and cancel in the
    # difference, so the headline σ (which includes them) would hide a resume error 5× larger.
    # The points measured after a resume draw fresh noise (the restarted mocks), so the
    # difference has at most √2 × the fit's σ: 3√2 σ per component (a 0.5 mm shift is > 10 σ)
    fit_u = final["uncertainty_fit"]
    ref_res = result_of(ref)
    lim = 3 * np.sqrt(2.0)
    d_t = np.array(final["tracker_from_base"])[:3, 3] - np.array(ref_res["tracker_from_base"])[:3, 3]
    d_p = np.array(final["tcp_mm"]) - np.array(ref_res["tcp_mm"])
    assert np.all(np.abs(d_t) < lim * np.array(fit_u["translation_std_mm"])), (d_t, fit_u)
    assert np.all(np.abs(d_p) < lim * np.array(fit_u["tcp_std_mm"])), (d_p, fit_u)
    assert final["dry_run"]["truth_inside_95"] is True


def test_beam_breaks_mid_run_are_reacquired_and_nothing_is_lost(tmp_path: Path) -> None:
    cfg = with_text(tmp_path, FAST, """
[[mock.faults]]
target = "tracker"
kind = "beam_break"
count = 2
at_s = 120.0
""")
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    assert sum(res["counts"].values()) == 20
    assert [f["error"] for f in res["faults"]] == ["BeamBrokenError", "BeamBrokenError"]
    assert res["dry_run"]["truth_inside_95"] is True


def test_controller_fault_stops_the_run_resumably(tmp_path: Path) -> None:
    cfg = with_text(tmp_path, SMALL, """
[[mock.faults]]
target = "robot"
kind = "controller_stop"
after_readings = 6
""")
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    assert "resumable" in r.stderr and "Traceback" not in r.stderr
    # the mock controller's own reason, in the error and the journal
    assert "the mock devices said: mock kuka-rsi: RSI stopped by the controller" in r.stderr
    assert "fault injection: controller_stop" in (out / "journal.jsonl").read_text()
    got = measured(out)
    assert 6 <= len(got) < 20  # the controller stopped after the tracker's sixth good reading
    assert not (out / "result.json").exists()
    # the world without the injected fault: same configuration hash, so the resume is accepted
    r = robcal_here("dry-run", str(SMALL), "--out", str(out), "--resume", "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    assert sum(res["counts"].values()) == 20
    assert any(f["error"] == "RobotFaultError" for f in res["faults"])


def test_bad_config_and_unreachable_target_are_refused_before_motion(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Through main() in this process (the CLI's own exit code and stderr, no child Python)."""
    from robcal.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.read_text().replace("axis_distance_mm = 300.0", "axis_distance_mm = \"far\""))
    assert main(["dry-run", str(bad), "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    line = 1 + bad.read_text().splitlines().index('axis_distance_mm = "far"')
    assert f"bad.toml:{line}: [procedure].axis_distance_mm: expected a finite number" in err, err
    assert "Traceback" not in err
    far = tmp_path / "far.toml"
    far.write_text(SMALL.read_text()
                   .replace("box_max_mm = [1500.0, 600.0, 1700.0]", "box_max_mm = [2600.0, 600.0, 1700.0]")
                   .replace("max_step_mm = 800.0", "max_step_mm = 2000.0")
                   .replace("[916.832, 200.0, 1391.0, 180.0, 60.0, 180.0]",
                            "[2500.0, 200.0, 1391.0, 180.0, 60.0, 180.0]"))
    assert main(["dry-run", str(far), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "sample[3] is not reachable by a nominal kr16_2" in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "b" / "journal.jsonl").exists()


def test_mock_serve_prints_addresses_and_exits_when_stdin_closes(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "serve", str(SMALL), "--json",
                             "--robot-address", "127.0.0.1:9", "--exit-on-stdin-close"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        addresses = json.loads(line)
        assert addresses["tracker"]["url"].startswith("socket://127.0.0.1:")
        r = robcal("tracker", "measure", "--url", addresses["tracker"]["url"], "--dialect", "geocom",
                   "--json", timeout=60)
        assert r.returncode == 0, r.stderr
        assert {"x_mm", "y_mm", "z_mm"} <= set(json.loads(r.stdout))
        proc.stdin.close()
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


def test_generated_poses_dry_run_designs_the_fewest_poses_at_the_paper_s_uncertainty(tmp_path: Path) -> None:
    """The generated-poses dry-run designs its TCP poses (criterion "paper"): the fewest that reach
    the paper-style procedure's predicted uncertainty on every reported parameter, and says how
    many it chose, how many calibration points that makes and their σ. The shipped config as
    shipped: its designed poses turn the wrist far between neighbours, which RSI moves along
    joint paths (through Modbus, straight, one of those lines passes a wrist singularity and the
    pre-flight refuses it)."""
    cfg = ROOT / "configs" / "kr16_geocom_generated_dryrun.toml"
    out = tmp_path / "run"
    r = robcal_here("dry-run", str(cfg), "--out", str(out), "--quiet")
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    design = res["design"]
    assert f"design: {design['summary']}" in r.stdout
    n = res["counts"]["tcp"]
    assert design["criterion"] == "paper" and design["poses"] == n and n < 10
    assert design["points"] == 4 + n + res["counts"]["sample"] < design["reference_points"] == 19
    ref, got = design["reference_sigmas"], design["sigmas"]
    assert design["reached"]
    assert all(got[k] <= ref[k] for k in ("rotation_arcsec", "translation_mm", "tcp_mm"))
    summary = design["summary"]
    assert f"designed {n} TCP poses" in summary and f"{got['tcp_mm'] * 1000:.1f} µm" in summary
    assert res["dry_run"]["truth_inside_95"] is True


def test_check_reports_a_real_0p2_mm_base_shift_as_significant(tmp_path: Path, small_ref: Path) -> None:
    """The simulated base moved 0.2 mm along the tracker's y since the calibration: within the
    tolerance, so the check holds, but the drift is reported as significant and measured."""
    text = FAST.read_text()
    assert "translation_mm = [4006.2, 1449.3, 620.6]" in text
    shifted = tmp_path / "shifted.toml"
    shifted.write_text(text.replace("translation_mm = [4006.2, 1449.3, 620.6]",
                                    "translation_mm = [4006.2, 1449.5, 620.6]"))
    r = robcal_here("check", str(shifted), "--calibration", str(small_ref / "result.json"), "--dry-run",
                    "--out", str(tmp_path / "c"), "--quiet", "--no-db", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    mes = json.loads(r.stdout)  # --json: one object on stdout, for a plant's MES
    assert mes["exit_code"] == 0 and mes["holds"] and mes["moved"] == "moved, significant"
    assert mes["shift_mm"] == pytest.approx(0.2, abs=0.05) and mes["history"] is None
    d = json.loads((tmp_path / "c" / "check.json").read_text())["drift"]
    assert d["verdict_short"] == "moved, significant", d["verdict"]
    assert d["shift_xyz_mm"][1] == pytest.approx(0.2, abs=0.05)
    assert not (tmp_path / "history.sqlite").exists()  # --no-db


# The shipped kinematics dry-run (identification, closed loop, robcal compensate) is asserted on
# its busy run through RSI: tests/test_kuka_rsi_busy_kinematics.py.
