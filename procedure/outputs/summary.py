"""The text summaries of a calibration's results, side by side: the run's few terminal lines
(:func:`summary_lines`, from ``result.json``: ``robcal run`` / ``dry-run`` / ``report``) and the
full readable reports of ``robcal solve`` (:func:`pairs_summary` for point pairs,
:func:`calibration_summary` for a whole run's measurements). They share the number formatting
and the transform, residual and uncertainty blocks.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from robcal.geometry import Pose, log_so3
from robcal.solver.uncertainty import uncertainty_from_covariance


def summary_lines(res: dict[str, Any]) -> list[str]:
    """A few lines for the terminal: the result, its uncertainty and the verification verdict."""
    k = res.get("tracker_from_base_kuka", {})
    u = res.get("uncertainty", {})
    lines = [
        "tracker_from_base (base → tracker): X {x_mm:.3f} Y {y_mm:.3f} Z {z_mm:.3f} mm, "
        "A {a_deg:.4f} B {b_deg:.4f} C {c_deg:.4f} deg".format(**k) if k else "",
        f"TCP (flange frame): {', '.join(f'{c:.3f}' for c in res.get('tcp_mm', []))} mm",
    ]
    if u.get("translation_expanded_mm"):
        lines.append(f"expanded uncertainty (k={u.get('k', 2.0):.2f}): base "
                     + "/".join(f"{v:.3f}" for v in u["translation_expanded_mm"]) + " mm, rotation "
                     + "/".join(f"{v:.1f}" for v in u["rotation_expanded_arcsec"]) + " arcsec, TCP "
                     + "/".join(f"{v:.3f}" for v in u.get("tcp_expanded_mm", [])) + " mm")
    sc = res.get("uncertainty_self_check")
    if sc:
        lines.append("uncertainty self-check: " + sc["verdict"])
    v = res.get("verification") or {}
    if v.get("n_points"):
        lines.append(f"verification on {v['n_points']} points: RMSE {v['rmse_mm']:.4f} mm, max "
                     f"{v['max_error_mm']:.4f} mm: {'PASSED' if v.get('passed') else 'FAILED'}")
    kin = res.get("kinematics")
    if kin:
        if kin.get("design"):
            lines.append("kinematics design: " + kin["design"]["summary"])
        lines.append(kin["summary"])
        k, u = kin.get("tracker_from_base_kuka"), kin.get("uncertainty")
        if k and u:
            lines.append(
                "with the identified kinematics (its own base frame): tracker_from_base X {x_mm:.3f} Y "
                "{y_mm:.3f} Z {z_mm:.3f} mm, A {a_deg:.4f} B {b_deg:.4f} C {c_deg:.4f} deg".format(**k)
                + "; TCP " + ", ".join(f"{c:.3f}" for c in kin["tcp_mm"]) + " mm")
            lines += kinematics_region_lines(kin)
    return [line for line in lines if line]


#: which of the identification's two regions a user reads (docs/solver.md, "Two frames")
FRAME_READERS = {
    "uncertainty": ("model frame", "for a controller given the identified model or robcal's compensation"),
    "uncertainty_nominal_frame": ("nominal frame", "a controller on its nominal model must read this one: "
                                                   "its base is the nominal first joint's"),
}


def kinematics_region_lines(kin: dict[str, Any]) -> list[str]:
    """The identification's expanded uncertainty (95 %) in both frames, each saying who reads it."""
    out = []
    for key, (frame, who) in FRAME_READERS.items():
        u = kin.get(key)
        if not u:
            continue
        d2 = u.get("region_d2_95")
        line = (f"  95 % region, {frame} ({who}): k={u['k']:.2f}, base "
                + "/".join(f"{v:.3f}" for v in u["translation_expanded_mm"]) + " mm, rotation "
                + "/".join(f"{v:.1f}" for v in u["rotation_expanded_arcsec"]) + " arcsec, TCP "
                + "/".join(f"{v:.3f}" for v in u["tcp_expanded_mm"]) + " mm"
                + ("" if d2 is None else f" (d² ≤ {d2:.1f})"))
        if u.get("coverage_claimed") is False:
            line += "; NO coverage probability claimed (fewer than 3 effective dof)"
        out.append(line)
    sc = (kin.get("self_check") or {}).get("identification") or {}
    if sc.get("summary"):
        out.append("  identification self-check (its residuals): " + sc["summary"])
    return out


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
    pose = Pose.from_matrix(m)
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
