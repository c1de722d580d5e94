"""``robcal compensate RUN_DIR --targets FILE --out FILE``: commands that make the real arm reach
the targets under the run's identified kinematics (procedure/outputs/compensate.py,
docs/solver.md "Using the identified model")."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any, mock_sub: Any) -> None:
    p = sub.add_parser("compensate", help="compensate targets with the identified kinematics",
                       description="Read targets (flange poses in the robot base frame: a CSV "
                       "name,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg or name,x_mm,y_mm,z_mm,rx_rad,ry_rad,rz_rad; a "
                       "KUKA .dat with DECL E6POS/POS/FRAME; a URScript .script with p[...] literals) and "
                       "write, in the same format, the poses to command to a controller on its nominal "
                       "model so that the arm, as RUN_DIR's kinematic identification measured it, reaches "
                       "them. OUT.json beside the output holds the provenance and each target's predicted "
                       "accuracy. Refuses a run without an identified model.")
    p.add_argument("run_dir", help="a run folder with a kinematic identification (or its result.json)")
    p.add_argument("--targets", required=True, metavar="FILE", help="the targets (.csv, .dat, .script)")
    p.add_argument("--out", required=True, metavar="FILE", help="the compensated file (same format)")
    p.set_defaults(func=_compensate)


def _compensate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from robcal.errors import ConfigError
    from robcal.procedure.outputs.compensate import compensate_file
    from robcal.procedure.outputs.targetfiles import format_of

    if format_of(args.targets) != format_of(args.out):
        raise ConfigError(f"--out {args.out}: write the same format as --targets {args.targets} "
                          f"(a {Path(args.targets).suffix} file)")
    if Path(args.out).resolve() == Path(args.targets).resolve():
        raise ConfigError(f"--out {args.out}: the targets file itself; choose another file")
    side = compensate_file(args.run_dir, args.targets, args.out)
    rows = side["targets"]
    worst = max(rows, key=lambda r: r["change_norm_mm"])
    sig = [r["predicted_sigma_mm"] for r in rows]
    print(f"{len(rows)} targets compensated with the identified model of {side['provenance']['run']}: "
          f"changes up to {worst['change_norm_mm']:.3f} mm / "
          f"{max(r['change_deg'] for r in rows) * 3600:.1f} arcsec ({worst['name']}); predicted accuracy "
          f"{min(sig):.3f}–{max(sig):.3f} mm (RMS, 3-D)")
    for w in side["warnings"]:
        print(f"robcal: warning: {w}", file=sys.stderr)
    for nc in side["not_compensated"]:
        print(f"not compensated: {nc}")
    print(args.out)
    print(f"{args.out}.json")
    return 0
