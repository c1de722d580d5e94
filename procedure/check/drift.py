"""Has the robot's base (or TCP) moved since the calibration, by how much, and is it significant?

The check measures the calibration's own verification poses again. At the same commanded poses
the arm's kinematic errors repeat, so comparing the check's tracker points with the
calibration's *measured* points at those poses (``RUN_DIR/measurements.csv``) cancels them:
what remains is tracker noise and robot repeatability of both epochs, and any real change.
(Comparing with the calibration's *prediction* instead would show the uncalibrated arm's
kinematic residuals, ~0.1 mm here, as "drift"; that is the fallback when the reference
measurements are missing, with the calibration's covariance added and said so.)

Model, in the frame both epochs are expressed in (the tracker frame for a fixed tracker, the
cell frame when the tracker was located from monuments):

    y1_i = c + δt + exp([δθ]×) (y0_i − c) + R_i δp

y0_i: the reference point (corrected by the tiny difference between the two settled flange
poses), y1_i: the check's point, c: the reference points' centroid (the working area), R_i the
flange orientation in that frame, δp the TCP change (flange frame; fitted only when the check's
orientations make it observable). The change is small, so one weighted linear least-squares
step at zero is exact to second order (1 mrad of rotation × 1 m: 0.5 µm). Weights: the noise
model's covariance of both epochs' points (tracker noise + repeatability, docs/solver.md); the
covariance is scaled by the variance factor when the χ² test says the residuals are larger
than the model (a non-rigid change, a warm arm), never shrunk.

The test: χ² = dᵀ C⁻¹ d over d = (δθ, δt[, δp]) with C the fit's covariance plus the
reference's (the calibration's, for the prediction fallback; both monument fits, for a located
tracker), against χ²(dof) at α = 1 % (:data:`ALPHA`). Verdicts:

- ``not moved``: the test does not reject (tracker noise is not drift);
- ``moved, significant``: it rejects, and the largest displacement over the checked points is
  within the tolerance;
- ``moved beyond the tolerance: recalibrate``: it rejects and that displacement exceeds
  ``[solver].tolerance_mm``.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.stats import chi2

from robcal.errors import InputFileError
from robcal.geometry import Pose, skew
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver import TrackerNoise

ALPHA = 0.01
ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0
#: TCP change is reported when its standard uncertainty (worst axis) is below this fraction of
#: the tolerance; otherwise the check's orientations do not determine it.
TCP_OBSERVABLE_FRACTION = 0.25


@dataclass(frozen=True)
class Reference:
    """The calibration's measured points at the check's poses, and where they came from."""

    labels: list[str]
    flange: list[Pose]              # base_from_flange at calibration time
    points_mm: np.ndarray           # (n, 3) tracker frame at calibration time
    source: str


def reference_from_run(calibration: dict[str, Any]) -> Reference | None:
    """The verification (and home) measurements of the calibration run, from the
    ``measurements.csv`` beside its ``result.json``, labelled by ``point_labels``."""
    path = Path(calibration["_path"]).parent / "measurements.csv"
    labels = calibration.get("point_labels")
    if not path.exists() or not isinstance(labels, list):
        return None
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    if len(rows) != len(labels):
        raise InputFileError(f"{path}: {len(rows)} rows but the result names {len(labels)} points; "
                             "not the measurements of this calibration")
    keep_l, keep_f, keep_y = [], [], []
    for line_no, (label, row) in enumerate(zip(labels, rows, strict=True), start=2):
        if row.get("phase") not in ("verify", "home"):
            continue
        try:
            t = [float(row[f"robot_{k}"]) for k in "xyz"]
            q = [float(row[f"robot_q{k}"]) for k in "wxyz"]
            y = [float(row[f"tracker_{k}"]) for k in "xyz"]
        except (KeyError, ValueError) as exc:
            raise InputFileError(f"{path}: line {line_no}: expected numbers ({exc})") from exc
        keep_l.append(str(label))
        keep_f.append(Pose.from_quat(t, np.asarray(q) / np.linalg.norm(q)))
        keep_y.append(y)
    return Reference(keep_l, keep_f, np.array(keep_y, dtype=float).reshape(-1, 3),
                     f"the calibration's measurements ({path})")


@dataclass(frozen=True)
class Frame:
    """How to bring tracker points of one epoch into the comparison frame (``frame_from_tracker``)
    and the covariance (6×6: δθ rad, t mm; left perturbation, in the comparison frame) of that
    transform; identity and zero for a fixed tracker."""

    frame_from_tracker: Pose
    covariance: np.ndarray

    @staticmethod
    def fixed() -> Frame:
        return Frame(Pose.identity(), np.zeros((6, 6)))


def _pivot(cov6: np.ndarray, origin: np.ndarray, c: np.ndarray) -> np.ndarray:
    """A rigid error (δθ, δt about ``origin``: δy = δθ × (y − origin) + δt; for a pose's left
    perturbation the origin is its translation) expressed about the pivot ``c``:
    δt_c = δt + δθ × (c − origin)."""
    a = np.eye(6)
    a[3:, :3] = -skew(c - origin)
    return a @ cov6 @ a.T


def assess(points: list[MeasuredPoint], calibration: dict[str, Any], *, noise: TrackerNoise | None,
           tolerance_mm: float, reference: Reference | None = None,
           frame_then: Frame | None = None, frame_now: Frame | None = None,
           alpha: float = ALPHA) -> dict[str, Any]:
    """The change since the calibration, its uncertainty and the verdict (keys in docs/check.md)."""
    tfb = Pose.from_matrix(np.asarray(calibration["tracker_from_base"], dtype=float))
    tcp = np.asarray(calibration["tcp_mm"], dtype=float)
    then, now = frame_then or Frame.fixed(), frame_now or Frame.fixed()
    # the check's points by label (the last measurement of a label wins)
    check = {p.label: p for p in points if p.phase in ("verify", "home")}
    ref_cov = np.zeros((6, 6))
    ref_origin = np.zeros(3)
    if reference is not None:
        idx = [i for i, lab in enumerate(reference.labels) if lab in check]
        labels = [reference.labels[i] for i in idx]
        # y0 at the check's settled pose: add the (tiny) move the reported poses differ by
        y0 = np.array([reference.points_mm[i] + tfb.rotation @ (check[lab].base_from_flange.apply(tcp)
                                                                 - reference.flange[i].apply(tcp))
                       for i, lab in zip(idx, labels, strict=True)]).reshape(-1, 3)
        source = reference.source
        ref_is_measured = True
    else:
        labels = list(check)
        y0 = np.array([tfb.apply(check[lab].base_from_flange.apply(tcp)) for lab in labels]).reshape(-1, 3)
        cov9 = np.asarray(calibration.get("covariance") or np.zeros((9, 9)), dtype=float)
        ref_cov = cov9[:6, :6]
        ref_origin = tfb.translation_mm
        source = ("the calibration's prediction (no measurements.csv beside the result.json): the arm's "
                  "kinematic residuals add to the scatter, the calibration's covariance to the test")
        ref_is_measured = False
    n = len(labels)
    if n < 3:
        return {"assessed": False, "reason": f"only {n} of the check's points have a reference "
                "measurement (the check must measure the calibration's verification poses)"}
    y1_tr = np.array([check[lab].tracker_mm for lab in labels])
    # both epochs in the comparison frame
    y0f = then.frame_from_tracker.apply(y0)
    y1f = now.frame_from_tracker.apply(y1_tr)
    c = y0f.mean(axis=0)
    rot_f = [now.frame_from_tracker.rotation @ tfb.rotation @ check[lab].base_from_flange.rotation
             for lab in labels]
    # per-point covariance of y1 − y0 (both epochs' noise), in the comparison frame
    if noise is not None:
        s0 = noise.covariance(y0)
        s1 = noise.covariance(y1_tr)
        cov_pts = (np.einsum("ij,njk,lk->nil", then.frame_from_tracker.rotation, s0,
                             then.frame_from_tracker.rotation) if ref_is_measured else 0.0) + \
            np.einsum("ij,njk,lk->nil", now.frame_from_tracker.rotation, s1, now.frame_from_tracker.rotation)
    else:
        cov_pts = np.repeat(np.eye(3)[None], n, axis=0)
    w = np.linalg.inv(cov_pts)

    def solve(with_tcp: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cols = 9 if with_tcp else 6
        jac = np.zeros((n, 3, cols))
        jac[:, :, :3] = -np.array([skew(v) for v in (y0f - c)])
        jac[:, :, 3:6] = np.eye(3)
        if with_tcp:
            jac[:, :, 6:] = np.array(rot_f)
        nmat = np.einsum("nki,nkl,nlj->ij", jac, w, jac)
        rhs = np.einsum("nki,nkl,nl->i", jac, w, y1f - y0f)
        cov = np.linalg.inv(nmat)
        return cov @ rhs, cov, jac

    try:
        x, cov, jac = solve(True)
        var_p = np.diag(cov)[6:]
        tcp_observable = bool(np.all(var_p > 0) and
                              np.sqrt(np.max(var_p)) < TCP_OBSERVABLE_FRACTION * tolerance_mm)
    except np.linalg.LinAlgError:  # one flange orientation throughout: δp is δt
        tcp_observable = False
    if not tcp_observable:
        x, cov, jac = solve(False)
    p = x.size
    resid = (y1f - y0f) - np.einsum("nkj,j->nk", jac, x)
    cost = float(np.einsum("nk,nkl,nl->", resid, w, resid))
    dof = 3 * n - p
    vf = cost / dof if dof > 0 else 1.0
    if noise is None:
        scale, scale_note = vf, "no noise model: covariance from the residual scatter"
    elif dof > 0 and chi2.sf(cost, dof) < alpha:
        scale = vf
        scale_note = (f"residuals exceed the noise model (variance factor {vf:.3g}): covariance scaled "
                      "by it (a non-rigid change or an optimistic noise model)")
    else:
        scale, scale_note = 1.0, "noise-model covariance (χ² test of the residuals passed)"
    cov = cov * scale
    # the frames' own uncertainty (monument fits) and the reference's (prediction fallback)
    extra = (_pivot(then.covariance, then.frame_from_tracker.translation_mm, c)
             + _pivot(now.covariance, now.frame_from_tracker.translation_mm, c))
    if not ref_is_measured:
        r = then.frame_from_tracker.rotation
        blk = np.zeros((6, 6))
        blk[:3, :3] = r @ ref_cov[:3, :3] @ r.T
        blk[:3, 3:] = r @ ref_cov[:3, 3:] @ r.T
        blk[3:, :3] = r @ ref_cov[3:, :3] @ r.T
        blk[3:, 3:] = r @ ref_cov[3:, 3:] @ r.T
        extra = extra + _pivot(blk, then.frame_from_tracker.apply(ref_origin), c)
    cov[:6, :6] = cov[:6, :6] + extra
    stat = float(x @ np.linalg.solve(cov, x))
    limit = float(chi2.ppf(1 - alpha, p))
    significant = stat > limit
    d_theta, d_t = x[:3], x[3:6]
    d_p = x[6:] if tcp_observable else None
    # displacement of every checked point (working area), and of the base origin
    disp = np.cross(d_theta, y0f - c) + d_t
    if d_p is not None:
        disp = disp + np.einsum("nij,j->ni", np.array(rot_f), d_p)
    max_disp = float(np.linalg.norm(disp, axis=1).max())
    base_origin = then.frame_from_tracker.apply(tfb.translation_mm)
    d_base = np.cross(d_theta, base_origin - c) + d_t
    j_base = np.hstack([-skew(base_origin - c), np.eye(3)])
    cov_base = j_base @ cov[:6, :6] @ j_base.T
    if not significant:
        short = "not moved"
    elif max_disp > tolerance_mm:
        short = "moved beyond the tolerance: recalibrate"
    else:
        short = "moved, significant"
    k = 2.0
    test_text = (f"χ² = {stat:.2f} {'>' if significant else '≤'} {limit:.2f} = χ²({p} dof, "
                 f"{1 - alpha:.0%}) over δθ, δt{', δp' if d_p is not None else ''}")
    sentence = (f"{short}: shift {np.linalg.norm(d_t):.4f} mm at the working area, rotation "
                f"{np.linalg.norm(d_theta) * ARCSEC_PER_RAD:.1f} arcsec, largest displacement "
                f"{max_disp:.4f} mm (tolerance {tolerance_mm:g} mm); {test_text}")
    out: dict[str, Any] = {
        "assessed": True,
        "verdict_short": short, "verdict": sentence, "significant": significant,
        "beyond_tolerance": significant and max_disp > tolerance_mm,
        "test": {"statistic": stat, "dof": p, "alpha": alpha, "limit": limit,
                 "description": "Wald test of the fitted rigid change (and TCP change where "
                                "observable) against zero, χ² distribution"},
        "n_points": n, "labels": labels, "reference": source, "covariance_note": scale_note,
        "variance_factor": vf, "pivot_mm": c.tolist(),
        "rotation_rad": d_theta.tolist(), "rotation_arcsec": float(np.linalg.norm(d_theta) * ARCSEC_PER_RAD),
        "rotation_expanded_arcsec": (k * np.sqrt(np.diag(cov)[:3]) * ARCSEC_PER_RAD).tolist(),
        "shift_xyz_mm": d_t.tolist(), "translation_mm": float(np.linalg.norm(d_t)),
        "shift_expanded_mm": (k * np.sqrt(np.diag(cov)[3:6])).tolist(),
        "base_origin_shift_xyz_mm": d_base.tolist(),
        "base_origin_shift_expanded_mm": (k * np.sqrt(np.diag(cov_base))).tolist(),
        "max_displacement_mm": max_disp, "tolerance_mm": tolerance_mm,
        "tcp_observable": tcp_observable,
        "tcp_change_xyz_mm": None if d_p is None else d_p.tolist(),
        "tcp_change_mm": None if d_p is None else float(np.linalg.norm(d_p)),
        "tcp_change_expanded_mm": None if d_p is None else (k * np.sqrt(np.diag(cov)[6:])).tolist(),
        "covariance": cov.tolist(),
        "frame": "cell" if frame_now is not None and frame_then is not None else "tracker",
    }
    out["refit"] = _refit(tfb, then, now, d_theta, d_t, c, cov, calibration, tcp, d_p)
    return out


def _refit(tfb: Pose, then: Frame, now: Frame, d_theta: np.ndarray, d_t: np.ndarray, c: np.ndarray,
           cov: np.ndarray, calibration: dict[str, Any], tcp: np.ndarray,
           d_p: np.ndarray | None) -> dict[str, Any]:
    """The base (and TCP) re-fitted from the check: frame_from_base now = Δ ∘ frame_from_base then,
    with the covariance of both (the calibration's plus the change's)."""
    from robcal.geometry import exp_so3

    r_d = exp_so3(d_theta)
    delta = Pose(r_d, c + d_t - r_d @ c)
    fb_then = then.frame_from_tracker @ tfb
    fb_now = delta @ fb_then
    cov9 = np.asarray(calibration.get("covariance") or np.zeros((9, 9)), dtype=float)
    r = then.frame_from_tracker.rotation
    c0 = np.zeros((6, 6))
    for a in (0, 3):
        for b in (0, 3):
            c0[a:a + 3, b:b + 3] = r @ cov9[a:a + 3, b:b + 3] @ r.T
    b_mat = np.eye(6)
    b_mat[3:, :3] = -skew(fb_now.translation_mm - c)
    cov_now = b_mat @ cov[:6, :6] @ b_mat.T + c0
    tracker_now = now.frame_from_tracker.inverse() @ fb_now
    out = {"frame_from_base": fb_now.matrix.tolist(), "tracker_from_base_now": tracker_now.matrix.tolist(),
           "frame_from_base_covariance": cov_now.tolist(),
           "frame_from_base_expanded_mm": (2 * np.sqrt(np.diag(cov_now)[3:])).tolist(),
           "frame_from_base_expanded_arcsec": (2 * np.sqrt(np.diag(cov_now)[:3]) * ARCSEC_PER_RAD).tolist()}
    if d_p is not None:
        out["tcp_mm"] = (tcp + d_p).tolist()
        out["tcp_expanded_mm"] = (2 * np.sqrt(np.diag(cov)[6:] + np.diag(cov9)[6:])).tolist()
    return out
