"""Former home of the pose conventions: now :mod:`robcal.geometry` (one implementation).

Kept as a re-export while the rest of robcal moves its imports; new code imports
:mod:`robcal.geometry`.
"""

from __future__ import annotations

from robcal.geometry import (
    FloatArray,
    Pose,
    Poses,
    exp_so3,
    fanuc_wpr_deg_to_matrix,
    kuka_abc_deg_to_matrix,
    log_so3,
    matrix_to_fanuc_wpr_deg,
    matrix_to_kuka_abc_deg,
    matrix_to_quat_wxyz,
    matrix_to_rotvec,
    quat_wxyz_to_matrix,
    rotation_angle_rad,
    rotvec_to_matrix,
    skew,
)

__all__ = [
    "FloatArray",
    "Pose",
    "Poses",
    "exp_so3",
    "fanuc_wpr_deg_to_matrix",
    "kuka_abc_deg_to_matrix",
    "log_so3",
    "matrix_to_fanuc_wpr_deg",
    "matrix_to_kuka_abc_deg",
    "matrix_to_quat_wxyz",
    "matrix_to_rotvec",
    "quat_wxyz_to_matrix",
    "rotation_angle_rad",
    "rotvec_to_matrix",
    "skew",
]
