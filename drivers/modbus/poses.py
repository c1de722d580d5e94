"""A pose ⇄ the six (or seven) values of a Modbus profile that hold it, in their rotation convention.

x, y, z in the values' units (the profile's factors), then the rotation: KUKA A-B-C, FANUC
W-P-R, roll-pitch-yaw, a rotation vector or a unit quaternion (w, x, y, z); degrees or radians
as each value's unit says. Inside robcal the pose is mm and a rotation matrix.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from robcal.drivers.modbus.profile import Profile
from robcal.geometry import (
    Pose,
    fanuc_wpr_deg_to_matrix,
    kuka_abc_deg_to_matrix,
    matrix_to_fanuc_wpr_deg,
    matrix_to_kuka_abc_deg,
    matrix_to_quat_wxyz,
    matrix_to_rotvec,
    quat_wxyz_to_matrix,
    rotvec_to_matrix,
)


def pose_from(p: Profile, values: dict[str, Any], names: tuple[str, ...], rotation: str) -> Pose:
    """The pose the values ``names`` (x, y, z, then the rotation's) hold, in mm and rad."""
    xyz = np.array([float(values[n]) * p.factor(n) for n in names[:3]])
    if rotation == "quat_wxyz":
        return Pose(quat_wxyz_to_matrix([float(values[n]) for n in names[3:]]), xyz)
    ang = [float(values[n]) * p.factor(n) for n in names[3:]]
    if rotation == "rotvec":
        return Pose(rotvec_to_matrix(ang), xyz)
    d = [math.degrees(a) for a in ang]
    if rotation == "abc":
        return Pose(kuka_abc_deg_to_matrix(*d), xyz)
    if rotation == "wpr":
        return Pose(fanuc_wpr_deg_to_matrix(*d), xyz)
    return Pose(kuka_abc_deg_to_matrix(d[2], d[1], d[0]), xyz)  # rpy: roll, pitch, yaw

def values_of(p: Profile, pose: Pose, names: tuple[str, ...], rotation: str) -> dict[str, float]:
    """The values ``names`` that hold ``pose`` in the profile's units and ``rotation``."""
    out = {n: float(x) / p.factor(n) for n, x in zip(names[:3], pose.translation_mm, strict=True)}
    r = pose.rotation
    if rotation == "quat_wxyz":
        out.update({n: float(q) for n, q in zip(names[3:], matrix_to_quat_wxyz(r), strict=True)})
        return out
    if rotation == "rotvec":
        ang = [float(a) for a in matrix_to_rotvec(r)]
    elif rotation == "abc":
        ang = [math.radians(a) for a in matrix_to_kuka_abc_deg(r)]
    elif rotation == "wpr":
        ang = [math.radians(a) for a in matrix_to_fanuc_wpr_deg(r)]
    else:
        a, b, c = matrix_to_kuka_abc_deg(r)
        ang = [math.radians(c), math.radians(b), math.radians(a)]
    out.update({n: a / p.factor(n) for n, a in zip(names[3:], ang, strict=True)})
    return out
