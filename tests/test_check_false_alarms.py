"""The recalibration check's false-alarm rate on an unchanged cell, measured through the mocks.

Each trial is a calibration of the small Modbus cell (its noise seeded by the trial) and a check
of the same, unchanged cell with fresh noise (``[mock].seed_noise``), both through the production
drivers against the mock devices on loopback sockets, in this process (bench/check_false_alarms.py
runs the same, ≥ 40 trials, through the CLI, and prints the figures). Every trial has its own
calibration: the check compares with the calibration's measured points, so one calibration's
noise is in every check made against it.

At the shipped α = 1 % a handful of checks cannot tell a right rate from a wrong one, so these
run at α = 0.5 ([check].alpha), where Binomial(10, 0.5) puts the count of false alarms in [1, 9]
with 99 %: the noise replayed (every check alike) gives 0 or 10, and so does a drift test whose
covariance is far too small or too large.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from scipy.stats import binom

ROOT = Path(__file__).resolve().parents[1]
CELL = Path(__file__).parent / "procedure_data" / "modbus_small.toml"
N, ALPHA = 10, 0.5

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


def _bench():
    path = ROOT / "bench" / "check_false_alarms.py"
    spec = importlib.util.spec_from_file_location("check_false_alarms", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_checks_of_an_unchanged_cell_with_fresh_noise_alarm_at_the_rate_alpha(tmp_path: Path) -> None:
    bench = _bench()
    cfg = tmp_path / "cell.toml"
    cfg.write_text(bench.with_alpha(CELL.read_text(), ALPHA))
    results = []
    for i in range(N):
        cal = bench.calibrate_in_process(cfg, tmp_path / f"cal{i}", 5000 + i)
        results.append(bench.check_in_process(cfg, cal, tmp_path / f"chk{i}", 6000 + i))
    tests = [r["drift"]["test"] for r in results]
    assert all(t["alpha"] == ALPHA and t["dof"] == 6 for t in tests), tests[0]
    assert [r["simulated_noise_seed"] for r in results] == [6000 + i for i in range(N)]
    stats = [t["statistic"] for t in tests]
    assert len(set(stats)) == N, stats  # fresh noise: no check replays another's draws
    alarms = sum(bool(r["drift"]["significant"]) for r in results)
    assert alarms == sum(s > t["limit"] for s, t in zip(stats, tests, strict=True))
    lo, hi = int(binom.ppf(0.005, N, ALPHA)), int(binom.isf(0.005, N, ALPHA))
    assert (lo, hi) == (1, 9)
    assert lo <= alarms <= hi, (alarms, stats)
    # the control: the same noise seed against the same calibration replays the check exactly
    again = bench.check_in_process(cfg, tmp_path / "cal0" / "result.json", tmp_path / "again", 6000)
    assert again["drift"]["test"]["statistic"] == pytest.approx(stats[0], rel=1e-9)
