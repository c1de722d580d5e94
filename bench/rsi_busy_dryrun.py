#!/usr/bin/env python3
"""The KUKA RSI kinematics dry-run, N times, with all but one core busy: how many complete.

    python bench/rsi_busy_dryrun.py                    # 20 runs of configs/kr16_geocom_kinematics_dryrun.toml
    python bench/rsi_busy_dryrun.py -n 5 --config configs/kr16_geocom_dryrun.toml
    python bench/rsi_busy_dryrun.py --busy 0           # no load of its own (what the machine has)

The load is the suite's busy-PC load (tests/test_kuka_rsi_busy_e2e.py): ``os.cpu_count() − 1``
plain ``while True: pass`` processes, unpinned, at normal priority, for the whole bench. Each
run is ``robcal dry-run CONFIG --quiet --no-db`` (the mocks in their own process, the RSI mock at
12 ms of robot time per 4 ms of wall time). Per run it prints the exit code, the wall time, the
stop reason of a run that stopped, the driver's link statistics (late and held cycles) and the
mock controller's runs of consecutive late cycles (its log: how many held cycles in a row the
planner had to absorb, docs/kuka-rsi.md "How much hold an axis takes"); then completions/N, the
longest run of late cycles seen and the load average. Exit 0 when every run completed.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "kr16_geocom_kinematics_dryrun.toml"
_RUNS = re.compile(r"mock kuka-rsi: (late cycles (\d+) in (\d+) runs \(([^)]*)\), "
                   r"longest (\d+) consecutive|no late cycles)")


def late_runs(log: Path) -> tuple[str, dict[int, int]]:
    """The mock controller's last line about its late cycles, and the runs {length: count}."""
    text = log.read_text(encoding="utf-8", errors="replace") if log.exists() else ""
    found = _RUNS.findall(text)
    if not found:
        return "(no record)", {}
    line, _total, _n, parts, _longest = found[-1]
    runs = {}
    for part in filter(None, (p.strip() for p in parts.split(","))):
        k, n = part.split("×")
        runs[int(k)] = int(n)
    return line, runs


def link_stats(out: Path) -> dict:
    try:
        lines = (out / "journal.jsonl").read_text().splitlines()
    except OSError:
        return {}
    for line in reversed(lines):
        if '"link_stats"' in line:
            try:
                return json.loads(line).get("robot") or {}
            except json.JSONDecodeError:
                continue
    return {}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(CONFIG))
    ap.add_argument("-n", "--runs", type=int, default=20)
    ap.add_argument("--busy", type=int, default=max(1, (os.cpu_count() or 2) - 1),
                    help="busy processes (default: all cores but one)")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per run")
    args = ap.parse_args()
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    done, longest, loads = 0, 0, []
    total_runs: dict[int, int] = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for i in range(args.runs):
                out = Path(tmp) / f"run{i}"
                t0 = time.monotonic()
                try:
                    cmd = [sys.executable, "-m", "robcal", "dry-run", args.config, "--out", str(out),
                           "--quiet", "--no-db"]
                    r = subprocess.run(cmd, capture_output=True, text=True, timeout=args.timeout)
                    code, err = r.returncode, r.stderr
                except subprocess.TimeoutExpired:
                    code, err = -1, f"timed out after {args.timeout:g} s"
                wall = time.monotonic() - t0
                loads.append(os.getloadavg()[0])
                ok = code == 0
                done += ok
                line, runs = late_runs(out / "mocks.log")
                for k, n in runs.items():
                    total_runs[k] = total_runs.get(k, 0) + n
                longest = max([longest, *runs])
                st = link_stats(out)
                why = "" if ok else " — " + (err.strip().splitlines() or ["?"])[-1][:300]
                print(f"run {i + 1}/{args.runs}: exit {code} in {wall:.0f} s; driver: "
                      f"{st.get('late_cycles', '?')} late, {st.get('held_cycles', '?')} held of "
                      f"{st.get('cycles', '?')} cycles; mock: {line}{why}", flush=True)
                alive = all(p.poll() is None for p in busy)
                if not alive:
                    print("the busy load died: the figures below are not under load", flush=True)
    finally:
        for p in busy:
            p.kill()
            p.wait()
    parts = ", ".join(f"{k}×{total_runs[k]}" for k in sorted(total_runs)) or "none"
    print(f"\ncompleted {done}/{args.runs} with {args.busy} busy process(es) on {os.cpu_count()} cores "
          f"(load average {min(loads):.1f}-{max(loads):.1f}); runs of consecutive late cycles: {parts}; "
          f"longest {longest}")
    return 0 if done == args.runs else 1


if __name__ == "__main__":
    sys.exit(main())
