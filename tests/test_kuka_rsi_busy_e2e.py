"""End to end on a busy PC: the shipped dry-run (configs/kr16_geocom_dryrun.toml) while
unrelated programs keep all but one core busy (plain busy processes, unpinned, at normal
priority: no affinity tricks).

A site PC always runs other programs; the RSI cycle must hold anyway. Before the loop had its
own process this run stopped at step 6-38 with "no RSI frame for 1 s" and a gear-torque fault.

This is the suite's one run of the shipped KUKA RSI + GeoCOM dry-run: the tests below assert on
its outputs (the link under load; the truth, the report, the offline re-solve), so the load is
there for all of it. The load is a floor, not a ceiling: on pytest-xdist workers (scripts/test,
.ci/run) the suite's other tests run beside it and the machine is busier still.
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from cli_runs import result_of, robcal

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "kr16_geocom_dryrun.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


@dataclass
class BusyRun:
    out: Path
    proc: subprocess.CompletedProcess[str]
    wall_s: float
    load_held: bool


@pytest.fixture(scope="module")
def busy_run(tmp_path_factory: pytest.TempPathFactory) -> BusyRun:
    n_busy = max(1, (os.cpu_count() or 2) - 1)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n_busy)]
    try:
        out = tmp_path_factory.mktemp("busy") / "run"
        t0 = time.monotonic()
        r = subprocess.run([sys.executable, "-m", "robcal", "dry-run", str(SHIPPED), "--out", str(out),
                            "--quiet"], capture_output=True, text=True, timeout=360)
        wall = time.monotonic() - t0
        held = all(p.poll() is None for p in busy)  # the load was there the whole run
    finally:
        for p in busy:
            p.kill()
            p.wait()
    return BusyRun(out, r, wall, held)


def test_shipped_dry_run_completes_with_all_but_one_core_busy(busy_run: BusyRun) -> None:
    r, out = busy_run.proc, busy_run.out
    assert busy_run.load_held
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "result.json").read_text())
    assert res["dry_run"]["truth_inside_95"] is True, res["dry_run"]
    assert res["counts"]["verify"] == 30
    links = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()
             if '"link_stats"' in line]
    assert links, "the journal keeps the RSI link statistics"
    stats = links[-1]["robot"]
    assert stats["cycles"] > 1000 and stats["strangers"] == 0 and stats["malformed_frames"] == 0
    print(f"shipped dry-run wall time {busy_run.wall_s:.1f} s with all but one core busy")


def test_shipped_dry_run_recovers_the_truth_within_its_uncertainty(busy_run: BusyRun) -> None:
    r, out = busy_run.proc, busy_run.out
    assert r.returncode == 0, r.stderr[-2000:]
    assert "report:" in r.stdout
    res = result_of(out)
    dry = res["dry_run"]
    # the truth (the cell's mounting and TCP, read from the cell, not the protocols) lies inside
    # the reported 95 % region, and the errors are consistent with the expanded uncertainty
    assert dry["truth_inside_95"] is True, dry
    k2_t = np.linalg.norm(res["uncertainty"]["translation_expanded_mm"])
    assert dry["base_error_mm"] < 1.5 * k2_t
    assert dry["tcp_error_mm"] < 1.5 * np.linalg.norm(res["uncertainty"]["tcp_expanded_mm"])
    # the paper's procedure: 4 axis points, 10 TCP poses, 5 samples, 30 verification points
    assert res["counts"] == {"home": 1, "x": 1, "y": 1, "z": 1, "tcp": 10, "sample": 5, "verify": 30}
    assert res["verification"]["n_points"] == 30 and res["verification"]["passed"] is True
    with open(out / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 49 and rows[0]["phase"] == "home"
    html = (out / "report.html").read_text()
    assert html.count("data:image/png;base64,") >= 3 and "tracker_from_base" in html
    assert {p.name for p in (out / "plots").iterdir()} >= {"verify_initial.png", "verify_optimized.png",
                                                          "rmse.png", "residuals.png"}
    # the run can be re-solved offline from its measurements.csv
    s = robcal("solve", "--measurements", str(out / "measurements.csv"), "--json",
               "--range-sigma-mm", "0.006", "--angle-sigma-urad", "5")
    assert s.returncode == 0, s.stderr
    offline = np.array(json.loads(s.stdout)["tracker_from_base"])
    online = np.array(res["tracker_from_base"])
    assert np.abs(offline[:3, 3] - online[:3, 3]).max() < 0.05
