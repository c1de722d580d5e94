"""AgileX PiPER, nominal: a 6-axis desktop arm with its own CAN controller.

Geometry from AgileX's piper_sdk forward kinematics (``piper_sdk/kinematics/piper_fk.py``, the
table with the 2° offset of joints 2 and 3 that current firmware uses), modified DH (Craig):
``T_i = Rx(α_{i-1})·Tx(a_{i-1})·Rz(θ_i + offset_i)·Tz(d_i)`` with a = (0, 0, 285.03, −21.98, 0,
0) mm, α = (0, −90°, 0, 90°, −90°, 90°), offsets (0, −172.22°, −102.78°, 0, 0, 0), d = (123, 0,
0, 250.75, 0, 91) mm. The flange frame is the last DH frame. Joint limits and speeds after
AgileX's PiPER user manual (J1 ±150°, J2 0..180°, J3 −170..0°, J4 ±100°, J5 ±70°, J6 ±120°;
about 180°/s), which robcal has not checked on an arm: narrow them in ``[safety]`` if yours
differ. No closed form: the inverse kinematics is Levenberg-Marquardt from the seed (then from
home), so it finds the solution nearest the seed quickly (one solve instead of the generic
search from 18 starts).
"""

from __future__ import annotations

import math

import numpy as np

from robcal.geometry import FloatArray
from robcal.kinematics.chain import Kinematics, rx, rz, tf

_A = (0.0, 0.0, 285.03, -21.98, 0.0, 0.0)
_ALPHA_DEG = (0.0, -90.0, 0.0, 90.0, -90.0, 90.0)
_OFFSET_DEG = (0.0, -172.22, -102.78, 0.0, 0.0, 0.0)
_D = (123.0, 0.0, 0.0, 250.75, 0.0, 91.0)


def piper() -> Kinematics:
    """AgileX PiPER (nominal, modified DH from piper_sdk). Joints J1..J6 in rad."""
    origins = [tf(rx(math.radians(al))) @ tf(None, [a, 0.0, 0.0]) @ tf(rz(math.radians(off)))
               @ tf(None, [0.0, 0.0, d])
               for a, al, off, d in zip(_A, _ALPHA_DEG, _OFFSET_DEG, _D, strict=True)]
    axes = [[0.0, 0.0, 1.0]] * 6
    limits = np.radians([[-150, 150], [0, 180], [-170, 0], [-100, 100], [-70, 70], [-120, 120]])
    speeds = np.radians([180.0] * 6)
    home = np.radians([0.0, 60.0, -60.0, 0.0, 30.0, 0.0])
    return Kinematics("piper", origins, axes, tf(), limits, speeds, home_joints_rad=home,
                      closed_form=_near_seed)


def _near_seed(k: Kinematics, target: FloatArray, seed: FloatArray, reasons: list[str]) -> list[FloatArray]:
    """The branch nearest the seed, numerically (the IK's closed-form hook)."""
    for start in (seed, k.home_joints_rad):
        q = k._solve_lm(target, start)
        if q is not None:
            return [q]
    reasons.append("no converged solution from the seed or home")
    return []
