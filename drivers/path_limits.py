"""Joint speed (and acceleration) along a straight-line Cartesian move, for every driver.

A Cartesian move keeps the flange on a straight line at the commanded linear speed; near a
wrist or elbow singularity the joints may have to turn far faster than the flange moves, beyond
``[safety].max_joint_speed_deg_s``, and a controller then faults mid-move (following error,
torque limit). :class:`PathLimiter` walks the whole path with the nominal inverse kinematics
(position linear, orientation along the geodesic, IK seeded from the previous sample), takes the
largest joint rate per unit of path, and returns the highest speed at which every joint stays
within its limit: the move's speed is lowered to it (logged by the caller) or, when the path
cannot be driven at all (a branch flip, a singularity, longer than ``max_duration_s``), the move
is refused with a :class:`~robcal.errors.SafetyError` before anything is sent.

The path's duration is taken as ``max(L / v, θ / ω_max)`` (the drivers synchronise translation
and rotation on one profile; ω_max is the envelope's largest angular speed, the fastest a
driver may rotate), so the joint speed is ``max_s |dq/ds| / duration``. Lowering the linear speed
lowers the rate for rotation-dominated moves too (the profile follows the slower axis), except
for a pure reorientation (L = 0), which is refused when it is too fast. With
``max_joint_accel_rad_s2`` the joint acceleration ``q''(s) ṡ² + q'(s) s̈`` (s̈ from the
Cartesian acceleration) is bounded the same way.

The pre-flight applies it to every planned move (the findings say which moves are slowed and
why) and :meth:`robcal.drivers.robot.Robot.move_linear` applies it again at run time from the
pose and joints the robot actually holds, so the trajectory the driver streams is timed to the
lowered speed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.errors import SafetyError, UnreachableError
from robcal.geometry import Pose, exp_so3, log_so3

#: Samples per mm of path / per degree of rotation, and their bounds.
SAMPLES_PER_MM = 0.1
SAMPLES_PER_DEG = 0.25
MIN_SAMPLES, MAX_SAMPLES = 8, 96
#: A move whose start is this close to a move already checked (same target, speed) reuses that
#: result: the run does not repeat the pre-flight's IK walk while the RSI loop streams.
REUSE_MM, REUSE_RAD = 0.5, 1e-3
#: Segments of the coarse walk looked at closely (the fastest ones), and the steps in each.
REFINE_SEGMENTS, REFINE_STEPS = 2, 6
#: Largest joint step between neighbouring samples: a larger one is a branch flip.
MAX_SAMPLE_STEP_RAD = math.radians(10.0)
#: Margin kept below each joint limit (the numerical derivative misses a little of the peak).
MARGIN = 0.9


@dataclass(frozen=True)
class PathSpeed:
    """The speed a move may run at. ``lowered``: below what was asked; ``reason`` says why
    (the joint, its peak rate at the asked speed and its limit)."""

    speed_mm_s: float
    accel_mm_s2: float | None
    lowered: bool
    reason: str = ""
    peak_joint_speed_rad_s: float = 0.0
    joints_end_rad: NDArray[np.float64] | None = None


class PathLimiter:
    """``limiter(start, target, speed, q_start)`` → :class:`PathSpeed` for one straight move."""

    def __init__(self, kinematics: Any, *, max_joint_speed_rad_s: float | NDArray[np.float64],
                 max_angular_speed_rad_s: float, max_joint_accel_rad_s2: float | None = None,
                 default_accel_mm_s2: float = 1000.0, max_duration_s: float = 120.0) -> None:
        self.kin = kinematics
        n = kinematics.n_joints
        own = np.asarray(getattr(kinematics, "max_joint_speed_rad_s", np.full(n, np.inf)), dtype=float)
        self.max_qd = np.minimum(np.broadcast_to(np.asarray(max_joint_speed_rad_s, dtype=float), (n,)), own)
        self.max_omega = float(max_angular_speed_rad_s)
        self.max_qdd = max_joint_accel_rad_s2
        self.default_accel = default_accel_mm_s2
        self.max_duration_s = max_duration_s
        #: where the joint limits come from, when not only the envelope (see :meth:`capped`)
        self.why = ""
        self._done: list[tuple[Pose, Pose, float, float | None, PathSpeed]] = []

    def capped(self, max_joint_speed_rad_s: float, max_joint_accel_rad_s2: float | None = None,
               *, why: str = "") -> PathLimiter:
        """This limiter with its joint speed (and acceleration) limits lowered to these, where
        they are lower: a driver's own bound on top of the envelope's (KUKA RSI: the speed at
        which held cycles stay within the drives' tolerance, drivers/kuka_rsi/holds.py).
        ``why`` is added to the reason of every move it slows."""
        out = PathLimiter(self.kin, max_joint_speed_rad_s=np.minimum(self.max_qd, max_joint_speed_rad_s),
                          max_angular_speed_rad_s=self.max_omega,
                          max_joint_accel_rad_s2=(max_joint_accel_rad_s2 if self.max_qdd is None
                                                  else min(self.max_qdd, max_joint_accel_rad_s2 or math.inf)),
                          default_accel_mm_s2=self.default_accel, max_duration_s=self.max_duration_s)
        out.why = why
        return out

    def joints_along(self, start: Pose, target: Pose, q_start: NDArray[np.float64] | None,
                     what: str) -> tuple[NDArray[np.float64], float, float]:
        """(samples × joints, path length mm, rotation rad) along the straight line."""
        p0, p1 = start.translation_mm, target.translation_mm
        length = float(np.linalg.norm(p1 - p0))
        w = log_so3(start.rotation.T @ target.rotation)
        theta = float(np.linalg.norm(w))
        n = int(np.clip(math.ceil(max(length * SAMPLES_PER_MM, math.degrees(theta) * SAMPLES_PER_DEG)),
                        MIN_SAMPLES, MAX_SAMPLES))
        q = None if q_start is None else np.asarray(q_start, dtype=float)
        if q is not None:  # joints read from the robot: used only when they are this pose's
            at = self.kin.fk(q)
            if (np.linalg.norm(at.translation_mm - p0) > 1.0
                    or np.abs(at.rotation - start.rotation).max() > 1e-3):
                q = None
        if q is None:
            try:
                q = self.kin.ik(start, self.kin.home_joints_rad if q_start is None else q_start)
            except UnreachableError as exc:
                raise SafetyError(f"{what}: the start pose is not reachable by the nominal arm "
                                  f"({exc})") from exc
        out = [q]
        for k in range(1, n + 1):
            s = k / n
            pose = Pose(start.rotation @ exp_so3(w * s), p0 + (p1 - p0) * s)
            try:
                qk = self.kin.ik(pose, out[-1])
            except UnreachableError as exc:
                raise SafetyError(f"{what}: the straight line leaves the arm's reach at "
                                  f"{100 * s:.0f} % of the way ({exc})") from exc
            step = np.abs(qk - out[-1])
            if step.max() > MAX_SAMPLE_STEP_RAD:
                j = int(step.argmax())
                raise SafetyError(f"{what}: the straight line passes through a singularity (joint "
                                  f"A{j + 1} would jump {math.degrees(step[j]):.1f}° at {100 * s:.0f} % "
                                  "of the way); move there another way or change the target")
            out.append(qk)
        return np.array(out), length, theta

    def _segment_peak(self, start: Pose, target: Pose, k: int, n: int,
                      q_k: NDArray[np.float64]) -> NDArray[np.float64]:
        """The largest joint rate per unit path inside segment ``k`` of ``n``, sampled finely."""
        p0, p1 = start.translation_mm, target.translation_mm
        w = log_so3(start.rotation.T @ target.rotation)
        q = q_k
        out = np.zeros_like(q_k)
        m = REFINE_STEPS
        for i in range(1, m + 1):
            s = (k + i / m) / n
            try:
                qi = self.kin.ik(Pose(start.rotation @ exp_so3(w * s), p0 + (p1 - p0) * s), q)
            except UnreachableError:
                break  # the coarse walk reached both ends: keep what was sampled
            out = np.maximum(out, np.abs(qi - q) * n * m)
            q = qi
        return out

    def __call__(self, start: Pose, target: Pose, speed_mm_s: float, *,
                 accel_mm_s2: float | None = None, q_start: NDArray[np.float64] | None = None,
                 what: str = "move") -> PathSpeed:
        for s0, t0, v0, a0, res in self._done:
            if (v0 == speed_mm_s and a0 == accel_mm_s2 and np.allclose(t0.matrix, target.matrix, atol=1e-9)
                    and np.linalg.norm(s0.translation_mm - start.translation_mm) <= REUSE_MM
                    and np.abs(s0.rotation - start.rotation).max() <= REUSE_RAD):
                return res
        res = self._limit(start, target, speed_mm_s, accel_mm_s2, q_start, what)
        self._done.append((start, target, speed_mm_s, accel_mm_s2, res))
        return res

    def _limit(self, start: Pose, target: Pose, speed_mm_s: float, accel_mm_s2: float | None,
               q_start: NDArray[np.float64] | None, what: str) -> PathSpeed:
        if (float(np.linalg.norm(target.translation_mm - start.translation_mm)) < 1e-6
                and float(np.abs(start.rotation - target.rotation).max()) < 1e-9):
            return PathSpeed(speed_mm_s, accel_mm_s2, False, joints_end_rad=q_start)  # already there
        qs, length, theta = self.joints_along(start, target, q_start, what)
        n = qs.shape[0] - 1
        dq_ds = np.abs(np.diff(qs, axis=0)) * n  # (n, joints) rad per unit path
        peak = dq_ds.max(axis=0)
        # the coarse walk averages over a segment: look closer where the rates peak
        worst = np.argsort((dq_ds / self.max_qd).max(axis=1))[-REFINE_SEGMENTS:]
        for k in worst:
            peak = np.maximum(peak, self._segment_peak(start, target, int(k), n, qs[k]))
        if not np.any(peak > 0):
            return PathSpeed(speed_mm_s, accel_mm_s2, False, joints_end_rad=qs[-1])
        rate_asked = min(speed_mm_s / length if length > 0 else math.inf,
                         self.max_omega / theta if theta > 0 else math.inf)
        rate_ok = float(np.min(MARGIN * self.max_qd / np.where(peak > 0, peak, np.nan), initial=math.inf,
                               where=peak > 0))
        accel = accel_mm_s2
        if self.max_qdd is not None and length > 0 and n >= 2:
            # q̈ = q''(s) ṡ² + q'(s) s̈ with s̈ = a / L: half the limit for each term
            budget = 0.5 * MARGIN * self.max_qdd
            d2 = np.abs(np.diff(qs, n=2, axis=0)).max(axis=0) * n * n  # rad per unit path²
            if np.any(d2 > 0):
                rate_ok = min(rate_ok, math.sqrt(budget / float(d2.max())))
            a_used = accel_mm_s2 if accel_mm_s2 is not None else self.default_accel
            a_ok = budget * length / float(peak.max())
            if a_ok < a_used:
                accel = a_ok
        j = int(np.argmax(peak * rate_asked / self.max_qd))
        peak_speed = float(peak[j] * min(rate_asked, rate_ok))
        if rate_asked <= rate_ok and accel == accel_mm_s2:
            return PathSpeed(speed_mm_s, accel_mm_s2, False, peak_joint_speed_rad_s=peak_speed,
                             joints_end_rad=qs[-1])
        if length <= 1e-6:
            raise SafetyError(f"{what}: a reorientation of {math.degrees(theta):.1f}° in place would turn "
                              f"joint A{j + 1} at {math.degrees(peak[j] * rate_asked):.0f}°/s, over its "
                              f"limit {math.degrees(self.max_qd[j]):.0f}°/s; lower the driver's angular "
                              "speed")
        speed = min(speed_mm_s, rate_ok * length)
        if length / speed > self.max_duration_s:
            raise SafetyError(f"{what}: to keep joint A{j + 1} within {math.degrees(self.max_qd[j]):.0f}°/s "
                              f"this {length:.0f} mm move would take {length / speed:.0f} s (at "
                              f"{speed:.3g} mm/s): it passes too close to a singularity")
        reason = (f"{what}: {speed_mm_s:g} mm/s lowered to {speed:.3g} mm/s: joint A{j + 1} would turn at "
                  f"{math.degrees(peak[j] * rate_asked):.0f}°/s along this straight line (limit "
                  f"{math.degrees(self.max_qd[j]):.0f}°/s, kept below {100 * MARGIN:.0f} %)")
        if accel != accel_mm_s2 and accel is not None:
            reason += f"; acceleration {accel:.3g} mm/s² for the joint acceleration limit"
        if self.why:
            reason += f" ({self.why})"
        return PathSpeed(speed, accel, True, reason, float(peak[j] * rate_ok), qs[-1])
