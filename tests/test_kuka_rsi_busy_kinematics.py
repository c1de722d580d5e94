"""End to end on a busy PC: the KUKA RSI kinematics dry-run (configs/kr16_geocom_kinematics_dryrun.toml,
its designed poses at up to 50°/s per axis in [safety]) completes with all but one core busy
(issue 24: it stopped in 6 of 21 loaded runs with "1073 Command gear torque A6: following error
0.51-0.60°", held cycles at speed). The driver now keeps every plan at the joint speed and
acceleration at which 8 consecutive held cycles stay within the drives' tolerance
(drivers/kuka_rsi/holds.py, docs/kuka-rsi.md).

One run, shared by the tests below (a module fixture). The rate is bench/rsi_busy_dryrun.py's
figure (20 runs, printed; 20 of 20 on 22 Dec 2026); what makes it hold is asserted without load
and so on every run of the suite: tests/test_kuka_rsi_holds.py injects 3, 5 and 8 lost replies at
the controller where an axis turns fastest (no fault with the bound, the gear-torque fault
without it) and tests/test_kuka_rsi_joint_path_holds.py reads back that a joint path stays at
90 % of the held-cycle speed. This is the integration: the shipped kinematics config's 65 poses
through the RSI loop at 3× with a core kept busy, the run held the whole time. (It ran three
times until issue 20: 291 s of the suite's exclusive phase for the same three assertions.)

It makes its own load; that load is a floor, not a ceiling: on pytest-xdist workers (scripts/test,
.ci/run) the suite's other tests run beside it and the machine is busier still.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from cli_runs import result_of, robcal_here

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "kr16_geocom_kinematics_dryrun.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(700)]


@dataclass
class BusyRun:
    out: Path
    proc: subprocess.CompletedProcess[str]
    load_held: bool


@pytest.fixture(scope="module")
def busy_run(tmp_path_factory: pytest.TempPathFactory) -> BusyRun:
    n_busy = max(1, (os.cpu_count() or 2) - 1)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n_busy)]
    try:
        out = tmp_path_factory.mktemp("busy_kinematics") / "run"
        r = subprocess.run([sys.executable, "-m", "robcal", "dry-run", str(CONFIG), "--out", str(out),
                            "--quiet", "--no-db"], capture_output=True, text=True, timeout=600)
        held = all(p.poll() is None for p in busy)  # the load was there the whole run
    finally:
        for p in busy:
            p.kill()
            p.wait()
    return BusyRun(out, r, held)


def test_the_kinematics_dry_run_is_never_stopped_by_load(busy_run: BusyRun) -> None:
    assert busy_run.load_held, "the load died"
    r = busy_run.proc
    assert r.returncode == 0, r.stderr[-2000:]
    log = (busy_run.out / "mocks.log").read_text()
    assert "gear torque" not in log
    assert "mock kuka-rsi: " in log and ("late cycles" in log)  # the controller's late-run record


def test_the_busy_run_went_through_the_rsi_loop(busy_run: BusyRun) -> None:
    assert busy_run.proc.returncode == 0, busy_run.proc.stderr[-2000:]
    out = busy_run.out
    links = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()
             if '"link_stats"' in line]
    assert links, "the journal keeps the RSI link statistics"
    stats = links[-1]["robot"]
    assert stats["cycles"] > 1000 and stats["strangers"] == 0 and stats["malformed_frames"] == 0
    res = json.loads((out / "result.json").read_text())
    assert res["counts"]["verify"] == 20, res["counts"]
    assert res["dry_run"]["truth_inside_95"] is True, res["dry_run"]


def test_kinematics_dry_run_identifies_the_arm_and_verifies_both_ways(busy_run: BusyRun,
                                                                       tmp_path: Path) -> None:
    """The shipped [procedure.kinematics] dry-run through the production drivers and mocks (this
    busy run, as shipped: RSI at 3×): the designed poses are measured, the identification names
    what it fixed, the 20 fresh verification points are predicted ≥ 2× better with the identified
    kinematics than with base + TCP only (the cell's arm errors dominate the latter; measured
    0.031 vs 0.121 mm), and the identified base is ≥ 3× closer to the truth (re-expressed in the
    identified model) than the base + TCP fit's, the truth inside the identification's 95 %
    region. Until issue 20 a second run of the same file (the robot through Modbus) asserted
    this in the parallel phase; the busy run is the same procedure on the same cell."""
    r, out = busy_run.proc, busy_run.out
    assert r.returncode == 0, r.stderr[-2000:]
    res = result_of(out)
    k = res["kinematics"]
    assert res["counts"]["sample"] == 5 + 30
    assert k["fixed"]["j1.offset_rad"] == "redundant" and len(k["identified"]) >= 4
    v = k["verification"]
    assert v["points"] == 20
    assert v["identified"]["rmse_mm"] * 2.0 < v["base_tcp_only"]["rmse_mm"]
    cmp = res["dry_run"]["kinematics"]
    assert cmp["base_improvement"]["translation"] >= 3.0 and cmp["base_improvement"]["rotation"] >= 3.0
    assert cmp["model_frame"]["truth_inside_95"] and cmp["nominal_frame"]["truth_inside_95"]
    assert "identified kinematics vs truth" in r.stdout
    assert "Kinematic identification" in (out / "report.html").read_text(encoding="utf-8")
    # the identified model put to use, closed-loop: 20 fresh targets commanded as they are and
    # compensated (robcal compensate's inverse), each measured and journaled; the compensated
    # RMSE within 1.5× of the tracker noise's expected RMSE at those points (measured 0.030 mm
    # against 0.024 mm; 0.129 mm as they are)
    cl = res["closed_loop"]
    assert cl["targets"] == 20 and cl["summary"] in r.stdout
    assert cl["compensated"]["rmse_mm"] <= 1.5 * cl["tracker_noise_rmse_mm"]
    assert cl["as_is"]["rmse_mm"] > 2.5 * cl["compensated"]["rmse_mm"]
    assert cl["tracker_noise_rmse_mm"] < cl["noise_floor_rmse_mm"]
    done = [json.loads(line) for line in (out / "closed_loop" / "journal.jsonl").read_text().splitlines()]
    phases = [d["response"]["phase"] for d in done if d["type"] == "done"
              and isinstance(d.get("response"), dict) and "phase" in d["response"]]
    assert phases.count("as_is") == phases.count("compensated") == 20
    assert "(closed loop)" in (out / "report.html").read_text(encoding="utf-8")
    # robcal compensate on this run: a .dat in, a .dat out
    dat = tmp_path / "out.dat"
    src = ROOT / "configs" / "examples" / "compensate_targets.dat"
    c = robcal_here("compensate", str(out), "--targets", str(src), "--out", str(dat))
    assert c.returncode == 0, c.stderr
    assert "3 targets compensated" in c.stdout and dat.read_text().count("DECL E6POS") == 2
    # a re-solve keeps the closed loop as it was measured, and says so (the last test: it rewrites
    # the run's result.json)
    rr = robcal_here("report", str(out))
    assert rr.returncode == 0, rr.stderr
    kept = result_of(out)["closed_loop"]
    assert kept["compensated"] == cl["compensated"] and "does not repeat" in kept["note"]
