"""``robcal export RUN_DIR --format kuka|ur|abb|fanuc|ros``: the calibration in a controller's
own format (procedure/outputs/exports.py, docs/exports.md)."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def register(sub: Any, mock_sub: Any) -> None:
    from robcal.procedure.outputs.exports import FORMATS

    p = sub.add_parser("export", help="write the calibration in a controller's format",
                       description="Write the base frame (the tracker or cell frame in the robot base) "
                       "and the reflector TCP of RUN_DIR/result.json as KUKA BASE_DATA/TOOL_DATA, a "
                       "URScript feature and TCP, ABB RAPID wobjdata/tooldata, a FANUC TP program "
                       "setting UFRAME/UTOOL, or ROS static transforms (shell line, tf YAML, URDF "
                       "joints). Refuses a result whose verification failed unless --force.")
    p.add_argument("run_dir", help="a run folder (or its result.json)")
    p.add_argument("--format", required=True, choices=FORMATS, help="the target")
    p.add_argument("--out", metavar="DIR", help="output folder (default RUN_DIR/export)")
    p.add_argument("--base-number", type=int, default=1, metavar="N",
                   help="KUKA BASE_DATA[N] (1-32) / FANUC UFRAME[N] (1-9) of the first base frame "
                        "(default 1)")
    p.add_argument("--tool-number", type=int, default=1, metavar="N",
                   help="KUKA TOOL_DATA[N] (1-16) / FANUC UTOOL[N] (1-10) of the tool (default 1)")
    p.add_argument("--fanuc-pr", type=int, default=81, metavar="N",
                   help="first FANUC position register PR[N] (1-100) the program may overwrite "
                        "(default 81)")
    p.add_argument("--base-link", default=None, metavar="NAME",
                   help="ROS parent of the base frame (default: the link that is the controller's "
                        "base frame: 'base' for a UR (ur_description), else 'base_link')")
    p.add_argument("--flange-link", default="tool0", metavar="NAME",
                   help="ROS parent of the reflector frame (default tool0)")
    p.add_argument("--force", action="store_true", help="export even if the verification failed")
    p.set_defaults(func=_export)


def _export(args: argparse.Namespace) -> int:
    from robcal.procedure.outputs.exports import ExportOptions, export, load_result, verification_state

    # ranges and ROS names are checked by render() (procedure/outputs/exports.py: check_options)
    opts = ExportOptions(base_number=args.base_number, tool_number=args.tool_number,
                         fanuc_pr=args.fanuc_pr, base_link=args.base_link, flange_link=args.flange_link)
    ok, text = verification_state(load_result(args.run_dir)[0])
    if ok is None:
        print(f"robcal: warning: {text}", file=sys.stderr)
    for path in export(args.run_dir, args.format, args.out, options=opts, force=args.force):
        print(path)
    return 0
