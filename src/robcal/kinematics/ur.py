"""Universal Robots UR5e, nominal, and the closed-form inverse kinematics of UR-type DH arms.

The nominal DH table UR publishes (d1 162.5, a2 −425, a3 −392.2, d4 133.3, d5 99.7, d6 99.6 mm);
joints base..wrist 3 in rad; the flange frame is UR's ``tool0``. Joint limits ±360°, maximum
joint speed 180°/s (data sheet).
"""

from __future__ import annotations

import math

import numpy as np

from robcal.geometry import FloatArray
from robcal.kinematics.chain import Kinematics, rx, rz, tf


def ur5e() -> Kinematics:
    """Universal Robots UR5e (nominal DH). Joints base..wrist 3 in rad; flange = UR tool0."""
    a = [0.0, -425.0, -392.2, 0.0, 0.0, 0.0]
    d = [162.5, 0.0, 0.0, 133.3, 99.7, 99.6]
    alpha = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]
    limits = np.radians([[-360.0, 360.0]] * 6)
    speeds = np.radians([180.0] * 6)
    home = np.radians([0.0, -90.0, 90.0, -90.0, -90.0, 0.0])
    return Kinematics.from_dh("ur5e", a, alpha, d, [0.0] * 6, limits, speeds, home_joints_rad=home,
                              closed_form=ur6_ik)


def dh_tf(theta: float, d: float, a: float, alpha: float) -> FloatArray:
    return tf(rz(theta)) @ tf(None, [0.0, 0.0, d]) @ tf(None, [a, 0.0, 0.0]) @ tf(rx(alpha))


def ur6_ik(k: Kinematics, target: FloatArray, seed: FloatArray,
            reasons: list[str]) -> list[FloatArray]:
    """All closed-form solutions (up to 8) of a UR-type DH arm (after Andersen 2018, "Kinematics
    of a UR robot"): q1 from the wrist-1 circle, q5 and q6 from the flange axes, then q2, q3 as a
    planar two-link arm in the x1-y1 plane and q4 from what is left."""
    a, d, al = k._dh["a"], k._dh["d"], k._dh["alpha"]
    a2, a3, d1, d4, d5, d6 = a[1], a[2], d[0], d[3], d[4], d[5]
    r = target[:3, :3]
    p06 = target[:3, 3]
    p05 = p06 - d6 * r[:, 2]
    rho = math.hypot(p05[0], p05[1])
    out: list[FloatArray] = []
    if rho < abs(d4) - 1e-9:
        reasons.append(f"wrist 1 centre within {abs(d4):.1f} mm of the base axis (shoulder singularity)")
        return out
    psi = math.atan2(p05[1], p05[0])
    phi = math.acos(max(-1.0, min(1.0, d4 / rho)))
    far = []
    for q1 in (psi + phi + math.pi / 2, psi - phi + math.pi / 2):
        s1, c1 = math.sin(q1), math.cos(q1)
        c5 = (p06[0] * s1 - p06[1] * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        b5 = math.acos(max(-1.0, min(1.0, c5)))
        for q5 in (b5, -b5):
            s5 = math.sin(q5)
            if abs(s5) < 1e-9:
                q6 = float(seed[5])  # wrist singular: q6 free, keep the seed's
            else:
                q6 = math.atan2((-r[0, 1] * s1 + r[1, 1] * c1) / s5, (r[0, 0] * s1 - r[1, 0] * c1) / s5)
            t01 = dh_tf(q1, d1, a[0], al[0])
            t45 = dh_tf(q5, d5, a[4], al[4])
            t56 = dh_tf(q6, d6, a[5], al[5])
            t14 = np.linalg.inv(t01) @ target @ np.linalg.inv(t45 @ t56)
            px, py = t14[0, 3], t14[1, 3]  # joints 2-4 move in the x1-y1 plane
            n = math.hypot(px, py)
            c3 = (n * n - a2 * a2 - a3 * a3) / (2.0 * a2 * a3)
            if abs(c3) > 1.0 + 1e-12:
                far.append(n)
                continue
            b3 = math.acos(max(-1.0, min(1.0, c3)))
            for q3 in (b3, -b3):
                q2 = math.atan2(py, px) - math.atan2(a3 * math.sin(q3), a2 + a3 * math.cos(q3))
                t12 = dh_tf(q2, d[1], a2, al[1])
                t23 = dh_tf(q3, d[2], a3, al[2])
                t34 = np.linalg.inv(t12 @ t23) @ t14
                q4 = math.atan2(t34[1, 0], t34[0, 0])
                out.append(np.array([q1, q2, q3, q4, q5, q6]))
    if not out:
        reasons.append("wrist out of reach" + (
            f": shoulder-to-wrist distance {min(far):.1f} mm, the arm spans "
            f"[{abs(abs(a2) - abs(a3)):.1f}, {abs(a2) + abs(a3):.1f}] mm" if far else ""))
    return [np.array([math.remainder(v, 2.0 * math.pi) for v in q]) for q in out]
