"""The KUKA RSI mock's arm, one cycle at a time: the corrections the driver sent become
commanded axes (RSI's monitors and limits on the way), which the servo follows.

Per cycle (:meth:`RsiServo.apply`, the reply of this cycle or None when it was late):
:meth:`~RsiServo._accumulate` (RECEIVE elements with their ``HOLDON``, ``#ABSOLUTE`` or
``#RELATIVE``), :meth:`~RsiServo._monitored` (POSCORRMON / AXISCORRMON stop RSI),
:meth:`~RsiServo._clamped` (POSCORR / AXISCORR clamp), :meth:`~RsiServo._commanded` (the axes:
nominal IK seeded with the previous command, within the software limit switches) and
:meth:`~RsiServo._follow` (a ``lag_cycles`` delay, then a rate- and acceleration-limited servo
whose following error above ``following_error_deg`` is the gear-torque fault). Units: the
corrections in KUKA's (mm, deg A/B/C), the axes in rad. A fault calls the controller's ``fail``
with the controller's words and stops the arm.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from robcal.errors import RobcalError
from robcal.geometry import (
    Pose,
    exp_so3,
    kuka_abc_deg_to_matrix,
    log_so3,
    matrix_to_kuka_abc_deg,
    rotation_angle_rad,
)


class Reply(Protocol):
    stop: bool
    rkorr: tuple[float, ...] | None
    akorr: tuple[float, ...] | None


class RsiServo:
    """The arm's state across cycles: what was received, what is commanded, where it is."""

    def __init__(self, config: Any, kin: Any, robot: Any, dt: float,
                 fail: Callable[[str], None]) -> None:
        c = self.config = config
        self.kin = kin
        self.robot = robot
        self.dt = dt
        self.fail = fail
        self.finished = False
        self.clamped = 0
        self.vmax = np.asarray(kin.max_joint_speed_rad_s, dtype=np.float64)
        self.amax = math.radians(c.max_joint_accel_deg_s2)
        self.ferr = math.radians(c.following_error_deg)
        self.limits = np.asarray(kin.joint_limits_rad, dtype=np.float64)
        if c.start_joints_deg is not None:
            robot.set_joints(np.radians(np.asarray(c.start_joints_deg, dtype=np.float64)))
        q_start = np.asarray(robot.joints_rad, dtype=np.float64).copy()
        self.q_start = q_start
        self.pose_start = kin.fk(q_start)
        self.q_act = q_start.copy()
        self.v_act = np.zeros_like(q_start)
        self.q_cmd = q_start.copy()
        self.pose_act = self.pose_start
        self.pose_cmd = self.pose_start
        self.lag: deque[NDArray[np.float64]] = deque([q_start.copy()] * c.lag_cycles,
                                                     maxlen=c.lag_cycles or 1)
        self.rk_total = np.zeros(6)  # KUKA units: mm, deg (A, B, C)
        self.ak_total = np.zeros(6)
        self.rk_last = np.zeros(6)  # last received value of each element (absolute) / increment
        self.ak_last = np.zeros(6)
        self._ik_cache: list[Any] = [None, q_start]
        self._fk_cache: list[Any] = [q_start.copy(), q_start.copy()]

    def apply(self, reply: Reply | None) -> None:
        """Advance the arm one cycle with this cycle's reply (None: late)."""
        if reply is not None and reply.stop:
            self.v_act[:] = 0.0
            self.finished = True
            return
        self._accumulate(reply)
        r_req = kuka_abc_deg_to_matrix(*self.rk_total[3:])
        ang_req = math.degrees(rotation_angle_rad(r_req))
        if not self._monitored(ang_req):
            self._halt()
            return
        d, r_c, ak_c = self._clamped(r_req, ang_req)
        q_new = self._commanded(d, r_c, ak_c)
        if q_new is None:
            self._halt()
            return
        self.q_cmd = q_new
        if not self._follow():
            self._halt()

    def _halt(self) -> None:
        self.v_act[:] = 0.0

    def _accumulate(self, reply: Reply | None) -> None:
        """This cycle's RKorr / AKorr (a late cycle: each element's HOLDON) into the totals."""
        c = self.config
        rk_in = reply.rkorr if reply is not None else None
        ak_in = reply.akorr if reply is not None else None
        rk_val = np.array(rk_in) if rk_in is not None else (self.rk_last if c.holdon_rkorr else np.zeros(6))
        ak_val = np.array(ak_in) if ak_in is not None else (self.ak_last if c.holdon_akorr else np.zeros(6))
        self.rk_last, self.ak_last = rk_val, ak_val
        if c.mode == "absolute":
            self.rk_total, self.ak_total = rk_val, ak_val
        else:
            self.rk_total = _compose_relative(self.rk_total, rk_val)
            self.ak_total = self.ak_total + ak_val

    def _monitored(self, ang_req: float) -> bool:
        """POSCORRMON / AXISCORRMON: False (RSI stopped) when the requested correction exceeds
        them."""
        c = self.config
        rk_total, ak_total = self.rk_total, self.ak_total
        if (float(np.linalg.norm(rk_total[:3])) > c.poscorrmon_max_trans_mm
                or ang_req > c.poscorrmon_max_rot_deg):
            self.fail(f"POSCORRMON: correction {np.round(rk_total, 3).tolist()} exceeds MaxTrans "
                      f"{c.poscorrmon_max_trans_mm:g} mm / MaxRotAngle {c.poscorrmon_max_rot_deg:g}°"
                      " - RSI stopped")
            return False
        if np.any(np.abs(ak_total) > c.axiscorrmon_max_deg):
            i = int(np.argmax(np.abs(ak_total)))
            self.fail(f"AXISCORRMON: A{i + 1} correction {ak_total[i]:.3f}° exceeds Max "
                      f"{c.axiscorrmon_max_deg:g}° - RSI stopped")
            return False
        return True

    def _clamped(self, r_req: NDArray[np.float64], ang_req: float
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """POSCORR / AXISCORR: the correction clamped to the limits (translation mm, rotation
        matrix, axes deg); ``clamped`` counts the cycles that were."""
        c = self.config
        d = np.clip(self.rk_total[:3], -c.poscorr_limit_mm, c.poscorr_limit_mm)
        r_c = r_req
        if ang_req > c.poscorr_max_rot_deg:
            r_c = exp_so3(log_so3(r_req) * (c.poscorr_max_rot_deg / ang_req))
        ak_c = np.clip(self.ak_total, -c.axiscorr_limit_deg, c.axiscorr_limit_deg)
        if (d != self.rk_total[:3]).any() or r_c is not r_req or (ak_c != self.ak_total).any():
            self.clamped += 1
        return d, r_c, ak_c

    def _commanded(self, d: NDArray[np.float64], r_c: NDArray[np.float64],
                   ak_c: NDArray[np.float64]) -> NDArray[np.float64] | None:
        """The commanded axes (rad; IK only when the correction changed), or None when RSI
        stopped (the corrected pose unreachable, a software limit switch)."""
        key = (d.tobytes(), r_c.tobytes(), ak_c.tobytes())
        if key == self._ik_cache[0]:
            q_base = self._ik_cache[1]
        elif self.rk_total.any():
            target = Pose(r_c @ self.pose_start.rotation, self.pose_start.translation_mm + d)
            try:
                q_base = np.asarray(self.kin.ik(target, self.q_cmd - np.radians(ak_c)), dtype=np.float64)
            except RobcalError as exc:
                self.fail(f"workspace error: corrected pose not reachable ({exc}) - RSI stopped")
                return None
        else:
            q_base = self.q_start
        self._ik_cache[0], self._ik_cache[1] = key, q_base
        q_new = q_base + np.radians(ak_c)
        out = (q_new < self.limits[:, 0]) | (q_new > self.limits[:, 1])
        if out.any():
            i = int(np.argmax(out))
            self.fail(f"software limit switch A{i + 1} ({math.degrees(q_new[i]):.2f}°) - RSI stopped")
            return None
        return q_new

    def _follow(self) -> bool:
        """The servo: lag, then rate- and acceleration-limited following of the command; False
        (RSI stopped) on a following error above the limit."""
        c, dt = self.config, self.dt
        if c.lag_cycles:
            q_srv = self.lag[0]
            self.lag.append(self.q_cmd.copy())
        else:
            q_srv = self.q_cmd
        v_des = np.clip((q_srv - self.q_act) / dt, -self.vmax, self.vmax)
        self.v_act = np.clip(v_des, self.v_act - self.amax * dt, self.v_act + self.amax * dt)
        self.q_act = self.q_act + self.v_act * dt
        fe = np.abs(q_srv - self.q_act)
        if np.any(fe > self.ferr):
            i = int(np.argmax(fe))
            self.fail(f"1073 Command gear torque A{i + 1}: following error "
                      f"{math.degrees(fe[i]):.3f}° (discontinuous correction) - RSI stopped")
            return False
        if not np.array_equal(self.q_act, self._fk_cache[0]):
            self.robot.set_joints(self.q_act)
            self.pose_act = self.kin.fk(self.q_act)
            self._fk_cache[0] = self.q_act.copy()
        if not np.array_equal(self.q_cmd, self._fk_cache[1]):
            self.pose_cmd = self.kin.fk(self.q_cmd)
            self._fk_cache[1] = self.q_cmd.copy()
        return True


def _compose_relative(total: NDArray[np.float64], inc: NDArray[np.float64]) -> NDArray[np.float64]:
    """#RELATIVE: translation increments add; rotation increments compose (about base axes)."""
    r = kuka_abc_deg_to_matrix(*inc[3:]) @ kuka_abc_deg_to_matrix(*total[3:])
    a, b, c = matrix_to_kuka_abc_deg(r)
    return np.array([*(total[:3] + inc[:3]), a, b, c])
