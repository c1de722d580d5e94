"""``robcal solve``: fit the base pose from a CSV of point pairs, or run a whole calibration.

    robcal solve --pairs FILE.csv          robot_x,robot_y,robot_z,tracker_x,tracker_y,tracker_z
    robcal solve --measurements FILE.csv   phase,robot_x..z,robot_qw..qz,tracker_x..z

Formats and output keys: docs/formats.md. The files are read by :mod:`robcal.procedure.outputs.formats`
(bad input raises InputFileError naming the file, the line and the column, which the CLI prints
as one line), fitted by :func:`robcal.solver.pairs.fit_pairs` or
:func:`robcal.solver.calibrate.calibrate`, and described by :mod:`robcal.procedure.outputs.summary`.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any, TextIO

from robcal.errors import InputFileError, RobcalError, SolverError


def register(sub: Any, mock_sub: Any) -> None:
    p = sub.add_parser(
        "solve",
        help="fit tracker_from_base from point pairs, or run a whole calibration from measurements",
        description="Fit the robot base pose in the tracker frame (tracker_from_base) and, from a "
        "whole run, the optical TCP, with uncertainty. Units mm; formats in docs/formats.md.",
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--pairs",
        metavar="FILE.csv",
        help="robot/tracker point pairs: robot_x,robot_y,robot_z,tracker_x,tracker_y,tracker_z",
    )
    src.add_argument(
        "--measurements", metavar="FILE.csv", help="a whole run: phase,robot_x..z,robot_qw..qz,tracker_x..z"
    )
    p.add_argument(
        "--method",
        choices=("optimal", "cayley", "kabsch"),
        default="optimal",
        help="rigid-fit method (default optimal: maximum likelihood under the noise model)",
    )
    noise = p.add_argument_group("noise model (default: unknown isotropic, estimated from the residuals)")
    noise.add_argument("--sigma-mm", type=float, metavar="S", help="isotropic σ per axis, mm")
    noise.add_argument("--range-sigma-mm", type=float, metavar="R", help="tracker range σ, mm")
    noise.add_argument("--angle-sigma-urad", type=float, metavar="A", help="tracker angle σ, µrad")
    p.add_argument(
        "--reject-outliers",
        action="store_true",
        help="leave flagged gross errors out of the fit (they are always listed)",
    )
    p.add_argument(
        "--tolerance-mm",
        type=float,
        metavar="T",
        help="verification tolerance: pass when every verify point's 3D error ≤ T (mm)",
    )
    p.add_argument(
        "--monte-carlo",
        type=int,
        default=0,
        metavar="N",
        help="also estimate the uncertainty from N Monte Carlo draws (GUM S1)",
    )
    p.add_argument(
        "--cross-check",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="--pairs: also fit with the paper's Cayley method (with --method cayley: the optimal one) and "
        "compare; default on, except with --method kabsch (asked for a plain closed form)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed for --monte-carlo (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    p.set_defaults(func=run)


def noise_from_args(args: argparse.Namespace) -> Any:
    from robcal.solver import TrackerNoise

    sig, rng, ang = args.sigma_mm, args.range_sigma_mm, args.angle_sigma_urad
    for name, v in (("--sigma-mm", sig), ("--range-sigma-mm", rng), ("--angle-sigma-urad", ang)):
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise RobcalError(f"{name}: expected a non-negative number, got {v}")
    if sig is None and rng is None and ang is None:
        return None
    if (rng is None) != (ang is None):
        raise RobcalError("--range-sigma-mm and --angle-sigma-urad go together (give both)")
    try:
        return TrackerNoise(
            range_mm=rng or 0.0,
            angle_rad=(ang or 0.0) * 1e-6,
            isotropic_mm=sig or 0.0,
        )
    except SolverError as exc:
        raise RobcalError(f"noise model: {exc}") from None


def run(args: argparse.Namespace) -> int:
    if args.monte_carlo < 0:
        raise RobcalError(f"--monte-carlo: expected a non-negative count, got {args.monte_carlo}")
    noise = noise_from_args(args)
    if args.pairs is not None:
        return _run_pairs(args, noise, sys.stdout)
    return _run_measurements(args, noise, sys.stdout)


def _fail(path: str, exc: SolverError) -> InputFileError:
    return InputFileError(f"{path}: {exc}")


def _run_pairs(args: argparse.Namespace, noise: Any, out: TextIO) -> int:
    from robcal.procedure.outputs.formats import dumps_json, read_pairs
    from robcal.procedure.outputs.summary import pairs_summary
    from robcal.solver.pairs import fit_pairs

    robot, tracker, lines = read_pairs(args.pairs)
    try:
        res = fit_pairs(robot, tracker, method=args.method, noise=noise,
                        reject_outliers=args.reject_outliers,
                        cross_check_fit=getattr(args, "cross_check", None),
                        monte_carlo=args.monte_carlo, seed=args.seed)
    except SolverError as exc:
        raise _fail(args.pairs, exc) from None
    if args.json:
        d = {**res.fit.as_dict(), "input": {"file": args.pairs, "lines": list(lines)},
             "outlier_lines": [lines[i] for i in res.fit.outliers], **res.checks_dict()}
        out.write(dumps_json(d) + "\n")
        return 0
    out.write(pairs_summary(args.pairs, lines, res.fit, res.other, res.check, noise, res.monte_carlo))
    return 0


def _run_measurements(args: argparse.Namespace, noise: Any, out: TextIO) -> int:
    from robcal.procedure.outputs.formats import dumps_json, read_measurements
    from robcal.procedure.outputs.summary import calibration_summary
    from robcal.solver.calibrate import Measurements, calibrate

    m = read_measurements(args.measurements)
    try:
        meas = Measurements.from_arrays(m.phases, m.flange_mm, m.quat_wxyz, m.tracker_mm)
        cal = calibrate(meas, noise=noise, method=args.method, reject_outliers=args.reject_outliers,
                        tolerance_mm=args.tolerance_mm, monte_carlo=args.monte_carlo, seed=args.seed)
    except SolverError as exc:
        raise _fail(args.measurements, exc) from None
    if args.json:
        d = {**cal.as_dict(), "input": {"file": args.measurements, "lines": list(m.lines)},
             "outlier_lines": [m.lines[i] for i in cal.outliers],
             "noise": None if noise is None else noise.as_dict()}
        out.write(dumps_json(d) + "\n")
        return 0
    out.write(calibration_summary(args.measurements, m.lines, m.phases, cal, noise))
    return 0
