"""robcal's one geometry layer: poses, SO(3), vendor angle conventions, polar coordinates and the
distance meter's atmospheric correction.

Millimetres and radians everywhere except where a vendor convention says otherwise (KUKA degrees,
UR metres). A pose ``a_from_b`` maps b coordinates into a: ``p_a = R p_b + t``. The layer imports
numpy, scipy and :mod:`robcal.errors` only; every other part of robcal may import it.

- :mod:`.pose`: :class:`Pose` (one), :class:`Poses` (a stack as one object);
- :mod:`.so3`: ``skew``, ``exp_so3``, ``log_so3`` (stacked), ``rot_x/y/z``,
  ``rotation_about``, ``rotations_about_axes``;
- :mod:`.conventions`: KUKA A/B/C, FANUC W/P/R, UR rotation vector, quaternion (w, x, y, z);
- :mod:`.polar`: tracker Hz / V / slope distance ↔ xyz (Leica's convention);
- :mod:`.atmosphere`: group refractivity and Leica's ppm correction.
"""

from __future__ import annotations

from robcal.geometry.atmosphere import atmospheric_ppm, refractivity_ppm
from robcal.geometry.conventions import (
    fanuc_wpr_deg_to_matrix,
    kuka_abc_deg_to_matrix,
    kuka_abc_deg_to_matrix_many,
    matrix_to_fanuc_wpr_deg,
    matrix_to_kuka_abc_deg,
    matrix_to_kuka_abc_deg_many,
    matrix_to_quat_wxyz,
    matrix_to_quat_wxyz_many,
    matrix_to_rotvec,
    quat_wxyz_to_matrix,
    quat_wxyz_to_matrix_many,
    rotvec_to_matrix,
)
from robcal.geometry.polar import polar_to_xyz, polar_to_xyz_many, xyz_to_polar, xyz_to_polar_many
from robcal.geometry.pose import Pose, Poses
from robcal.geometry.so3 import (
    FloatArray,
    as_rotation_matrix,
    exp_so3,
    log_so3,
    rot_x,
    rot_y,
    rot_z,
    rotation_about,
    rotation_angle_rad,
    rotations_about_axes,
    skew,
)

__all__ = [
    "FloatArray",
    "Pose",
    "Poses",
    "as_rotation_matrix",
    "atmospheric_ppm",
    "exp_so3",
    "fanuc_wpr_deg_to_matrix",
    "kuka_abc_deg_to_matrix",
    "kuka_abc_deg_to_matrix_many",
    "log_so3",
    "matrix_to_fanuc_wpr_deg",
    "matrix_to_kuka_abc_deg",
    "matrix_to_kuka_abc_deg_many",
    "matrix_to_quat_wxyz",
    "matrix_to_quat_wxyz_many",
    "matrix_to_rotvec",
    "polar_to_xyz",
    "polar_to_xyz_many",
    "quat_wxyz_to_matrix",
    "quat_wxyz_to_matrix_many",
    "refractivity_ppm",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_about",
    "rotation_angle_rad",
    "rotations_about_axes",
    "rotvec_to_matrix",
    "skew",
    "xyz_to_polar",
    "xyz_to_polar_many",
]
