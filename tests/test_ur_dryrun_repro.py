"""The UR5e + T2SA dry-run is reproducible: the same configuration and seed, run twice, gives a
byte-identical measurements.csv (every robot pose and tracker reading), as the KUKA dry-runs do.

Both runs go through robcal.cli.main in this process (tests/cli_runs.robcal_here; each starts its
mocks in a child process, the UR controller on its own 127.0.0.N) on tests/procedure_data/
ur_small.toml, the mock clocks at their fastest. What stays timing-dependent, and is not compared:
the journal's host and robot timestamps and the stream statistics (docs/cell.md, "What a dry-run
reproduces")."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from cli_runs import robcal_here
from ur_harness import needs_ur_rtde

SMALL = Path(__file__).parent / "procedure_data" / "ur_small.toml"

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300), needs_ur_rtde]


def _differences(a: Path, b: Path) -> list[str]:
    """Row by row, the columns whose text differs, with the difference when numeric."""
    ra, rb = list(csv.DictReader(a.open())), list(csv.DictReader(b.open()))
    out = [f"{len(ra)} rows vs {len(rb)} rows"] if len(ra) != len(rb) else []
    for i, (x, y) in enumerate(zip(ra, rb, strict=False)):
        cols = []
        for k in x:
            if x[k] != y.get(k):
                try:
                    cols.append(f"{k} {float(x[k]) - float(y[k]):+.3g}")
                except (TypeError, ValueError):
                    cols.append(f"{k} {x[k]!r}/{y.get(k)!r}")
        if cols:
            out.append(f"row {i + 1} ({x.get('phase')}): " + ", ".join(cols))
    return out


def test_the_same_ur_dry_run_twice_measures_byte_identical_values(tmp_path: Path) -> None:
    runs = []
    for name in ("first", "second"):
        out = tmp_path / name
        r = robcal_here("dry-run", str(SMALL), "--out", str(out), "--quiet")
        assert r.returncode == 0, r.stderr[-3000:]
        # every reading with the arm at rest (the mock tracker warns of one while it moved)
        mocks_log = (out / "mocks.log").read_text()
        assert "mock UR" in mocks_log and "while the arm moved" not in mocks_log, mocks_log[-3000:]
        runs.append(out / "measurements.csv")
    a, b = (p.read_bytes() for p in runs)
    assert a.count(b"\n") == 21  # the header and ur_small's 20 points
    assert a == b, "\n".join(_differences(*runs)[:25])
