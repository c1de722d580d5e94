#!/usr/bin/env python3
"""Time the full paper procedure as a dry-run (mocks in their own process, real sockets).

    python bench/dryrun.py                 # the shipped config, time-scaled mocks
    python bench/dryrun.py --realtime      # the same with every clock at 1× (motion in real time)
    python bench/dryrun.py --config FILE

Prints the machine's load (1-minute average, before and after: other work on the machine
slows every figure), the wall time of the whole command and the CPU time of its processes
(the command's and its children's, which the load does not inflate as much), the procedure's
own time (first to last journal record) and the time before and after it, the time by step kind
and per measured point (move, settle, measure, and the journal and turnaround between steps:
records written and fsynced, the plan's next step), how many moves went along joint paths and
how many straight, and the dry-run's errors against the truth.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "kr16_geocom_dryrun.toml"))
    ap.add_argument("--realtime", action="store_true", help="run every mock clock at 1×")
    args = ap.parse_args()
    cfg = Path(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        if args.realtime:
            text = cfg.read_text()
            text = re.sub(r"(?m)^time_scale = [0-9.]+", "time_scale = 1.0", text)
            cfg = Path(tmp) / cfg.name
            cfg.write_text(text)
        out = Path(tmp) / "run"
        load0 = os.getloadavg()[0]
        t0 = time.monotonic()
        started = time.time()  # the journal's clock, for the time before and after the procedure
        cmd = [sys.executable, "-m", "robcal", "dry-run", str(cfg), "--out", str(out), "--quiet"]
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        r = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.monotonic() - t0
        ended = time.time()
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return r.returncode
        recs = [json.loads(line) for line in (out / "journal.jsonl").read_text().splitlines()]
        steps: dict[int, tuple[str, float]] = {}
        by_kind: dict[str, float] = {}
        paths: dict[str, int] = {}
        between = 0.0  # from a step's end to the next step's intent: journal and turnaround
        last_end: float | None = None
        for rec in recs:
            if rec["type"] == "step":
                steps[rec["seq"]] = (rec["step"]["kind"], rec["t_host_s"])
                if last_end is not None:
                    between += rec["t_host_s"] - last_end
            elif rec["type"] in ("done", "checkpoint") and rec["seq"] in steps:
                kind, t = steps[rec["seq"]]
                by_kind[kind] = by_kind.get(kind, 0.0) + rec["t_host_s"] - t
                last_end = rec["t_host_s"]
                if "path" in rec:
                    paths[rec["path"]] = paths.get(rec["path"], 0) + 1
        res = json.loads((out / "result.json").read_text())
        n = sum(res["counts"].values())
        print(f"config: {args.config}{' (real time)' if args.realtime else ''}")
        print(f"machine load (1-min average) before / after: {load0:.2f} / {os.getloadavg()[0]:.2f} "
              f"on {os.cpu_count()} cores")
        print(f"points measured: {n}")
        print(f"whole command wall time: {wall:.1f} s (CPU time of the command, the mocks and the RSI loop "
              f"process: {cpu:.1f} s)")
        print(f"procedure (journal start to stop): {recs[-1]['t_host_s'] - recs[0]['t_host_s']:.1f} s")
        before, after = recs[0]["t_host_s"] - started, ended - recs[-1]["t_host_s"]
        print(f"  before it (start-up, imports, pre-flight, mocks and devices starting): {before:.1f} s; "
              f"after it (devices closing, mocks stopping, the solve with its Monte Carlo, the report, "
              f"the history): {after:.1f} s")
        by_kind["journal and turnaround"] = (between + by_kind.pop("checkpoint", 0.0)
                                             + by_kind.pop("note", 0.0))
        for kind in ("move", "settle", "measure", "journal and turnaround"):
            t = by_kind.get(kind, 0.0)
            print(f"  {kind:24s} {t:6.1f} s  ({1000 * t / max(n, 1):6.0f} ms per point)")
        n_moves = sum(1 for k, _ in steps.values() if k == "move")
        print(f"moves: {paths.get('joint', 0)} along joint paths, {n_moves - paths.get('joint', 0)} straight")
        first_verify = next((r["t_host_s"] for r in recs if r["type"] == "step"
                             and r["step"].get("label", "").startswith("verify[")), recs[-1]["t_host_s"])
        n_cal = sum(v for k, v in res["counts"].items() if k != "verify")
        t_cal = first_verify - recs[0]["t_host_s"]
        print(f"calibration part (before the verification points): {t_cal:.1f} s, {n_cal} points")
        if res.get("design"):
            print(f"design: {res['design']['summary']}")
        d = res["dry_run"]
        print(f"base error {d['base_error_mm'] * 1000:.1f} µm / {d['base_error_arcsec']:.1f} arcsec, "
              f"TCP error {d['tcp_error_mm'] * 1000:.1f} µm, truth inside 95 %: {d['truth_inside_95']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
