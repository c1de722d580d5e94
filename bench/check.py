#!/usr/bin/env python3
"""Time a scheduled recalibration check on the shipped cell (mocks in their own process).

    python bench/check.py                  # time-scaled mocks (the shipped config's clocks)
    python bench/check.py --realtime       # every clock at 1× (motion and measurement in real time)
    python bench/check.py --iso-cycles 30  # with ISO 9283 (5 poses × cycles)

Makes one calibration dry-run (not timed), then times `robcal check --dry-run` against it:
the whole command, the check's procedure (journal start to stop), the time by step kind, and
prints the check's verdicts. A site's check is the procedure time at 1× plus the start-up.
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def robcal(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "robcal", *args], capture_output=True, text=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "kr16_geocom_dryrun.toml"))
    ap.add_argument("--realtime", action="store_true", help="run every mock clock at 1×")
    ap.add_argument("--iso-cycles", type=int, default=0,
                    help="add [check.iso9283] with this many cycles")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        text = Path(args.config).read_text()
        cal_cfg = Path(tmp) / "cal.toml"
        cal_cfg.write_text(text)
        if args.realtime:
            text = re.sub(r"(?m)^time_scale = [0-9.]+", "time_scale = 1.0", text)
        if args.iso_cycles:
            text += f"\n[check.iso9283]\ncycles = {args.iso_cycles}\ncube_side_mm = 300.0\n"
        chk_cfg = Path(tmp) / "check.toml"
        chk_cfg.write_text(text)
        r = robcal("dry-run", str(cal_cfg), "--out", f"{tmp}/cal", "--quiet", "--no-db")
        if r.returncode != 0:
            print(r.stderr, file=sys.stderr)
            return r.returncode
        t0 = time.monotonic()
        r = robcal("check", str(chk_cfg), "--calibration", f"{tmp}/cal/result.json", "--dry-run",
                   "--out", f"{tmp}/chk", "--quiet", "--db", f"{tmp}/h.sqlite", "--json")
        wall = time.monotonic() - t0
        if r.returncode not in (0, 4):
            print(r.stderr, file=sys.stderr)
            return r.returncode
        recs = [json.loads(line) for line in Path(f"{tmp}/chk/journal.jsonl").read_text().splitlines()]
        steps: dict[int, tuple[str, float]] = {}
        by_kind: dict[str, float] = {}
        n = 0
        for rec in recs:
            if rec["type"] == "step":
                steps[rec["seq"]] = (rec["step"]["kind"], rec["t_host_s"])
                n += rec["step"]["kind"] == "measure"
            elif rec["type"] == "done" and rec["seq"] in steps:
                kind, t = steps[rec["seq"]]
                by_kind[kind] = by_kind.get(kind, 0.0) + rec["t_host_s"] - t
        mes = json.loads(r.stdout)
        print(f"config: {args.config}{' (real time)' if args.realtime else ' (time-scaled mocks)'}"
              f"{f', ISO 9283 {args.iso_cycles} cycles' if args.iso_cycles else ''}")
        print(f"points measured: {n}")
        print(f"check command wall time (mocks, pre-flight, procedure, evaluation, history): {wall:.1f} s")
        print(f"check procedure (journal start to stop): {recs[-1]['t_host_s'] - recs[0]['t_host_s']:.1f} s")
        for kind, t in sorted(by_kind.items(), key=lambda kv: -kv[1]):
            print(f"  {kind:10s} {t:7.1f} s")
        print(f"exit {mes['exit_code']}: {mes['verdict']}")
        print(f"drift: {mes['drift']}")
        if mes.get("ap_mm") is not None:
            print(f"ISO 9283: AP {mes['ap_mm']:.4f} mm, RP {mes['rp_mm']:.4f} mm (tracker alone "
                  f"{mes['rp_tracker_mm']:.4f} mm)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
