#!/usr/bin/env python3
"""History database: store 10 000 checks of 20 cells and time the queries a plant makes.

    python bench/history.py                       # SQLite (a temporary file)
    python bench/history.py --postgres            # also PostgreSQL: a throw-away server (tests/pg_server.py)
    python bench/history.py --url postgresql://…  # an existing server (a fresh database is best)
    python bench/history.py --n 10000 --writers 4

Prints, per back-end: the time to insert the records (one transaction per record, as checks do,
from --writers processes in parallel, and in one batch), and the time of: the whole history, one
cell, one cell since a date, the last 30 days of every cell, the count, and the HTML report of
one cell.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))


def make(i: int, cell: str) -> dict:
    t = time.gmtime(1_767_225_600 + i * 60_480)  # from 2026-01-01, a check every 0.7 days per cell
    return {"uid": f"bench-{cell}-{i}", "kind": "check", "cell": cell,
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", t), "passed": i % 17 != 0,
            "rmse_mm": 0.1 + (i % 7) * 0.01, "max_error_mm": 0.2, "tolerance_mm": 0.5,
            "base_shift_mm": 0.01 * (i % 5), "moved": "not moved",
            "n_points": 30, "exit_code": 0, "config_sha256": "ab" * 32, "data": {"check": {"rmse_mm": 0.1}}}


def _writer(url: str, cells: list[str], per_cell: int) -> None:
    from robcal.procedure.history.history import History

    with History(url) as db:
        for i in range(per_cell):
            for c in cells:
                db.add(make(i, c))


def bench(url: str, n: int, writers: int, label: str) -> None:
    from robcal.procedure.history.history import History, describe_url
    from robcal.procedure.history.history_report import write_history_report

    cells = [f"cell{k:02d}" for k in range(20)]
    per_cell = n // len(cells) // 2
    groups = [cells[k::writers] for k in range(writers)]
    ctx = mp.get_context("spawn")
    with History(url):
        pass  # schema
    t0 = time.perf_counter()
    procs = [ctx.Process(target=_writer, args=(url, g, per_cell)) for g in groups]
    for p in procs:
        p.start()
    for p in procs:
        p.join()
    t_par = time.perf_counter() - t0
    n_par = per_cell * len(cells)
    with History(url) as db:
        rest = [make(i, c) for i in range(per_cell, n // len(cells)) for c in cells]
        t0 = time.perf_counter()
        db.add_many(rest)
        t_batch = time.perf_counter() - t0
        total = db.count()
        print(f"{label}: {describe_url(url)}")
        print(f"  {n_par} records, one transaction each, {writers} writer processes: {t_par:.2f} s "
              f"({n_par / t_par:.0f} records/s)")
        print(f"  {len(rest)} records in one batch: {t_batch:.2f} s ({len(rest) / t_batch:.0f} records/s)")
        print(f"  stored: {total}")

        def timed(what: str, fn) -> object:
            best = float("inf")
            for _ in range(3):
                t = time.perf_counter()
                out = fn()
                best = min(best, time.perf_counter() - t)
            size = len(out) if isinstance(out, list) else out
            print(f"  {what:38s} {best * 1000:8.1f} ms  ({size} rows)")
            return out

        timed("whole history", lambda: db.rows())
        rows = timed("one cell", lambda: db.rows(cell="cell07"))
        timed("one cell since 2026-03-01", lambda: db.rows(cell="cell07", since="2026-03-01T00:00:00Z"))
        last = rows[-1]["utc"][:8] + "01T00:00:00Z"
        timed("every cell, the last month", lambda: db.rows(since=last))
        timed("count", lambda: db.count())
    with tempfile.TemporaryDirectory() as tmp:
        t = time.perf_counter()
        write_history_report(rows, Path(tmp) / "r.html", title="cell07")
        dt = (time.perf_counter() - t) * 1000
        print(f"  {'HTML report of one cell':38s} {dt:8.1f} ms  ({len(rows)} rows)")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=10_000)
    ap.add_argument("--writers", type=int, default=4)
    ap.add_argument("--postgres", action="store_true", help="also on a throw-away PostgreSQL server")
    ap.add_argument("--url", help="also this database URL")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        bench(f"sqlite:///{tmp}/h.sqlite", args.n, args.writers, "SQLite")
    if args.url:
        bench(args.url, args.n, args.writers, "given database")
    if args.postgres:
        import pg_server

        server, why = pg_server.start()
        if server is None:
            print(f"PostgreSQL: not measured: {why}")
            return 1
        try:
            bench(server.new_database(), args.n, args.writers,
                  "PostgreSQL (local server, Unix socket, fsync off)")
        finally:
            server.stop()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
