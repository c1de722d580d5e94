"""Uncertainty budget: what the robot's own kinematic errors do to the calibrated base and TCP.

The calibration fits the *nominal* flange poses the controller reports to the *true* reflector
positions the tracker sees. An uncalibrated arm's joint zero offsets and link-length errors
(absolute positioning errors of a few tenths of a millimetre) are not random per pose: they are
partly absorbed into the fitted base pose and TCP. The tracker-noise covariance cannot show
that, so a fit that only reports it is over-confident against the robot's real mounting.

This module propagates a prior on the robot's kinematic errors (type B, from the maker's
accuracy figures or experience) linearly through the weighted least-squares fit:

    δparams = G S ε,   G = (Jᵀ W J)⁻¹ Jᵀ W,   ε ~ N(0, I),

with J the joint model's Jacobian over (δθ rad, t mm, p mm) at the estimate (the same model as
:mod:`robcal.procedure.information`), W the fit's weights, and S the sensitivity of the tracker
points at the measured joint configurations to each geometric error parameter at its 1σ size
(joint zero offsets, link-vector shifts, axis tilts: the error vector of
:meth:`robcal.kinematics.Kinematics.with_errors`, each entry displaced alone). The kinematic
contribution to the covariance is ``(G S)(G S)ᵀ``, added to the tracker-noise covariance —
deterministic, no sampling.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import skew
from robcal.kinematics import nominal
from robcal.solver import TrackerNoise


@dataclass(frozen=True)
class KinematicPrior:
    """1σ of the robot's geometric errors: joint zero offsets (deg), link vectors (mm per axis),
    joint axis tilts (deg)."""

    joint_offset_sigma_deg: float
    link_error_sigma_mm: float
    axis_tilt_sigma_deg: float = 0.0


def kinematic_covariance(model: str, joints_rad: np.ndarray, tracker_from_base: np.ndarray,
                         tcp_mm: np.ndarray, tracker_points_mm: np.ndarray,
                         noise: TrackerNoise | None, prior: KinematicPrior) -> np.ndarray:
    """9×9 covariance over (δθ rad, t mm, tcp mm) caused by the kinematic prior (linearised)."""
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
    j = nom.n_joints
    # 1σ of every entry of the error vector, in its units (rad, mm, rad)
    sigmas = np.array([np.radians(prior.joint_offset_sigma_deg)] * j
                      + [prior.link_error_sigma_mm] * (3 * (j + 1))
                      + [np.radians(prior.axis_tilt_sigma_deg)] * (2 * j))
    columns = []
    for k, sigma in enumerate(sigmas):
        if sigma == 0.0:
            continue
        errors = np.zeros(nom.n_error_parameters)
        errors[k] = sigma
        arm = nom.with_errors(errors)
        moved = np.array([arm.fk(qi).apply(p) for qi in q])
        columns.append(gain @ ((moved - nominal_pts) @ r.T).ravel())
    if not columns:
        return np.zeros((9, 9))
    gs = np.array(columns).T  # (9, m): the fit's response to each 1σ error
    cov: np.ndarray = gs @ gs.T
    return cov


def describe(prior: KinematicPrior) -> dict[str, Any]:
    return {"joint_offset_sigma_deg": prior.joint_offset_sigma_deg,
            "link_error_sigma_mm": prior.link_error_sigma_mm,
            "axis_tilt_sigma_deg": prior.axis_tilt_sigma_deg}
