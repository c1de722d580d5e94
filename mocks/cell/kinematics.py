"""What the simulated cell adds to the robot models: a "true" arm with drawn geometric errors.

The models themselves (nominal KR 16-2 and UR5e, FK, IK, Jacobian, limits) live in
:mod:`robcal.kinematics`, which production code uses too. A simulated cell's real arm is the
nominal one with seeded joint zero offsets, link-vector errors (every joint origin and the tool
shifted by a few hundredths to tenths of a millimetre) and optional small axis tilts, which gives
absolute positioning errors of a few tenths of a millimetre, as an uncalibrated industrial arm
has (:meth:`robcal.kinematics.Kinematics.with_errors` for the parameters).
"""

from __future__ import annotations

import numpy as np

from robcal.kinematics import Kinematics


def perturbed(nominal: Kinematics, rng: np.random.Generator, *, joint_offset_sigma_rad: float,
              link_error_sigma_mm: float, axis_tilt_sigma_rad: float = 0.0,
              gear_ratio_sigma: float = 0.0, name: str | None = None) -> Kinematics:
    """``nominal`` with geometric errors drawn from ``rng``: the real arm behind the controller.

    Each joint gets a zero offset N(0, joint_offset_sigma_rad²), each joint origin and the tool
    translation an N(0, link_error_sigma_mm²) shift per component, each joint axis a tilt of
    N(0, axis_tilt_sigma_rad²) about two axes perpendicular to it. The draws happen in this fixed
    order (all three, even for a zero sigma), so one generator state gives one arm. Then, only
    when ``gear_ratio_sigma`` > 0 (so arms drawn without them keep their draws), each joint a
    relative transmission (gear-ratio) error g ~ N(0, gear_ratio_sigma²): it turns by (1 + g)·q,
    an error type the uncertainty budget's prior does not list.
    """
    n = nominal.n_joints
    offsets = rng.normal(0.0, 1.0, n) * joint_offset_sigma_rad
    shifts = rng.normal(0.0, 1.0, (n + 1, 3)) * link_error_sigma_mm
    tilts = rng.normal(0.0, 1.0, (n, 2)) * axis_tilt_sigma_rad
    arm = nominal.with_errors(np.concatenate([offsets, shifts.ravel(), tilts.ravel()]), name=name)
    if gear_ratio_sigma > 0:
        arm = arm.with_joint_scales(1.0 + rng.normal(0.0, 1.0, n) * gear_ratio_sigma, name=name)
    return arm


__all__ = ["perturbed"]
