"""End to end on a busy PC: the KUKA RSI kinematics dry-run (configs/kr16_geocom_kinematics_dryrun.toml,
its designed poses at up to 50°/s per axis in [safety]) completes every time with all but one
core busy (issue 24: it stopped in 6 of 21 loaded runs with "1073 Command gear torque A6:
following error 0.51-0.60°", held cycles at speed). The driver now keeps every plan at the
joint speed and acceleration at which 8 consecutive held cycles stay within the drives'
tolerance (drivers/kuka_rsi/holds.py, docs/kuka-rsi.md). bench/rsi_busy_dryrun.py runs it 20
times and prints the figure; this asserts it on 3 runs.

Marked ``exclusive``: it makes its own load, so it runs with no other test beside it.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "kr16_geocom_kinematics_dryrun.toml"
RUNS = 3

pytestmark = [pytest.mark.slow, pytest.mark.exclusive, pytest.mark.timeout(1500)]


def test_the_kinematics_dry_run_is_never_stopped_by_load(tmp_path: Path) -> None:
    n_busy = max(1, (os.cpu_count() or 2) - 1)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n_busy)]
    codes, tails = [], []
    try:
        for i in range(RUNS):
            r = subprocess.run([sys.executable, "-m", "robcal", "dry-run", str(CONFIG), "--out",
                                str(tmp_path / f"run{i}"), "--quiet", "--no-db"],
                               capture_output=True, text=True, timeout=480)
            codes.append(r.returncode)
            tails.append(r.stderr[-600:])
            assert all(p.poll() is None for p in busy), "the load died"
    finally:
        for p in busy:
            p.kill()
            p.wait()
    assert codes == [0] * RUNS, list(zip(codes, tails, strict=True))
    for i in range(RUNS):
        log = (tmp_path / f"run{i}" / "mocks.log").read_text()
        assert "gear torque" not in log
        assert "mock kuka-rsi: " in log and ("late cycles" in log)  # the controller's late-run record
