"""The user commands a site engineer types, end to end against mock devices this test starts
in their own process (`robcal mock serve`), over real sockets: `robcal run CONFIG`, a run
stopped by a dropped robot link, `robcal run --resume RUN_DIR`, then `robcal report RUN_DIR`.

The robot is the Modbus mock (no real-time link, so a busy machine does not make it fail);
the config is the test one the Modbus dry-run tests use, without its [mock] tables (the site
config a user writes), pointed at the mocks' addresses.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from cli_runs import journal, robcal_here, slower_clock

SMALL = Path(__file__).parent / "procedure_data" / "modbus_small.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]


@pytest.fixture
def site(tmp_path: Path) -> Iterator[Path]:
    """Mocks serving the world of SMALL with one dropped Modbus connection mid-move, and a site
    config (no [mock]) pointing at them."""
    world = tmp_path / "world.toml"
    # the clock at 20×: the move the fault waits for spans the driver's polls
    world.write_text(slower_clock(SMALL.read_text()) + """
[[mock.faults]]
target = "robot"
kind = "modbus_drop"
params = { when = "moving", after_moves = 2 }
""")
    proc = subprocess.Popen([sys.executable, "-m", "robcal", "mock", "serve", str(world), "--json",
                             "--exit-on-stdin-close"],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        addresses = json.loads(proc.stdout.readline())
        text = SMALL.read_text().split("\n[mock]")[0]
        assert 'url = "socket://127.0.0.1:0"' in text and 'url = "modbus://127.0.0.1:502"' in text
        text = (text.replace('url = "socket://127.0.0.1:0"', f'url = "{addresses["tracker"]["url"]}"')
                .replace('url = "modbus://127.0.0.1:502"', f'url = "{addresses["robot"]["url"]}"'))
        cfg = tmp_path / "site.toml"
        cfg.write_text(text)
        yield cfg
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()


def test_run_stopped_then_resumed_then_reported(site: Path, tmp_path: Path) -> None:
    out = tmp_path / "run"
    r = robcal_here("run", str(site), "--out", str(out), "--quiet", "--no-db")
    assert r.returncode == 3, (r.returncode, r.stderr[-2000:])
    assert f"robcal run --resume {out}" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "result.json").exists()
    first = [rec["response"] for rec in journal(out) if rec["type"] == "done"
             and isinstance(rec.get("response"), dict) and "phase" in rec["response"]]
    assert 0 < len(first) < 20

    r = robcal_here("run", "--resume", str(out), "--quiet", "--no-db")
    assert r.returncode == 0, r.stderr[-2000:]
    assert "verification on" in r.stdout and "expanded uncertainty" in r.stdout
    res = json.loads((out / "result.json").read_text())
    assert "dry_run" not in res  # a run on devices knows no truth
    assert res["counts"] == {"home": 1, "x": 1, "y": 1, "z": 1, "tcp": 6, "sample": 5, "verify": 5}
    with open(out / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 20 == len(set(res["point_labels"]))
    for m in first:  # measured before the drop: kept, not measured again
        i = res["point_labels"].index(m["label"])
        assert [float(rows[i][c]) for c in ("tracker_x", "tracker_y", "tracker_z")] == pytest.approx(
            [m["tracker"]["x_mm"], m["tracker"]["y_mm"], m["tracker"]["z_mm"]], abs=1e-6)
    assert res["verification"]["passed"] is True

    # robcal report: solves the journal again and rewrites the outputs; the same numbers
    (out / "report.html").unlink()
    r = robcal_here("report", str(out))
    assert r.returncode == 0, r.stderr[-2000:]
    again = json.loads((out / "result.json").read_text())
    np.testing.assert_allclose(again["tracker_from_base"], res["tracker_from_base"], atol=1e-9)
    np.testing.assert_allclose(again["covariance"], res["covariance"], rtol=1e-9, atol=1e-18)
    html = (out / "report.html").read_text()
    assert "tracker_from_base" in html and "The uncertainty checked against the residuals" in html
