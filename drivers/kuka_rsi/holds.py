"""How fast an axis may turn so that held RSI cycles stay within the drives' tolerance.

A late or lost reply makes the controller hold the last correction (``HOLDON="1"``): for that
cycle the commanded axis stands still while the axis, moving at v, can only brake at its
acceleration limit a. After k held cycles of length dt the axis runs ahead of the command by

    e_k = k·v·dt − k(k+1)/2 · a·dt²        (while it is still braking, v > k·a·dt)

and when the command goes on (the driver continues from the held sample, docs/kuka-rsi.md) the
axis, slowed or stopped, falls behind a command that is back at v and catches up at a. Long
holds stop the axis (ahead by about its braking distance v²/2a), and the restart costs about the
same behind. The drives fault when the error passes their tolerance e_max (the mock controller:
"1073 Command gear torque", 0.5° with a = 1000°/s²).

:func:`hold_safe_joint_speed` finds the largest axis speed at which every hold of 1…k cycles, at
cruise or while the command accelerates at ``accel`` (any phase), keeps the error within e_max,
by running that servo model (rate- and acceleration-limited, aiming at the command each cycle:
the model docs/kuka-rsi.md states) for a grid of speeds at once. With the mock's drives at a
12 ms cycle: 53.6°/s for one held cycle, 38.8°/s for two, 36.0°/s for three and 27.4°/s for
four or more (the axis then stops within the tolerance and restarts within it: no hold of any
length faults). The RSI driver caps the joint speed and acceleration of every plan with it
(:meth:`KukaRsiRobot.hold_limits`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

#: speeds tried (rad/s): 0.2°/s steps up to 200°/s (an RSI plan above that is capped there)
_SPEED_STEP_RAD_S = math.radians(0.2)
_SPEED_MAX_RAD_S = math.radians(200.0)
#: cycles simulated after a hold ends (the catch-up)
_RECOVERY_CYCLES = 60


@dataclass(frozen=True)
class HoldLimits:
    """Joint speed and acceleration (rad/s, rad/s²) at which ``held_cycles`` consecutive held
    cycles stay within the drives' tolerance; ``reason`` says from what."""

    joint_speed_rad_s: float
    joint_accel_rad_s2: float
    held_cycles: int
    reason: str


def _worst_error(v: np.ndarray, k: int, dt: float, brake: float, accel: float) -> np.ndarray:
    """The largest following error (rad) for each speed in ``v`` over holds of 1..k cycles that
    begin at cruise or at three points of the acceleration from rest to v at ``accel``."""
    worst = np.zeros_like(v)
    ramp = np.maximum(1, np.ceil(v / (accel * dt))).astype(int)  # cycles to reach v
    phases = [None, 0.25, 0.5, 0.75]
    for frac in phases:
        start = ramp + 1 if frac is None else np.maximum(1, np.round(frac * ramp)).astype(int)
        for j in range(1, k + 1):
            n = int(start.max()) + j + _RECOVERY_CYCLES
            q_cmd = np.zeros_like(v)
            v_cmd = np.zeros_like(v)
            q_act = np.zeros_like(v)
            v_act = np.zeros_like(v)
            for c in range(1, n + 1):
                held = (c >= start) & (c < start + j)
                v_cmd = np.where(held, v_cmd, np.minimum(v_cmd + accel * dt, v))
                q_cmd = np.where(held, q_cmd, q_cmd + v_cmd * dt)
                v_des = (q_cmd - q_act) / dt
                v_act = np.clip(v_des, v_act - brake * dt, v_act + brake * dt)
                q_act = q_act + v_act * dt
                np.maximum(worst, np.abs(q_cmd - q_act), out=worst)
    return worst


@lru_cache(maxsize=32)
def hold_safe_joint_speed(cycle_s: float, held_cycles: int, tolerance_rad: float, brake_rad_s2: float,
                          accel_rad_s2: float) -> float:
    """The largest joint speed (rad/s) at which every hold of 1..``held_cycles`` cycles of
    ``cycle_s`` keeps the axis within ``tolerance_rad`` of the command, for an axis braking at
    ``brake_rad_s2`` and a command accelerating at up to ``accel_rad_s2``: every speed below it
    is safe too (the model rings, so safety is not monotonic in v above it)."""
    if held_cycles <= 0:
        return math.inf
    v = np.arange(1, int(_SPEED_MAX_RAD_S / _SPEED_STEP_RAD_S) + 1) * _SPEED_STEP_RAD_S
    bad = _worst_error(v, held_cycles, cycle_s, brake_rad_s2, accel_rad_s2) > tolerance_rad
    if not bad.any():
        return float(v[-1])
    first = int(np.argmax(bad))
    return float(v[first - 1]) if first > 0 else 0.0


def hold_limits(cycle_s: float, held_cycles: int, tolerance_deg: float, brake_deg_s2: float) -> HoldLimits:
    """The joint limits of every RSI plan: the command's joint acceleration at most half the
    drives' braking (the catch-up after a hold needs the other half), and the speed at which
    ``held_cycles`` consecutive held cycles are absorbed at that acceleration."""
    accel = 0.5 * math.radians(brake_deg_s2)
    speed = hold_safe_joint_speed(round(cycle_s, 9), int(held_cycles), math.radians(tolerance_deg),
                                  math.radians(brake_deg_s2), accel)
    reason = (f"up to {held_cycles} consecutive held RSI cycles of {cycle_s * 1000:g} ms stay within the "
              f"drives' {tolerance_deg:g}° following tolerance (braking at {brake_deg_s2:g}°/s²) at "
              f"≤ {math.degrees(speed):.1f}°/s and ≤ {math.degrees(accel):.0f}°/s² per axis")
    return HoldLimits(speed, accel, int(held_cycles), reason)


__all__ = ["HoldLimits", "hold_limits", "hold_safe_joint_speed"]
