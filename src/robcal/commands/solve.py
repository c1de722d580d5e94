"""``robcal solve``: fit the base pose from a CSV of point pairs, or run a whole calibration.

    robcal solve --pairs FILE.csv          robot_x,robot_y,robot_z,tracker_x,tracker_y,tracker_z
    robcal solve --measurements FILE.csv   phase,robot_x..z,robot_qw..qz,tracker_x..z

Formats and output keys: docs/formats.md. Bad input raises InputFileError naming the file, the
line and the column, which the CLI prints as one line.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from robcal.errors import InputFileError, RobcalError, SolverError

PAIR_COLUMNS = ("robot_x", "robot_y", "robot_z", "tracker_x", "tracker_y", "tracker_z")
MEASUREMENT_COLUMNS = (
    "phase",
    "robot_x",
    "robot_y",
    "robot_z",
    "robot_qw",
    "robot_qx",
    "robot_qy",
    "robot_qz",
    "tracker_x",
    "tracker_y",
    "tracker_z",
)
PHASES = ("home", "x", "y", "z", "tcp", "sample", "verify")
QUAT_TOL = 1e-5


# ---- CSV reading -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    path: str
    columns: tuple[str, ...]
    lines: tuple[int, ...]  # file line number of each data row (1-based)
    numbers: np.ndarray  # (n, k) float, in the order of ``columns`` minus text columns
    text: tuple[tuple[str, ...], ...]  # text columns per row


def read_table(path: str, numeric: Sequence[str], textual: Sequence[str] = ()) -> Table:
    """Read a CSV with a header; '#' lines and blank lines are skipped; extra columns are ignored."""
    p = Path(path)
    try:
        raw = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: cannot read: {exc}") from None
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(raw.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        rows.append((lineno, next(csv.reader([line]))))
    if not rows:
        raise InputFileError(f"{path}: empty file (expected a header line)")
    header_line, header = rows[0]
    header = [h.strip().lower() for h in header]
    col_index: dict[str, int] = {}
    for i, h in enumerate(header):
        if h in col_index:
            raise InputFileError(f"{path}:{header_line}: column {h!r} appears twice in the header")
        col_index[h] = i
    missing = [c for c in (*textual, *numeric) if c not in col_index]
    if missing:
        raise InputFileError(
            f"{path}:{header_line}: missing column(s) {', '.join(missing)}; the header must contain "
            f"{','.join((*textual, *numeric))}"
        )
    numbers = np.zeros((len(rows) - 1, len(numeric)))
    text: list[tuple[str, ...]] = []
    lines: list[int] = []
    for r, (lineno, fields) in enumerate(rows[1:]):
        if len(fields) < len(header):
            raise InputFileError(
                f"{path}:{lineno}: {len(fields)} field(s), the header has {len(header)} "
                f"(missing column {len(fields) + 1}, {header[len(fields)]!r})"
            )
        for k, name in enumerate(numeric):
            j = col_index[name]
            s = fields[j].strip()
            try:
                v = float(s)
            except ValueError:
                raise InputFileError(
                    f"{path}:{lineno}: column {j + 1} ({name}): {s!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise InputFileError(
                    f"{path}:{lineno}: column {j + 1} ({name}): {s!r} is not a finite number"
                )
            numbers[r, k] = v
        text.append(tuple(fields[col_index[name]].strip() for name in textual))
        lines.append(lineno)
    return Table(path, tuple(header), tuple(lines), numbers, tuple(text))


def read_pairs(path: str) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """(robot (n,3) mm in {B}, tracker (n,3) mm in {L}, file line of each row)."""
    t = read_table(path, PAIR_COLUMNS)
    if t.numbers.shape[0] < 3:
        raise InputFileError(f"{path}: {t.numbers.shape[0]} point pair(s); a rigid fit needs at least 3")
    return t.numbers[:, :3], t.numbers[:, 3:6], t.lines


@dataclass(frozen=True)
class MeasurementFile:
    phases: tuple[str, ...]
    flange_mm: np.ndarray  # (n, 3) flange origin in {B}
    quat_wxyz: np.ndarray  # (n, 4) flange orientation in {B}, normalised
    tracker_mm: np.ndarray  # (n, 3)
    lines: tuple[int, ...]


def read_measurements(path: str) -> MeasurementFile:
    numeric = MEASUREMENT_COLUMNS[1:]
    t = read_table(path, numeric, textual=("phase",))
    phase_col = t.columns.index("phase") + 1
    phases: list[str] = []
    for (ph,), line in zip(t.text, t.lines, strict=True):
        p = ph.lower()
        if p not in PHASES:
            raise InputFileError(
                f"{path}:{line}: column {phase_col} (phase): unknown phase {ph!r}; expected one of "
                f"{', '.join(PHASES)}"
            )
        phases.append(p)
    q = t.numbers[:, 3:7]
    qn = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(qn - 1.0) > QUAT_TOL)
    if bad.size:
        i = int(bad[0])
        col = t.columns.index("robot_qw") + 1
        raise InputFileError(
            f"{path}:{t.lines[i]}: columns {col}-{col + 3} (robot_qw..robot_qz): the quaternion has "
            f"norm {qn[i]:.9g}, expected a unit quaternion (|q| = 1 within {QUAT_TOL:g})"
        )
    if t.numbers.shape[0] == 0:
        raise InputFileError(f"{path}: no data rows")
    return MeasurementFile(tuple(phases), t.numbers[:, 0:3], q / qn[:, None], t.numbers[:, 7:10], t.lines)


# ---- options -----------------------------------------------------------------------------------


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


def _dumps(obj: Any) -> str:
    def clean(o: Any) -> Any:
        if isinstance(o, float) and not math.isfinite(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items()}
        if isinstance(o, list | tuple):
            return [clean(v) for v in o]
        if isinstance(o, np.generic):
            return clean(o.item())
        if isinstance(o, np.ndarray):
            return clean(o.tolist())
        return o

    return json.dumps(clean(obj), indent=2)


# ---- --pairs -------------------------------------------------------------------------------------


def _run_pairs(args: argparse.Namespace, noise: Any, out: TextIO) -> int:
    from robcal.solver import fit_rigid
    from robcal.solver.montecarlo import monte_carlo_rigid
    from robcal.solver.verify import cross_check, failed_cross_check

    robot, tracker, lines = read_pairs(args.pairs)
    try:
        fit = fit_rigid(robot, tracker, method=args.method, noise=noise, reject_outliers=args.reject_outliers)
    except SolverError as exc:
        raise _fail(args.pairs, exc) from None
    paper_name = "cayley" if args.method != "cayley" else "optimal"
    want_check = args.method != "kabsch" if getattr(args, "cross_check", None) is None else args.cross_check
    other = check = None
    if want_check:
        try:
            other = fit_rigid(
                robot, tracker, method=paper_name, noise=noise, reject_outliers=args.reject_outliers
            )
            check = cross_check(fit, other)
        except SolverError as exc:
            other = None
            check = failed_cross_check(fit.method, paper_name, str(exc))
    mc = None
    if args.monte_carlo:
        mc = monte_carlo_rigid(fit, robot, tracker, draws=args.monte_carlo, seed=args.seed)
    if args.json:
        d = fit.as_dict()
        d["input"] = {"file": args.pairs, "lines": list(lines)}
        d["outlier_lines"] = [lines[i] for i in fit.outliers]
        d["noise"] = None if noise is None else noise.as_dict()
        d["cross_check"] = None if check is None else check.as_dict()
        if check is not None:
            d["cross_check"]["other_rmse_mm"] = None if other is None else other.rmse_mm
        d["monte_carlo"] = None if mc is None else mc.as_dict()
        out.write(_dumps(d) + "\n")
        return 0
    out.write(pairs_summary(args.pairs, lines, fit, other, check, noise, mc))
    return 0


def _run_measurements(args: argparse.Namespace, noise: Any, out: TextIO) -> int:
    from robcal.solver.calibrate import Measurements, calibrate

    m = read_measurements(args.measurements)
    try:
        meas = Measurements.from_arrays(m.phases, m.flange_mm, m.quat_wxyz, m.tracker_mm)
        cal = calibrate(
            meas,
            noise=noise,
            method=args.method,
            reject_outliers=args.reject_outliers,
            tolerance_mm=args.tolerance_mm,
            monte_carlo=args.monte_carlo,
            seed=args.seed,
        )
    except SolverError as exc:
        raise _fail(args.measurements, exc) from None
    if args.json:
        d = cal.as_dict()
        d["input"] = {"file": args.measurements, "lines": list(m.lines)}
        d["outlier_lines"] = [m.lines[i] for i in cal.outliers]
        d["noise"] = None if noise is None else noise.as_dict()
        out.write(_dumps(d) + "\n")
        return 0
    out.write(calibration_summary(args.measurements, m.lines, m.phases, cal, noise))
    return 0


# ---- the readable summary ----------------------------------------------------------------------


def _f(v: float, nd: int = 4) -> str:
    return f"{v:.{nd}f}" if math.isfinite(v) else "n/a"


def _vec(v: Any, nd: int = 4, width: int = 10) -> str:
    return " ".join(f"{float(x):{width}.{nd}f}" for x in v)


def _noise_text(noise: Any) -> str:
    if noise is None:
        return "unknown (isotropic, σ estimated from the residuals)"
    parts = []
    if noise.range_mm or noise.angle_rad:
        parts.append(f"range σ {noise.range_mm:g} mm, angle σ {noise.angle_rad * 1e6:g} µrad")
    if noise.isotropic_mm:
        parts.append(f"isotropic σ {noise.isotropic_mm:g} mm")
    return " + ".join(parts)


def _transform_blocks(tracker_from_base: np.ndarray, base_from_tracker: np.ndarray) -> list[str]:
    """Both directions of the result, each saying which way it maps."""
    return [
        *_pose_block("tracker_from_base  (maps robot-base coordinates into the tracker frame: "
                     "p_tracker = R p_base + t)", tracker_from_base),
        "",
        *_pose_block("base_from_tracker  (the inverse: maps tracker coordinates into the robot base "
                     "frame)", base_from_tracker),
    ]


def _pose_block(title: str, m: np.ndarray) -> list[str]:
    from robcal.geometry import Pose

    pose = Pose.from_matrix(m)
    rv = pose.inverse().rotation  # only for shape; angle/axis below from pose itself
    del rv
    from robcal.geometry import log_so3

    w = log_so3(pose.rotation)
    ang = float(np.linalg.norm(w))
    axis = w / ang if ang > 0 else np.array([0.0, 0.0, 1.0])
    _, _, _, a, b, c = pose.to_kuka()
    lines = [title]
    for i in range(3):
        lines.append(f"    [{_vec(m[i, :3], 9, 13)} | {m[i, 3]:12.4f} ]")
    lines.append(
        f"    rotation {np.degrees(ang):.5f}° about axis ({axis[0]:.5f}, {axis[1]:.5f}, {axis[2]:.5f}); "
        f"as KUKA A,B,C: {a:.5f}, {b:.5f}, {c:.5f} deg"
    )
    return lines


def _variance_line(fit: Any) -> str:
    """The χ² verdict with a noise model, else the a-posteriori σ0 the covariance is scaled by."""
    if fit.chi2 is not None:
        c = fit.chi2
        return (f"  χ² test of the noise model: variance factor {c.variance_factor:.3f} "
                f"(accept {c.lower:.2f}..{c.upper:.2f}, dof {c.dof}, p = {c.p_value:.3g}): "
                f"{'PASS' if c.passed else 'FAIL: the noise model does not explain the residuals'}")
    return (f"  a-posteriori σ0 per axis {_f(fit.sigma0_mm)} mm (variance factor "
            f"{fit.variance_factor:.4g} mm², dof {fit.dof}); the covariance is scaled by it")


def _uncertainty_lines(u: Any, what_t: str) -> list[str]:
    lines = [
        f"  rotation about tracker x, y, z  : {_vec(u.rotation_expanded_arcsec, 2, 8)}  arcsec"
        f"   ({_vec(u.rotation_expanded_mdeg, 3, 8)} mdeg)",
        f"  {what_t:<32}: {_vec(u.translation_expanded_mm, 4, 8)}  mm",
    ]
    if u.tcp_expanded_mm is not None:
        lines.append(f"  {'TCP in flange frame x, y, z':<32}: {_vec(u.tcp_expanded_mm, 4, 8)}  mm")
    return lines


def _point_table(
    lines_no: Sequence[int],
    resid: np.ndarray,
    stat: np.ndarray,
    thr: float,
    flagged: Sequence[int],
    used: np.ndarray,
) -> list[str]:
    out = ["  row  line     ex mm     ey mm     ez mm    |e| mm   test T  note"]
    fl = set(flagged)
    for i, (ln, r) in enumerate(zip(lines_no, resid, strict=True)):
        note = ""
        if i in fl:
            note = "flagged" + ("" if used[i] else ", rejected")
        out.append(
            f"  {i + 1:3d}  {ln:4d}  {_vec(r, 4, 8)}  {np.linalg.norm(r):8.4f}  {stat[i]:7.1f}  {note}"
        )
    out.append(f"  (test T: normalized residual, χ²(3)-like; flagged when T > {thr:.1f})")
    return out


def pairs_summary(
    path: str, lines_no: Sequence[int], fit: Any, other: Any, check: Any, noise: Any, mc: Any
) -> str:
    from robcal.solver.uncertainty import uncertainty_from_covariance

    method_text = {
        "optimal": "optimal (maximum likelihood, weighted by the noise model)",
        "kabsch": "kabsch (closed-form SVD, unweighted)",
        "cayley": "cayley (the paper's centroid + Rodrigues/Cayley least squares)",
    }[fit.method]
    o: list[str] = []
    o.append(f"robcal solve: {fit.n_points} point pairs from {path}")
    o.append(f"  method      : {method_text}")
    o.append(f"  noise model : {_noise_text(noise)}")
    o.append(
        "  units       : mm; robot = TCP in the robot base frame, "
        "tracker = the same point in the tracker frame"
    )
    o.append("")
    o += _transform_blocks(fit.tracker_from_base, fit.base_from_tracker)
    o.append("")
    o.append(
        f"Residuals (tracker − transformed robot point, tracker frame), "
        f"over {int(fit.used.sum())} fitted points:"
    )
    o.append(
        f"  3D RMSE {_f(fit.rmse_mm)} mm   per axis x {_f(fit.rmse_axis_mm[0])}  y {_f(fit.rmse_axis_mm[1])}"
        f"  z {_f(fit.rmse_axis_mm[2])} mm   max {_f(fit.max_error_mm)} mm"
    )
    o.append(_variance_line(fit))
    o.append("")
    u = uncertainty_from_covariance(fit.covariance, k=2.0)
    o.append("Expanded uncertainty (k = 2, ≈95 %), from the linearised covariance:")
    o += _uncertainty_lines(u, "base origin in tracker x, y, z")
    if mc is not None:
        o.append(
            f"  Monte Carlo ({mc.draws} draws, seed {mc.seed}): σ_MC / σ_linear = "
            f"{_vec(mc.std_ratio, 3, 6)}  -> {'agrees' if mc.agrees else 'DISAGREES'}"
        )
    o.append("")
    if fit.outliers:
        rows = ", ".join(f"row {i + 1} (line {lines_no[i]})" for i in fit.outliers)
        action = (
            "left out of the fit"
            if not fit.used.all()
            else "kept in the fit; use --reject-outliers to leave them out"
        )
        o.append(
            f"Gross-error test: {len(fit.outliers)} point(s) inconsistent with the rest: {rows}; {action}."
        )
    else:
        o.append("Gross-error test: no point is inconsistent with the rest.")
    o.append("")
    if check is None:
        o.append("Cross-check: not run (--method kabsch; --cross-check runs it)")
    elif check.error is not None:
        o.append(f"Cross-check with {check.other}: failed: {check.error}")
    else:
        o.append(
            f"Cross-check with {check.other}"
            f"{' (the paper' + chr(39) + 's method)' if check.other == 'cayley' else ''}: "
            f"3D RMSE {_f(other.rmse_mm)} mm; "
            f"differs by {np.degrees(check.angle_difference_rad) * 3600:.2f} arcsec "
            f"and ({_vec(check.translation_difference_mm, 4, 8)}) mm in t"
        )
        o.append(
            f"  {'consistent with' if check.consistent else 'NOT explained by'} the noise "
            f"(statistic {check.statistic:.2f}, 99 % limit {check.threshold:.2f})"
        )
    o.append("")
    o.append("Per point:")
    o += _point_table(
        lines_no,
        fit.residuals_mm,
        fit.outlier_test.statistic,
        fit.outlier_test.threshold,
        fit.outliers,
        fit.used,
    )
    return "\n".join(o) + "\n"


def _ver_line(name: str, v: Any) -> str:
    if v is None:
        return f"  {name:<28}: n/a"
    verdict = (
        ""
        if v.passed is None
        else (
            f"   {'PASS' if v.passed else 'FAIL'} "
            f"({v.n_within_tolerance}/{v.n_points} within {v.tolerance_mm:g} mm)"
        )
    )
    return (
        f"  {name:<28}: 3D RMSE {_f(v.rmse_mm)}  per axis {_vec(v.rmse_axis_mm, 4, 7)}  "
        f"max {_f(v.max_error_mm)} mm{verdict}"
    )


def calibration_summary(
    path: str, lines_no: Sequence[int], phases: Sequence[str], cal: Any, noise: Any
) -> str:
    o: list[str] = []
    counts = ", ".join(f"{k} {v}" for k, v in cal.counts.items())
    o.append(f"robcal solve: {sum(cal.counts.values())} measurements from {path} ({counts})")
    headline = (
        "joint adjustment of base pose and TCP"
        if cal.joint is not None
        else f"sequential pipeline, {cal.method} rigid fit"
    )
    o.append(f"  headline    : {headline}")
    o.append(f"  noise model : {_noise_text(noise)}")
    o.append("  units       : mm, degrees / arcsec as marked; flange poses as the controller reports them")
    o.append("")
    ini = cal.initial
    o.append("Step 1, initial rotation R0 from the X/Y/Z moves:")
    o.append(
        f"  axis angles X-Y, Y-Z, Z-X {_vec(ini.axis_angles_deg, 4, 8)} deg; |R0ᵀR0 − I| max "
        f"{ini.orthogonality_error:.2e}; "
        f"orthonormalised (polar) by {_vec(ini.column_corrections_deg, 4, 7)} deg"
    )
    if ini.length_errors_mm is not None:
        o.append(
            f"  move length, tracker − robot: {_vec(ini.length_errors_mm, 4, 7)} mm; "
            f"orientation change during the"
            f" moves {cal.diagnostics['axis_moves_max_orientation_change_deg']:.3f} deg"
        )
    t0 = cal.tcp_initial
    o.append(
        f"Step 2, TCP by the distance principle (R0, {t0.n_poses} poses): ({_vec(t0.tcp_mm, 4, 9)}) mm, "
        f"condition number {t0.condition_number:.2f}"
    )
    o.append("")
    o += _transform_blocks(cal.tracker_from_base, cal.base_from_tracker)
    o.append("")
    o.append(f"TCP (reflector centre in the flange frame): ({_vec(cal.tcp_mm, 4, 9)}) mm")
    o.append("")
    fit = cal.joint if cal.joint is not None else cal.sequential.fit
    o.append(f"Residuals of the fit over {int(fit.used.sum())} points (verify points excluded):")
    o.append(
        f"  3D RMSE {_f(fit.rmse_mm)} mm   per axis {_vec(fit.rmse_axis_mm, 4, 7)} mm   "
        f"max {_f(fit.max_error_mm)} mm"
    )
    o.append(_variance_line(fit))
    if cal.outliers:
        rows = ", ".join(f"line {lines_no[i]} ({phases[i]})" for i in cal.outliers)
        action = (
            "left out of the fit"
            if cal.joint is not None and not cal.joint.used.all()
            else "kept in the fit; use --reject-outliers to leave them out"
        )
        o.append(
            f"  gross-error test: {len(cal.outliers)} point(s) inconsistent with the rest: {rows}; {action}"
        )
    else:
        o.append("  gross-error test: no point is inconsistent with the rest")
    o.append("")
    o.append("Expanded uncertainty (k = 2, ≈95 %), linearised:")
    o += _uncertainty_lines(cal.uncertainty, "base origin in tracker x, y, z")
    mc = cal.monte_carlo
    if mc is not None:
        o.append(
            f"  Monte Carlo ({mc.draws} draws, seed {mc.seed}): σ_MC / σ_linear = {_vec(mc.std_ratio, 3, 6)}"
            f"  -> {'agrees' if mc.agrees else 'DISAGREES'}"
        )
    o.append("")
    o.append("Verification on the verify points (never used in a fit):")
    o.append(_ver_line("this calibration", cal.verification))
    o.append(_ver_line("paper's method (Cayley)", cal.paper_verification))
    o.append(_ver_line("initial R0 + initial TCP", cal.initial_verification))
    o.append("")
    ck = cal.cross_check
    if ck.error:
        o.append(f"Cross-check with the paper's method: it failed: {ck.error}")
    else:
        o.append(
            f"Cross-check with the paper's method: "
            f"differs by {np.degrees(ck.angle_difference_rad) * 3600:.2f} "
            f"arcsec, ({_vec(ck.translation_difference_mm, 4, 8)}) mm in t, "
            f"({_vec(cal.tcp_difference_paper_mm, 4, 8)}) mm in the TCP"
        )
        o.append(
            f"  {'consistent with' if ck.consistent else 'NOT explained by'} the noise "
            f"(statistic {ck.statistic:.2f}, 99 % limit {ck.threshold:.2f})"
        )
    return "\n".join(o) + "\n"
