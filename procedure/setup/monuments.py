"""Monuments: fixed reference nests that locate a tracker set up anew (``[cell.monuments]``).

A plant's tracker is rarely bolted down: it is placed for each check. Fixed nests in the cell
(monuments, at least 3, better 4 or more, spread in 3D) with known coordinates in a *cell frame*
let every session locate the tracker: a weighted rigid fit of the nests' cell coordinates to
their tracker measurements gives ``tracker_from_cell`` with its covariance (tracker noise plus
the nests' own coordinate uncertainty ``[cell].monument_sigma_mm``). The fit's gross-error test
(robcal.solver.rigid, data snooping) names a bumped nest, which is then left out, rather than
averaged in; with only 3 nests a bumped one shows as a failed χ² test but cannot be named.

The calibration run measures the monuments too and stores ``cell_from_base`` (the robot base in
the cell frame) with its covariance from both fits. A check locates the tracker again and
compares the base in the cell frame: the tracker's new placement cancels, and both monument
fits' uncertainty enters the drift test (procedure/check/drift.py).

Covariances of a pose are over (δθ rad, δt mm), left perturbation ``R = exp([δθ]×) R̂``, in the
pose's target frame; compositions propagate them by numerical differentiation (12 → 6).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.errors import ConfigError, DegenerateGeometryError, RobcalError
from robcal.geometry import Pose, exp_so3, log_so3
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver import TrackerNoise
from robcal.solver.rigid import fit_rigid
from robcal.tomlcheck import unknown_key_error


@dataclass(frozen=True)
class MonumentsConfig:
    """``[cell]``: the monuments (cell frame, mm), their coordinate uncertainty, and where the
    robot base roughly sits in the cell (to aim at the nests during the calibration run)."""

    names: tuple[str, ...]
    points_mm: np.ndarray                 # (n, 3), cell frame
    sigma_mm: float = 0.01                # 1σ per axis of a nest's cell coordinates
    base_in_cell_approx: Pose | None = None   # cell_from_base from the layout (±10 mm, ±1°)
    search_radius_mm: float = 50.0


def parse_monuments(table: dict[str, Any] | None, *, file: str,
                    pose_of: Any = None) -> MonumentsConfig | None:
    """``[cell]`` with ``[cell.monuments]`` (``NAME = [x, y, z]``, mm, cell frame) → config."""
    if table is None:
        return None
    where = f"{file}: [cell]"
    if not isinstance(table, dict):
        raise ConfigError(f"{where}: expected a table")
    known = {"monuments", "monument_sigma_mm", "base_in_cell_approx", "search_radius_mm"}
    for k in table:
        if k not in known:
            raise unknown_key_error("[cell]", k, known, file=file)
    mons = table.get("monuments")
    if not isinstance(mons, dict) or len(mons) < 3:
        raise ConfigError(f"{where}.monuments: expected at least 3 named points NAME = [x, y, z] (mm, "
                          f"cell frame), got {0 if not isinstance(mons, dict) else len(mons)}")
    names, pts = [], []
    for name, v in mons.items():
        if not (isinstance(v, list) and len(v) == 3 and all(
                isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x) for x in v)):
            raise ConfigError(f"{where}.monuments: {name}: expected [x, y, z] (3 finite numbers, mm), "
                              f"got {v!r}")
        names.append(str(name))
        pts.append([float(x) for x in v])
    p = np.array(pts)
    s = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    if s[1] < 1e-3 * max(s[0], 1e-9) or s[1] < 10.0:
        raise ConfigError(f"{where}.monuments: the points are (nearly) collinear; spread them over the cell")
    sigma = table.get("monument_sigma_mm", 0.01)
    if isinstance(sigma, bool) or not isinstance(sigma, int | float) or not (0 <= sigma < 10):
        raise ConfigError(f"{where}.monument_sigma_mm: expected a number in [0, 10) mm, got {sigma!r}")
    radius = table.get("search_radius_mm", 50.0)
    if isinstance(radius, bool) or not isinstance(radius, int | float) or not (0 < radius <= 1000):
        raise ConfigError(f"{where}.search_radius_mm: expected a number in (0, 1000] mm, got {radius!r}")
    approx = None
    if "base_in_cell_approx" in table:
        if pose_of is None:
            raise ConfigError(f"{where}.base_in_cell_approx: no pose convention to read it with")
        approx = pose_of(table["base_in_cell_approx"])
    return MonumentsConfig(tuple(names), p, float(sigma), approx, float(radius))


# ---- pose covariance algebra ---------------------------------------------------------------------
def _perturb(p: Pose, d: np.ndarray) -> Pose:
    return Pose(exp_so3(d[:3]) @ p.rotation, p.translation_mm + d[3:])


def _delta(a: Pose, b: Pose) -> np.ndarray:
    """The left perturbation d with a = exp(d) b (small)."""
    return np.concatenate([log_so3(a.rotation @ b.rotation.T), a.translation_mm - b.translation_mm])


def propagate(fn: Any, poses: list[Pose], covs: list[np.ndarray], h: float = 1e-7) -> np.ndarray:
    """Covariance of ``fn(*poses)`` from independent input covariances (6×6 each), by central
    differences of the left perturbations (δθ rad, δt mm)."""
    out0 = fn(*poses)
    total = np.zeros((6, 6))
    for k, (p, c) in enumerate(zip(poses, covs, strict=True)):
        if not np.any(c):
            continue
        jac = np.zeros((6, 6))
        for i in range(6):
            step = np.zeros(6)
            step[i] = h if i < 3 else h * 1e3
            plus = [*poses[:k], _perturb(p, step), *poses[k + 1:]]
            minus = [*poses[:k], _perturb(p, -step), *poses[k + 1:]]
            jac[:, i] = (_delta(fn(*plus), out0) - _delta(fn(*minus), out0)) / (2 * step[i])
        total += jac @ c @ jac.T
    return total


# ---- locating the tracker ------------------------------------------------------------------------
@dataclass(frozen=True)
class Location:
    """Where the tracker stands: ``cell_from_tracker`` with its covariance (cell frame)."""

    cell_from_tracker: Pose
    covariance: np.ndarray        # 6×6 of cell_from_tracker, cell frame
    rmse_mm: float
    residuals_mm: dict[str, list[float]]
    used: tuple[str, ...]
    bumped: tuple[str, ...]       # nests the gross-error test left out
    chi2_passed: bool | None
    warnings: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        return {"cell_from_tracker": self.cell_from_tracker.matrix.tolist(),
                "cell_from_tracker_covariance": self.covariance.tolist(),
                "rmse_mm": self.rmse_mm, "residuals_mm": self.residuals_mm, "used": list(self.used),
                "bumped": list(self.bumped), "chi2_passed": self.chi2_passed, "warnings": list(self.warnings)}

    @staticmethod
    def from_json(d: dict[str, Any]) -> Location:
        return Location(Pose.from_matrix(np.asarray(d["cell_from_tracker"], dtype=float)),
                        np.asarray(d["cell_from_tracker_covariance"], dtype=float), float(d["rmse_mm"]),
                        dict(d.get("residuals_mm", {})), tuple(d.get("used", [])), tuple(d.get("bumped", [])),
                        d.get("chi2_passed"), tuple(d.get("warnings", [])))


def locate_tracker(cfg: MonumentsConfig, measured: dict[str, np.ndarray],
                   noise: TrackerNoise | None) -> Location:
    """Fit ``tracker_from_cell`` to the measured monuments (tracker frame, mm), name and leave out
    a bumped nest, and return the tracker's location in the cell."""
    names = [n for n in cfg.names if n in measured]
    missing = [n for n in cfg.names if n not in measured]
    if len(names) < 3:
        raise DegenerateGeometryError(f"monuments: only {len(names)} of {len(cfg.names)} measured "
                                      f"({', '.join(missing)} missing); at least 3 are needed")
    x = np.array([cfg.points_mm[cfg.names.index(n)] for n in names])
    y = np.array([measured[n] for n in names])
    if noise is None:
        fnoise = TrackerNoise(isotropic_mm=max(cfg.sigma_mm, 0.01))
    else:
        fnoise = TrackerNoise(range_mm=noise.range_mm, angle_rad=noise.angle_rad,
                              isotropic_mm=float(np.hypot(noise.isotropic_mm, cfg.sigma_mm)))
    fit = fit_rigid(x, y, noise=fnoise, reject_outliers=len(names) >= 4)
    bumped = tuple(names[i] for i in fit.outliers) if len(names) >= 4 else ()
    warnings = []
    if missing:
        warnings.append(f"monuments not measured: {', '.join(missing)}")
    if bumped:
        warnings.append(f"monument(s) {', '.join(bumped)} moved (bumped nest?): measured "
                        + ", ".join(f"{n} {np.linalg.norm(fit.residuals_mm[names.index(n)]):.3f} mm off"
                                    for n in bumped) + "; left out of the tracker's location")
    # only the upper tail: residuals larger than the noise explains (smaller ones are no defect)
    chi2_ok = None if fit.chi2 is None else bool(fit.chi2.passed or fit.chi2.variance_factor <= 1.0)
    if chi2_ok is False and not bumped:
        three = "; with 3 nests a moved one cannot be named: add a fourth" if len(names) == 3 else ""
        warnings.append(f"the monuments do not fit together within their uncertainty (χ² test failed){three}")
    tracker_from_cell = fit.pose
    cov_tc = np.asarray(fit.covariance, dtype=float)
    if chi2_ok is False and fit.chi2 is not None:
        cov_tc = cov_tc * max(1.0, fit.chi2.variance_factor)
    cell_from_tracker = tracker_from_cell.inverse()
    cov = propagate(lambda p: p.inverse(), [tracker_from_cell], [cov_tc])
    used = tuple(n for i, n in enumerate(names) if fit.used[i])
    return Location(cell_from_tracker, cov, float(fit.rmse_mm),
                    {n: fit.residuals_mm[i].tolist() for i, n in enumerate(names)}, used, bumped,
                    chi2_ok, tuple(warnings))


def cell_from_base(loc: Location, tracker_from_base: Pose, cov_tfb: np.ndarray) -> tuple[Pose, np.ndarray]:
    """The robot base in the cell frame and its covariance (the monument fit's and the
    calibration's, 6×6 of the base pose in the tracker frame)."""
    def compose(ct: Pose, tb: Pose) -> Pose:
        return ct @ tb

    pose = loc.cell_from_tracker @ tracker_from_base
    return pose, propagate(compose, [loc.cell_from_tracker, tracker_from_base], [loc.covariance, cov_tfb])


def approx_monuments_in_tracker(cfg: MonumentsConfig, tracker_from_base: Pose,
                                cell_from_base_pose: Pose) -> dict[str, np.ndarray]:
    """Where to aim for each nest: its cell coordinates through ``tracker_from_base`` (fitted
    from this session's robot points) and a known ``cell_from_base``."""
    tracker_from_cell = tracker_from_base @ cell_from_base_pose.inverse()
    return {n: tracker_from_cell.apply(cfg.points_mm[i]) for i, n in enumerate(cfg.names)}


# ---- where to aim at the nests during a run ---------------------------------------------------------
def _tracker_from_base_now(points: list[MeasuredPoint], tcp_mm: np.ndarray) -> Pose | None:
    """This session's tracker_from_base, roughly (an unweighted fit of its robot points), to aim
    at the monuments; None when the points do not determine it (e.g. in the pre-flight)."""
    if len(points) < 3:
        return None
    try:
        fit = fit_rigid(np.array([p.base_from_flange.apply(tcp_mm) for p in points]),
                        np.array([p.tracker_mm for p in points]), method="kabsch")
    except RobcalError:
        return None
    return fit.pose


def aim_for_calibration(mc: MonumentsConfig | None,
                        points: list[MeasuredPoint]) -> dict[str, np.ndarray] | None:
    """Where the nests are (tracker frame, mm), from this run's points (a quick joint fit for base
    and TCP) and the layout's ``[cell].base_in_cell_approx``; None when they do not say."""
    from robcal.solver.calibrate import Measurements, calibrate

    if mc is None or mc.base_in_cell_approx is None:
        return None
    try:
        meas = Measurements.from_poses([p.phase for p in points], [p.base_from_flange for p in points],
                                       np.array([p.tracker_mm for p in points]))
        cal = calibrate(meas)
    except (RobcalError, ValueError, np.linalg.LinAlgError):
        return None
    return approx_monuments_in_tracker(mc, cal.pose, mc.base_in_cell_approx)


def aim_for_check(mc: MonumentsConfig | None, points: list[MeasuredPoint],
                  calibration: dict[str, Any] | None) -> dict[str, np.ndarray] | None:
    """Where the nests are for a check (tracker frame, mm): this check's robot points through the
    stored TCP give the tracker's new place roughly; the stored ``cell_from_base`` gives the
    nests'."""
    stored = ((calibration or {}).get("cell_frame") or {}).get("cell_from_base")
    if mc is None or stored is None:
        return None
    tfb = _tracker_from_base_now(points, np.asarray(calibration["tcp_mm"], dtype=float))  # type: ignore[index]
    if tfb is None:
        return None
    return approx_monuments_in_tracker(mc, tfb, Pose.from_matrix(np.asarray(stored, dtype=float)))


# ---- measuring a monument (a runner handler for steps.MeasureFixed) ------------------------------
def monument_handler(runner: Any) -> Any:
    """``runner.handle(MeasureFixed, monument_handler(runner))``: aim the tracker at the nest,
    search there (each where the tracker's ``capabilities`` allow), measure; a reflector found
    farther than the search radius from the aim is refused (the beam caught another reflector).
    Failures become the response's ``error`` (the location then does without that nest); every
    attempt's outcome is journaled."""
    from robcal.procedure.setup.records import DoneRecord
    from robcal.procedure.setup.steps import FixedReading

    cfg = runner.cfg

    def handle(seq: int, step: Any) -> FixedReading:
        aim = None if step.near_tracker_mm is None else list(step.near_tracker_mm)
        reading, error = None, None
        if step.near_tracker_mm is None:
            error = ("no position to aim at (the calibration needs [cell].base_in_cell_approx; "
                     "a check needs a calibration with cell_from_base)")
        else:
            near = np.asarray(step.near_tracker_mm, dtype=float)
            caps = runner.tracker.capabilities
            for _attempt in range(cfg.tracker.max_retries + 1):
                try:
                    if caps.point_to:
                        runner.tracker.point_to(near)
                    if caps.search:
                        runner.tracker.search(near, step.radius_mm)
                    m = runner.tracker.measure(duration_s=cfg.tracker.measure_duration_s,
                                               timeout_s=cfg.tracker.timeout_s)
                except RobcalError as exc:
                    error = f"{type(exc).__name__}: {exc}"
                    continue
                off = float(np.linalg.norm(np.asarray(m.xyz_mm) - near))
                if off > step.radius_mm:
                    error = (f"found a reflector {off:.1f} mm from where {step.name} should be "
                             f"(search radius {step.radius_mm:g} mm): not the nest")
                    continue
                reading, error = m.to_json(), None
                break
        resp = FixedReading(step.name, reading, error, aim)
        runner.emit(DoneRecord(seq, resp))
        return resp

    return handle


def monuments_from_journal(journal_path: Any) -> dict[str, np.ndarray]:
    """The measured monuments of a run or check (tracker frame, mm), by name (the last wins)."""
    from robcal.procedure.setup.journal import read_journal

    out: dict[str, np.ndarray] = {}
    for rec in read_journal(journal_path).records:
        resp = rec.get("response") if rec.get("type") == "done" else None
        if isinstance(resp, dict) and "monument" in resp and resp.get("reading"):
            t = resp["reading"]
            out[str(resp["monument"])] = np.array([t["x_mm"], t["y_mm"], t["z_mm"]], dtype=float)
    return out
