"""KUKA KR 16-2, nominal, and its closed-form inverse kinematics.

Geometry and limits from the published model (ros-industrial/kuka_experimental
``kuka_kr16_support/urdf/kr16_2_macro.xacro``, which follows KUKA's data sheet): A1 at 675 mm
height about −z, A2 offset 260 mm, lower arm 680 mm, forearm 670 mm with a 35 mm drop, spherical
wrist, flange 158 mm past the wrist centre. Joints A1..A6 in rad with KUKA's signs; the flange
frame is KUKA's ``$FLANGE`` (z out of the flange), so at HOME (0, −90°, 90°, 0, 0, 0) the flange
is at (1088, 0, 1320) mm with A, B, C = 0°, 90°, 0°. Maximum joint speeds from the data sheet.
"""

from __future__ import annotations

import math

import numpy as np

from robcal.geometry import FloatArray
from robcal.kinematics.chain import Kinematics, ry, rz, tf

_KR16 = {
    "d1": 675.0, "a1": 260.0, "a2": 680.0, "a3": 670.0, "c3": -35.0, "d6": 158.0,
}


def kr16_2() -> Kinematics:
    """KUKA KR 16-2 (nominal). Joints A1..A6 in rad, KUKA signs; flange = KUKA $FLANGE."""
    g = _KR16
    origins = [
        tf(None, [0.0, 0.0, g["d1"]]),
        tf(None, [g["a1"], 0.0, 0.0]),
        tf(None, [g["a2"], 0.0, 0.0]),
        tf(None, [g["a3"], 0.0, g["c3"]]),
        tf(),
        tf(),
    ]
    axes = [[0, 0, -1], [0, 1, 0], [0, 1, 0], [-1, 0, 0], [0, 1, 0], [-1, 0, 0]]
    tool = tf(ry(math.pi / 2.0), [g["d6"], 0.0, 0.0])
    limits = np.radians([[-185, 185], [-155, 35], [-130, 154], [-350, 350], [-130, 130], [-350, 350]])
    speeds = np.radians([156, 156, 156, 330, 330, 615])
    home = np.radians([0.0, -90.0, 90.0, 0.0, 0.0, 0.0])
    return Kinematics("kr16_2", origins, axes, tool, limits, speeds, home_joints_rad=home,
                      closed_form=kuka6_ik)


def kuka6_ik(k: Kinematics, target: FloatArray, seed: FloatArray,
              reasons: list[str]) -> list[FloatArray]:
    """All closed-form solutions of the KR 16-2 chain (up to 8), unwrapped in (−π, π]."""
    g = _KR16
    r_f = target[:3, :3]
    tool = k._tool
    r_6 = r_f @ tool[:3, :3].T
    wc = target[:3, 3] - r_6 @ tool[:3, 3]  # wrist centre (A4/A5/A6 axes meet), base frame
    wx, wy, wz = wc
    l2 = g["a2"]
    l3 = math.hypot(g["a3"], g["c3"])
    beta = math.atan2(g["c3"], g["a3"])
    rho = math.hypot(wx, wy)
    out: list[FloatArray] = []
    q1_front = math.atan2(-wy, wx) if rho > 1e-9 else 0.0
    reach_fail = []
    for q1 in (q1_front, q1_front + math.pi):
        r_signed = wx * math.cos(q1) - wy * math.sin(q1)
        x = r_signed - g["a1"]
        z = wz - g["d1"]
        dist = math.hypot(x, z)
        cg = (dist * dist - l2 * l2 - l3 * l3) / (2.0 * l2 * l3)
        if cg > 1.0 + 1e-12 or cg < -1.0 - 1e-12:
            reach_fail.append(dist)
            continue
        cg = max(-1.0, min(1.0, cg))
        for sgn in (1.0, -1.0):
            gam = sgn * math.acos(cg)
            phi2 = math.atan2(z, x) - math.atan2(l3 * math.sin(gam), l2 + l3 * math.cos(gam))
            q2 = -phi2
            q3 = beta - gam
            r03 = rz(-q1) @ ry(q2 + q3)
            w = r03.T @ r_6  # = Rx(-q4) · Ry(q5) · Rx(-q6)
            cb = max(-1.0, min(1.0, w[0, 0]))
            b = math.acos(cb)
            if math.sin(b) < 1e-9:
                # wrist singular (A5 = 0 or ±π): only q4 ± q6 is defined; keep q4 at the seed
                a = -float(seed[3])
                if cb > 0:
                    total = math.atan2(w[2, 1], w[1, 1])  # W = Rx(a + c)
                    out.append(np.array([q1, q2, q3, -a, 0.0, -(total - a)]))
                else:
                    m = w @ ry(math.pi).T  # W = Rx(a - c) · Ry(π)
                    diff = math.atan2(m[2, 1], m[1, 1])
                    out.append(np.array([q1, q2, q3, -a, math.pi, -(a - diff)]))
                continue
            for bb in (b, -b):
                sb = math.sin(bb)
                a = math.atan2(w[1, 0] / sb, -w[2, 0] / sb)
                c = math.atan2(w[0, 1] / sb, w[0, 2] / sb)
                out.append(np.array([q1, q2, q3, -a, bb, -c]))
    if not out:
        reasons.append(
            f"wrist centre ({wx:.1f}, {wy:.1f}, {wz:.1f}) mm is out of reach: distance from "
            f"axis 2 {min(reach_fail):.1f} mm, the arm spans [{abs(l2 - l3):.1f}, {l2 + l3:.1f}] mm"
        )
    return [np.array([math.remainder(v, 2.0 * math.pi) for v in q]) for q in out]
