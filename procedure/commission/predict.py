"""Commissioning, step 3: the uncertainty of base and TCP the designed procedure will give.

The same propagation the result reports after the run (:func:`robcal.procedure.outputs.result.
headline_covariance`): the fit's covariance from the noise model at the predicted tracker points
(``(Jᵀ W J)⁻¹``) plus the robot's kinematic prior propagated through the fit
(:func:`robcal.procedure.outputs.budget.kinematic_budget`), at the joints the nominal arm takes at
every fitted target, with tracker_from_base from the survey and the TCP guess. The run's own
self-check later rescales both terms from its residuals; the prediction is what they are before
any rescaling.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from robcal.errors import UnreachableError
from robcal.geometry import Pose
from robcal.kinematics import nominal
from robcal.procedure.outputs.budget import KinematicPrior, kinematic_budget
from robcal.procedure.outputs.result import noise_model
from robcal.procedure.setup.config import RunConfig
from robcal.solver.uncertainty import ARCSEC_PER_RAD


def predict(cfg: RunConfig, targets: dict[str, list[Any]], tracker_from_base: Pose, tcp_mm: np.ndarray,
            q_home: np.ndarray) -> dict[str, float]:
    """Predicted 1σ (root of the three axes' variances): base translation (mm), base rotation
    (arcsec), TCP (mm), from the fitted phases' targets (verification points are not fitted)."""
    assert cfg.robot.model is not None
    kin = nominal(cfg.robot.model)
    joints = []
    q = q_home
    for phase in ("axis", "tcp", "sample"):
        for t in targets[phase]:
            try:
                q = kin.ik(t.pose, q)
            except UnreachableError:
                q = kin.ik(t.pose, q_home)
            joints.append(q)
    qs = np.array(joints)
    pts = np.array([tracker_from_base.apply(kin.fk(qi).apply(tcp_mm)) for qi in qs])
    prior = cfg.solver.robot_errors
    kp = (KinematicPrior(prior.joint_offset_sigma_deg, prior.link_error_sigma_mm, prior.axis_tilt_sigma_deg)
          if prior is not None else KinematicPrior(0.0, 0.0, 0.0))
    budget = kinematic_budget(kin, qs, tracker_from_base.matrix, tcp_mm, pts,
                              noise_model(cfg), kp)
    h = np.einsum("nak,nal->kl", budget.jacobian, budget.weights @ budget.jacobian)
    cov = np.linalg.inv(h) + budget.covariance
    d = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    return {"translation_mm": float(np.linalg.norm(d[3:6])),
            "rotation_arcsec": float(np.linalg.norm(d[:3]) * ARCSEC_PER_RAD),
            "tcp_mm": float(np.linalg.norm(d[6:])), "points": float(len(qs))}


def achieved(result: dict[str, Any]) -> dict[str, float]:
    """The same three figures from a run's result.json (its headline ``uncertainty``)."""
    u = result["uncertainty"]
    return {"translation_mm": float(np.linalg.norm(u["translation_std_mm"])),
            "rotation_arcsec": float(np.linalg.norm(u["rotation_std_arcsec"])),
            "tcp_mm": float(np.linalg.norm(u["tcp_std_mm"]))}


__all__ = ["achieved", "predict"]
