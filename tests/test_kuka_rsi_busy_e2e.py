"""End to end on a busy PC: the shipped dry-run while unrelated programs keep all but one core
busy (plain busy processes, unpinned, at normal priority: no affinity tricks).

A site PC always runs other programs; the RSI cycle must hold anyway. Before the loop had its
own process this run stopped at step 6-38 with "no RSI frame for 1 s" and a gear-torque fault.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "configs" / "kr16_geocom_dryrun.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def test_shipped_dry_run_completes_with_all_but_one_core_busy(tmp_path: Path) -> None:
    n_busy = max(1, (os.cpu_count() or 2) - 1)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n_busy)]
    try:
        out = tmp_path / "run"
        r = subprocess.run([sys.executable, "-m", "robcal", "dry-run", str(SHIPPED), "--out", str(out),
                            "--quiet"], capture_output=True, text=True, timeout=360)
        assert all(p.poll() is None for p in busy)  # the load was there the whole run
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert r.returncode == 0, r.stderr[-2000:]
    res = json.loads((out / "result.json").read_text())
    assert res["dry_run"]["truth_inside_95"] is True, res["dry_run"]
    assert res["counts"]["verify"] == 30
    links = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()
             if '"link_stats"' in line]
    assert links, "the journal keeps the RSI link statistics"
    stats = links[-1]["robot"]
    assert stats["cycles"] > 1000 and stats["strangers"] == 0 and stats["malformed_frames"] == 0
