"""``robcal history``: the calibration and check history of one or many cells (procedure/history/history.py,
docs/check.md)."""

from __future__ import annotations

import argparse
import csv
import json
import sys
from typing import Any

SHOWN = ("utc", "cell", "kind", "passed", "rmse_mm", "max_error_mm", "base_shift_mm", "base_rot_arcsec",
         "tcp_shift_mm", "ap_mm", "rp_mm", "moved", "verdict")
EXPORTED = ("id", "utc", "cell", "kind", "passed", "exit_code", "verdict", "moved", "n_points", "rmse_mm",
            "max_error_mm", "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm", "base_shift_mm",
            "base_rot_arcsec", "tcp_shift_mm", "ap_mm", "rp_mm", "simulated", "robcal_version",
            "config_sha256", "calibration_sha256", "config_path", "run_dir", "devices", "source",
            "uid", "data")


def add_db_argument(p: argparse.ArgumentParser) -> None:
    p.add_argument("--db", metavar="URL",
                   help="history database: sqlite:///PATH, a path, or postgresql://USER@HOST/DB "
                        "(default $ROBCAL_HISTORY_DB, else history.sqlite beside the run folder)")
    p.add_argument("--no-db", action="store_true", help="do not record in the history database")


def refuse_bad_db(args: argparse.Namespace, out: Any) -> None:
    """Before a run, dry-run or check moves anything: the history URL parses and, for SQLite,
    its folder can be written (exit 2 naming it), so a finished run is never left unrecorded
    for a URL that could never work."""
    from pathlib import Path

    from robcal.procedure.history.history import check_url, default_url

    if getattr(args, "no_db", False):
        return
    near = Path(out) if out is not None else Path("runs") / "new"
    check_url(args.db if args.db is not None else default_url(near))


def record(args: argparse.Namespace, run_dir: Any, *, quiet: bool = False) -> str | None:
    """After a run or check: store its outcome (a database problem is a warning: the files are
    written). Returns the message (printed unless ``quiet``; a warning always goes to stderr)."""
    from robcal.procedure.history.history import default_url, record_quietly

    if getattr(args, "no_db", False):
        return None
    ok, msg = record_quietly(args.db if args.db is not None else default_url(run_dir), run_dir)
    if not ok or not quiet:
        print(msg, file=sys.stdout if ok else sys.stderr)
    return msg


def stop_recorders(args: argparse.Namespace, kind: str, cell: str, run_dir: Any) -> list[Any]:
    """The runner subscriber that records a stopped run or check (none with --no-db)."""
    from robcal.procedure.history.history import StopRecorder, default_url

    if getattr(args, "no_db", False):
        return []
    url = args.db if args.db is not None else default_url(run_dir)
    return [StopRecorder(url, kind=kind, cell=cell, out_dir=run_dir)]


def register(sub: Any, mock_sub: Any) -> None:
    p = sub.add_parser("history", help="the trend of calibrations and checks (SQLite or PostgreSQL)",
                       description="Print or draw the stored calibrations and checks, or add to them "
                       "(--record a run/check folder, --import-csv a drift log of earlier checks).")
    p.add_argument("--db", metavar="URL",
                   help="sqlite:///PATH, a path, or postgresql://USER@HOST/DB (default "
                        "$ROBCAL_HISTORY_DB, else runs/history.sqlite)")
    p.add_argument("--cell", help="only this cell (the run configuration's [run].name)")
    p.add_argument("--since", metavar="DATE", help="from this UTC date (YYYY-MM-DD[THH:MM[:SS]]) on")
    p.add_argument("--kind", choices=("check", "calibration"), help="only checks or only calibrations")
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="JSON (one object per record) for a MES")
    out.add_argument("--csv", action="store_true", help="CSV")
    out.add_argument("--report", metavar="FILE.html", help="draw the trend into a self-contained HTML file")
    out.add_argument("--record", metavar="RUN_DIR", nargs="+",
                     help="store these run or check folders (result.json / check.json)")
    out.add_argument("--import-csv", metavar="FILE.csv",
                     help="import a drift log written by robcal check --history")
    p.set_defaults(func=_history)


def _history(args: argparse.Namespace) -> int:
    from robcal.procedure.history.history import (
        History,
        default_url,
        describe_url,
        normalise_since,
        record_from_file,
        records_from_csv,
    )

    url = args.db if args.db is not None else default_url()
    since = normalise_since(args.since) if args.since else None
    if args.record:
        recs = [record_from_file(d, cell=args.cell) for d in args.record]
        with History(url) as db:
            n = db.add_many(recs)
        print(f"history: {n} new of {len(recs)} in {describe_url(url)}")
        return 0
    if args.import_csv:
        recs = records_from_csv(args.import_csv, cell=args.cell)
        with History(url) as db:
            n = db.add_many(recs)
        print(f"history: imported {n} new of {len(recs)} rows from {args.import_csv} into "
              f"{describe_url(url)}")
        return 0
    with History(url, readonly=True) as db:  # a reader never creates or writes the database
        rows = db.rows(cell=args.cell, since=since, kind=args.kind)
    if args.report:
        from robcal.procedure.history.history_report import write_history_report

        path = write_history_report(rows, args.report, title=args.cell or "")
        print(f"report: {path} ({len(rows)} records)")
        return 0
    for r in rows:
        r["devices"] = json.loads(r["devices"]) if r.get("devices") else None
    if args.json:
        for r in rows:
            r["data"] = json.loads(r["data"]) if r.get("data") else None
        json.dump(rows, sys.stdout, indent=1)
        sys.stdout.write("\n")
        return 0
    if args.csv:
        w = csv.writer(sys.stdout)
        w.writerow(EXPORTED)
        for r in rows:
            w.writerow(["" if r.get(k) is None else
                        (json.dumps(r[k], sort_keys=True) if k == "devices" else r[k]) for k in EXPORTED])
        return 0
    if not rows:
        print(f"history: no records in {describe_url(url)}"
              + (f" for cell {args.cell!r}" if args.cell else "") + (f" since {since}" if since else ""))
        return 0
    print("  ".join(_head(c) for c in SHOWN))
    for r in rows:
        print("  ".join(_cell(c, r.get(c)) for c in SHOWN))
    return 0


_WIDTH = {"utc": 20, "cell": 16, "kind": 11, "passed": 6, "moved": 22}
#: columns never cut: a cell name is what --cell takes, so the table shows it whole
_WHOLE = ("verdict", "cell")


def _w(c: str) -> int:
    return max(_WIDTH.get(c, 9), len(c))


def _head(c: str) -> str:
    return c.ljust(_w(c))


def _cell(c: str, v: Any) -> str:
    if v is None:
        s = "-"
    elif isinstance(v, bool):
        s = "yes" if v else "no"
    elif isinstance(v, float):
        s = f"{v:.1f}" if c.endswith("arcsec") else f"{v:.4f}"
    else:
        s = str(v)
    return s.ljust(_w(c)) if c in _WHOLE else s[:_w(c)].ljust(_w(c))
