"""Uncertainty budget: what the robot's own kinematic errors do to the calibrated base and TCP.

The calibration fits the *nominal* flange poses the controller reports to the *true* reflector
positions the tracker sees. An uncalibrated arm's joint zero offsets and link-length errors
(absolute positioning errors of a few tenths of a millimetre) are not random per pose: they are
partly absorbed into the fitted base pose and TCP. The tracker-noise covariance cannot show
that, so a fit that only reports it is over-confident against the robot's real mounting.

This module propagates a prior on the robot's kinematic errors (type B, from the maker's
accuracy figures or experience) linearly through the weighted least-squares fit:

    δparams = G δy,   G = (Jᵀ W J)⁻¹ Jᵀ W,

with J the joint model's Jacobian over (δθ rad, t mm, p mm) at the estimate (the same model as
:mod:`robcal.procedure.information`), W the fit's weights, and δy the change in the tracker
points that an arm drawn from the prior (``Kinematics.perturbed``) causes at the measured joint
configurations. The covariance of ``G δy`` over the draws is the kinematic contribution, added to
the tracker-noise covariance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.solver import TrackerNoise
from robcal.solver.poses import skew


@dataclass(frozen=True)
class KinematicPrior:
    """1σ of the robot's geometric errors: joint zero offsets (deg), link vectors (mm per axis),
    joint axis tilts (deg)."""

    joint_offset_sigma_deg: float
    link_error_sigma_mm: float
    axis_tilt_sigma_deg: float = 0.0
    draws: int = 300


def kinematic_covariance(model: str, joints_rad: np.ndarray, tracker_from_base: np.ndarray,
                         tcp_mm: np.ndarray, tracker_points_mm: np.ndarray,
                         noise: TrackerNoise | None, prior: KinematicPrior,
                         seed: int = 0) -> np.ndarray:
    """9×9 covariance over (δθ rad, t mm, tcp mm) caused by the kinematic prior (linearised)."""
    try:
        from robcal.mocks.kinematics import nominal
    except ImportError as exc:  # pragma: no cover
        raise ConfigError("the kinematic uncertainty budget needs robcal's kinematic models") from exc
    try:
        nom = nominal(model)
    except ValueError as exc:
        raise ConfigError(f"[robot].model: {exc}") from exc
    q = np.asarray(joints_rad, dtype=float)
    r = np.asarray(tracker_from_base, dtype=float)[:3, :3]
    p = np.asarray(tcp_mm, dtype=float)
    flanges = [nom.fk(qi) for qi in q]
    n = len(flanges)
    jac = np.zeros((3 * n, 9))
    for i, f in enumerate(flanges):
        b = f.rotation @ p + f.translation_mm
        jac[3 * i:3 * i + 3] = np.hstack([-skew(r @ b), np.eye(3), r @ f.rotation])
    if noise is None:
        w = np.eye(3 * n)
    else:
        covs = noise.covariance(np.asarray(tracker_points_mm, dtype=float))
        w = np.zeros((3 * n, 3 * n))
        for i, c in enumerate(covs):
            w[3 * i:3 * i + 3, 3 * i:3 * i + 3] = np.linalg.inv(c)
    gain = np.linalg.solve(jac.T @ w @ jac, jac.T @ w)  # (9, 3n)
    nominal_pts = np.array([f.apply(p) for f in flanges])
    rng = np.random.default_rng(seed)
    out = np.zeros((prior.draws, 9))
    for k in range(prior.draws):
        arm = nom.perturbed(rng, joint_offset_sigma_rad=np.radians(prior.joint_offset_sigma_deg),
                            link_error_sigma_mm=prior.link_error_sigma_mm,
                            axis_tilt_sigma_rad=np.radians(prior.axis_tilt_sigma_deg))
        true_pts = np.array([arm.fk(qi).apply(p) for qi in q])
        dy = (true_pts - nominal_pts) @ r.T
        out[k] = gain @ dy.ravel()
    cov: np.ndarray = np.cov(out, rowvar=False, bias=False)
    return cov


def describe(prior: KinematicPrior) -> dict[str, Any]:
    return {"joint_offset_sigma_deg": prior.joint_offset_sigma_deg,
            "link_error_sigma_mm": prior.link_error_sigma_mm,
            "axis_tilt_sigma_deg": prior.axis_tilt_sigma_deg, "draws": prior.draws}
