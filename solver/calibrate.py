"""Steps 1-7 on a whole run's phase-tagged measurements, as one call.

Input: :class:`Measurements`: for every measurement its phase (home, x, y, z, tcp, sample,
verify), the flange pose ``base_from_flange`` the controller reported (mm, proper rotation) and
the reflector centre the tracker measured (mm, tracker frame). Verify points are never used in
any fit.

1. R0 from the home and x/y/z points (:func:`initial_rotation`), orthonormalised.
2. TCP from the tcp poses with R0 (:func:`tcp_distance_principle`).
3. Rigid fit of the sample points (robot point R_E p + p_E): the paper's Cayley fit, and the
   optimal one.
4. Re-solve the TCP with the refined rotation and refit (the paper's refinement). The paper's
   pipeline (Cayley) and robcal's sequential pipeline (optimal) both end here.
5. Joint adjustment of (R, t, p) over every non-verify point, started from step 4, with gross
   errors flagged (and rejected when asked).
6. Uncertainty: the linearised covariance, expanded (k = 2), and optionally Monte Carlo.
7. Verification of the result (and of the paper's and of R0) on the verify points, and the
   cross-check of the paper's result against the headline result.

``method="optimal"`` (default): the headline is the joint adjustment. ``"cayley"`` or
``"kabsch"``: the headline is the sequential pipeline with that rigid fit; its 9×9 covariance
then holds the rigid-fit covariance and the TCP covariance of the distance principle with the
cross terms set to zero (an approximation).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from robcal.errors import SolverError
from robcal.geometry import Pose, quat_wxyz_to_matrix, rotation_angle_rad
from robcal.solver._arrays import FloatArray, readonly
from robcal.solver._gn import Model
from robcal.solver.initial import InitialRotation, initial_rotation
from robcal.solver.joint import JointFit, adjust_weighted
from robcal.solver.montecarlo import MonteCarloResult, run_monte_carlo
from robcal.solver.noise import TrackerNoise, Weighting, weigh
from robcal.solver.rigid import METHODS, RigidFit, fit_weighted
from robcal.solver.tcp import FlangePoses, TcpEstimate, flange_arrays, tcp_distance_principle
from robcal.solver.uncertainty import Uncertainty, uncertainty_from_covariance
from robcal.solver.verify import (
    CrossCheck,
    Verification,
    compare_poses,
    failed_cross_check,
    verify,
)

PHASES = ("home", "x", "y", "z", "tcp", "sample", "verify")
MIN_COUNTS = {"home": 1, "x": 1, "y": 1, "z": 1, "tcp": 3, "sample": 3, "verify": 0}



@dataclass(frozen=True)
class Measurements:
    """One run: ``phases[i]``, ``base_from_flange[i]`` (4×4, mm) and ``tracker_mm[i]`` (mm, {L}).

    Build it with :meth:`from_poses` (a sequence of :class:`Pose` or an (n, 4, 4) array) or
    :meth:`from_arrays` (flange positions and unit quaternions w, x, y, z).
    """

    phases: tuple[str, ...]
    base_from_flange: FloatArray
    tracker_mm: FloatArray

    def __post_init__(self) -> None:
        phases = tuple(str(p).strip().lower() for p in self.phases)
        for i, p in enumerate(phases):
            if p not in PHASES:
                raise SolverError(
                    f"measurement {i}: unknown phase {p!r}; expected one of {', '.join(PHASES)}"
                )
        r, t = flange_arrays(self.base_from_flange)
        y = np.asarray(self.tracker_mm, dtype=np.float64)
        if y.shape != (len(phases), 3) or r.shape[0] != len(phases):
            raise SolverError(
                f"measurements: {len(phases)} phases, {r.shape[0]} flange poses, tracker shape {y.shape}"
            )
        if not np.all(np.isfinite(y)):
            raise SolverError("measurements: non-finite tracker points")
        m = np.zeros((len(phases), 4, 4))
        m[:, :3, :3] = r
        m[:, :3, 3] = t
        m[:, 3, 3] = 1.0
        object.__setattr__(self, "phases", phases)
        object.__setattr__(self, "base_from_flange", readonly(m))
        object.__setattr__(self, "tracker_mm", readonly(y))

    @classmethod
    def from_poses(
        cls, phases: Sequence[str], base_from_flange: FlangePoses, tracker_mm: ArrayLike
    ) -> Measurements:
        r, t = flange_arrays(base_from_flange)
        m = np.zeros((r.shape[0], 4, 4))
        m[:, :3, :3] = r
        m[:, :3, 3] = t
        m[:, 3, 3] = 1.0
        return cls(tuple(phases), m, np.asarray(tracker_mm, dtype=np.float64))

    @classmethod
    def from_arrays(
        cls,
        phases: Sequence[str],
        flange_mm: ArrayLike,
        flange_quat_wxyz: ArrayLike,
        tracker_mm: ArrayLike,
    ) -> Measurements:
        q = np.asarray(flange_quat_wxyz, dtype=np.float64)
        p = np.asarray(flange_mm, dtype=np.float64)
        if q.ndim != 2 or q.shape[1] != 4 or p.shape != (q.shape[0], 3):
            raise SolverError(
                f"measurements: flange positions {p.shape} and quaternions {q.shape} do not match"
            )
        m = np.zeros((q.shape[0], 4, 4))
        for i in range(q.shape[0]):
            try:
                m[i, :3, :3] = quat_wxyz_to_matrix(q[i])
            except SolverError as exc:
                raise SolverError(f"measurement {i}: {exc}") from None
        m[:, :3, 3] = p
        m[:, 3, 3] = 1.0
        return cls(tuple(phases), m, np.asarray(tracker_mm, dtype=np.float64))

    @property
    def n(self) -> int:
        return len(self.phases)

    def indices(self, *phases: str) -> NDArray[np.int64]:
        idx = np.array([i for i, p in enumerate(self.phases) if p in phases], dtype=np.int64)
        return idx

    def robot_points(self, tcp_mm: ArrayLike) -> FloatArray:
        """Reflector centres in {B}: R_E p + p_E for every measurement (mm)."""
        p = np.asarray(tcp_mm, dtype=np.float64)
        out: FloatArray = self.base_from_flange[:, :3, :3] @ p + self.base_from_flange[:, :3, 3]
        return out

    def counts(self) -> dict[str, int]:
        return {p: sum(1 for q in self.phases if q == p) for p in PHASES}


@dataclass(frozen=True)
class Sequential:
    """A sequential (paper-style) pipeline: rigid fit of the sample points with a TCP from the
    distance principle, refined once."""

    method: str
    fit: RigidFit
    tcp: TcpEstimate

    @property
    def tracker_from_base(self) -> FloatArray:
        return self.fit.tracker_from_base

    @property
    def tcp_mm(self) -> FloatArray:
        return self.tcp.tcp_mm

    def covariance9(self) -> FloatArray:
        c = np.zeros((9, 9))
        c[:6, :6] = self.fit.covariance
        c[6:, 6:] = self.tcp.covariance
        return c

    def as_dict(self) -> dict[str, Any]:
        return {"method": self.method, "tcp": self.tcp.as_dict(), "fit": self.fit.as_dict()}


@dataclass(frozen=True)
class Calibration:
    """Everything a run's result needs. ``tracker_from_base`` (4×4) maps base coordinates into
    the tracker frame; ``tcp_mm`` is the reflector centre in the flange frame; ``covariance``
    9×9 over (δθ rad {L}, t mm {L}, tcp mm {E}). ``outliers``: indices into the measurements.
    """

    method: str
    tracker_from_base: FloatArray
    tcp_mm: FloatArray
    covariance: FloatArray
    uncertainty: Uncertainty
    joint: JointFit | None
    initial: InitialRotation
    tcp_initial: TcpEstimate
    sequential: Sequential
    paper: Sequential | None
    paper_error: str | None
    cross_check: CrossCheck
    tcp_difference_paper_mm: FloatArray | None
    verification: Verification | None
    paper_verification: Verification | None
    initial_verification: Verification | None
    monte_carlo: MonteCarloResult | None
    outliers: tuple[int, ...]
    counts: dict[str, int]
    diagnostics: dict[str, float]

    @property
    def pose(self) -> Pose:
        return Pose(self.tracker_from_base[:3, :3], self.tracker_from_base[:3, 3])

    @property
    def base_from_tracker(self) -> FloatArray:
        return self.pose.inverse().matrix

    @property
    def rmse_mm(self) -> float:
        return self.joint.rmse_mm if self.joint is not None else self.sequential.fit.rmse_mm

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (keys in docs/formats.md)."""
        fit_d = self.joint.as_dict() if self.joint is not None else self.sequential.fit.as_dict()
        return {
            "method": self.method,
            "tracker_from_base": self.tracker_from_base.tolist(),
            "base_from_tracker": self.base_from_tracker.tolist(),
            "rotation_angle_deg": float(np.degrees(rotation_angle_rad(self.tracker_from_base[:3, :3]))),
            "tcp_mm": self.tcp_mm.tolist(),
            "covariance": self.covariance.tolist(),
            "covariance_order": "rot_x,rot_y,rot_z (rad, tracker frame, left perturbation), "
            "t_x,t_y,t_z (mm, tracker frame), tcp_x,tcp_y,tcp_z (mm, flange frame)",
            "uncertainty": self.uncertainty.as_dict(),
            "rmse_mm": fit_d["rmse_mm"],
            "rmse_axis_mm": fit_d["rmse_axis_mm"],
            "max_error_mm": fit_d["max_error_mm"],
            "residuals_mm": fit_d["residuals_mm"],
            "outliers": list(self.outliers),
            "fit": fit_d,
            "counts": self.counts,
            "initial_rotation": self.initial.as_dict(),
            "tcp_initial": self.tcp_initial.as_dict(),
            "sequential": self.sequential.as_dict(),
            "paper": None if self.paper is None else self.paper.as_dict(),
            "paper_error": self.paper_error,
            "cross_check": self.cross_check.as_dict(),
            "tcp_difference_paper_mm": None
            if self.tcp_difference_paper_mm is None
            else self.tcp_difference_paper_mm.tolist(),
            "verification": None if self.verification is None else self.verification.as_dict(),
            "paper_verification": None
            if self.paper_verification is None
            else self.paper_verification.as_dict(),
            "initial_verification": None
            if self.initial_verification is None
            else self.initial_verification.as_dict(),
            "monte_carlo": None if self.monte_carlo is None else self.monte_carlo.as_dict(),
            "diagnostics": self.diagnostics,
        }


def _sequential(
    meas: Measurements, rotation: FloatArray, method: str, weighting: Weighting, reject: bool
) -> Sequential:
    """Steps 2-4 with one rigid method: TCP from ``rotation``, fit, TCP again, fit again.
    ``weighting``: the noise model at every measurement's tracker point."""
    it = meas.indices("tcp")
    ismp = meas.indices("sample")

    def tcp_then_fit(r: FloatArray) -> tuple[TcpEstimate, RigidFit]:
        tcp = tcp_distance_principle(meas.base_from_flange[it], meas.tracker_mm[it], r)
        fit = fit_weighted(meas.robot_points(tcp.tcp_mm)[ismp], meas.tracker_mm[ismp], weighting[ismp],
                           method=method, reject_outliers=reject)
        return tcp, fit

    tcp, fit = tcp_then_fit(rotation)
    tcp, fit = tcp_then_fit(fit.rotation)  # once more with the fitted rotation
    return Sequential(method, fit, tcp)


def calibrate(
    measurements: Measurements,
    *,
    noise: TrackerNoise | None = None,
    method: str = "optimal",
    reject_outliers: bool = False,
    tolerance_mm: float | None = None,
    monte_carlo: int = 0,
    seed: int = 0,
) -> Calibration:
    """Run steps 1-7 (see the module docstring) and return one :class:`Calibration`."""
    if method not in METHODS:
        raise SolverError(f"unknown fit method {method!r}; expected one of {', '.join(METHODS)}")
    meas = measurements
    counts = meas.counts()
    short = [f"{p} ({counts[p]} of ≥ {k})" for p, k in MIN_COUNTS.items() if counts[p] < k]
    if short:
        raise SolverError(f"too few measurements in phase(s): {', '.join(short)}")
    r_e = meas.base_from_flange[:, :3, :3]
    p_e = meas.base_from_flange[:, :3, 3]
    y = meas.tracker_mm

    # 1. initial rotation
    ih = meas.indices("home")
    home_flange = p_e[ih].mean(axis=0)
    axes = [meas.indices(a) for a in "xyz"]
    init = initial_rotation(
        y[ih],
        y[axes[0]],
        y[axes[1]],
        y[axes[2]],
        base_moves_mm=[p_e[a] - home_flange for a in axes],
    )
    r_home = r_e[ih[0]]
    ax_all = np.concatenate([ih, *axes])
    orient_change = max(rotation_angle_rad(r_e[i] @ r_home.T) for i in ax_all)

    # 2. TCP with R0
    it = meas.indices("tcp")
    tcp0 = tcp_distance_principle(meas.base_from_flange[it], y[it], init.rotation)

    # the noise model at every tracker point, evaluated once: each fit weights its points with it
    wt = weigh(noise, y, what="measurement")

    # 3-4. sequential pipelines
    # (the run's method's, then the paper's Cayley one as a cross-check: its failure is reported)
    seq_method = "optimal" if method == "optimal" else method
    pipelines: dict[str, Sequential] = {}
    paper_error: str | None = None
    for m in dict.fromkeys((seq_method, "cayley")):
        try:
            pipelines[m] = _sequential(meas, init.rotation, m, wt, reject_outliers)
        except SolverError as exc:
            if m == seq_method:
                raise
            paper_error = str(exc)
    sequential = pipelines[seq_method]
    paper = pipelines.get("cayley")

    # 5. joint adjustment
    fit_idx = meas.indices("home", "x", "y", "z", "tcp", "sample")
    joint: JointFit | None = None
    if method == "optimal":
        joint = adjust_weighted(
            meas.base_from_flange[fit_idx],
            y[fit_idx],
            wt[fit_idx],
            initial_tracker_from_base=sequential.tracker_from_base,
            initial_tcp_mm=sequential.tcp_mm,
            reject_outliers=reject_outliers,
        )
        tfb, tcp, cov = joint.tracker_from_base, joint.tcp_mm, joint.covariance
        outliers = tuple(int(fit_idx[i]) for i in joint.outliers)
    else:
        tfb, tcp, cov = sequential.tracker_from_base, sequential.tcp_mm, sequential.covariance9()
        ismp = meas.indices("sample")
        outliers = tuple(int(ismp[i]) for i in sequential.fit.outliers)

    # 6. uncertainty
    unc = uncertainty_from_covariance(cov, k=2.0)
    mc: MonteCarloResult | None = None
    if monte_carlo > 0:
        if joint is not None:
            used = fit_idx[joint.used]
            model = Model(f=p_e[used], e=r_e[used])
            mc = run_monte_carlo(
                model, tfb[:3, :3], tfb[:3, 3], tcp, noise, joint.sigma0_mm, cov, draws=monte_carlo, seed=seed
            )
        else:
            f = sequential.fit
            ismp = meas.indices("sample")
            model = Model(f=meas.robot_points(tcp)[ismp][f.used])
            mc = run_monte_carlo(
                model,
                f.rotation,
                f.translation_mm,
                None,
                noise,
                f.sigma0_mm,
                f.covariance,
                method=f.method,
                draws=monte_carlo,
                seed=seed,
            )

    # 7. verification and cross-check
    iv = meas.indices("verify")
    ver = pver = iver = None
    if iv.size:
        ver = verify(tfb, meas.robot_points(tcp)[iv], y[iv], tolerance_mm=tolerance_mm)
        if paper is not None:
            pver = verify(
                paper.tracker_from_base, meas.robot_points(paper.tcp_mm)[iv], y[iv], tolerance_mm=tolerance_mm
            )
        ismp = meas.indices("sample")
        b0 = meas.robot_points(tcp0.tcp_mm)
        t0 = y[ismp].mean(axis=0) - init.rotation @ b0[ismp].mean(axis=0)
        m0 = np.eye(4)
        m0[:3, :3] = init.rotation
        m0[:3, 3] = t0
        iver = verify(m0, b0[iv], y[iv], tolerance_mm=tolerance_mm)
    if paper is not None:
        check = compare_poses(
            tfb,
            paper.tracker_from_base,
            paper.fit.covariance,
            reference=method if joint is None else "joint",
            other="cayley (paper)",
        )
        dtcp = readonly(paper.tcp_mm - tcp)
    else:
        check = failed_cross_check(
            "joint" if joint is not None else method, "cayley (paper)", paper_error or ""
        )
        dtcp = None
    diagnostics = {
        "axis_moves_max_orientation_change_deg": float(np.degrees(orient_change)),
        "initial_vs_final_rotation_deg": float(np.degrees(rotation_angle_rad(init.rotation @ tfb[:3, :3].T))),
        "tcp_initial_vs_final_mm": float(np.linalg.norm(tcp0.tcp_mm - tcp)),
    }
    return Calibration(
        method=method,
        tracker_from_base=readonly(tfb),
        tcp_mm=readonly(tcp),
        covariance=readonly(cov),
        uncertainty=unc,
        joint=joint,
        initial=init,
        tcp_initial=tcp0,
        sequential=sequential,
        paper=paper,
        paper_error=paper_error,
        cross_check=check,
        tcp_difference_paper_mm=dtcp,
        verification=ver,
        paper_verification=pver,
        initial_verification=iver,
        monte_carlo=mc,
        outliers=outliers,
        counts=counts,
        diagnostics=diagnostics,
    )
