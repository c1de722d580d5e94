"""Jerk-limited time scaling of a path and jerk-limited stops from any state, on ruckig.

A move follows a fixed geometric path ``p(s)``, ``s`` in [0, 1] (a straight line with a slerp
of the orientation for Cartesian moves, a straight line in joint space for axis moves); the
profile ``s(t)`` is ruckig's time-optimal jerk-limited profile from rest to rest, with the
limits on ``s`` the tightest of each path component's limit divided by its length (so every
component respects its own limit). A stop brings every component of a state moving with
velocity ``v0`` and acceleration ``a0`` to rest within its acceleration and jerk limits
(ruckig's velocity interface, target velocity 0), so a stop requested in the middle of an
acceleration phase has continuous acceleration.

Why ruckig (Berscheid & Kröger, *Jerk-limited Real-time Trajectory Generation with Arbitrary
Target States*, RSS 2021) and not the hand-written double-S profile robcal had before: the same
rest-to-rest profile (identical durations and samples to 1e-13 mm), 500× faster to plan, and it
starts from any (position, velocity, acceleration), which the stop after a fault and a stop
during an acceleration phase need. The measurements are in docs/kuka-rsi.md (bench/rsi_trajectory.py).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from ruckig import ControlInterface, InputParameter, Result, Ruckig, RuckigError, Synchronization, Trajectory

FloatArray = NDArray[np.float64]

# ruckig 0.19 fails on some exact boundary cases (e.g. v0 = a_max²/j_max to the last bit, found
# by the stop tests): such inputs are retried with limits a hair tighter, then fall back.
_RETRY_SCALES = (1.0, 1.0 - 1e-6, 1.0 - 1e-4)


def _calculate(otg: Ruckig, inp: InputParameter, traj: Trajectory, acc: list[float],
               jerk: list[float]) -> bool:
    for scale in _RETRY_SCALES:
        inp.max_acceleration = [x * scale for x in acc]
        inp.max_jerk = [x * scale for x in jerk]
        try:
            if otg.calculate(inp, traj) in (Result.Working, Result.Finished):
                return True
        except RuckigError:
            pass
    return False


class Profile:
    """``s(t)`` for s: 0 → 1 from rest to rest (ruckig, one degree of freedom)."""

    def __init__(self, v: float, a: float, j: float) -> None:
        if not all(x > 0 and math.isfinite(x) for x in (v, a, j)):
            raise ValueError(f"bad profile limits: v {v}, a {a}, j {j}")
        inp = InputParameter(1)
        inp.current_position = [0.0]
        inp.target_position = [1.0]
        inp.max_velocity = [v]
        self._traj = Trajectory(1)
        if not _calculate(Ruckig(1), inp, self._traj, [a], [j]):
            raise ValueError(f"ruckig could not plan the profile (v {v}, a {a}, j {j})")
        self.duration = float(self._traj.duration)

    def sample(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """``(s, ds/dt, d²s/dt²)`` at times ``t`` (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        out = np.empty((3, t.size))
        at = self._traj.at_time
        for k, tk in enumerate(t.tolist()):
            p, v, a = at(tk)
            out[0, k], out[1, k], out[2, k] = p[0], v[0], a[0]
        return out[0], out[1], out[2]


class _Rest(Profile):
    def __init__(self) -> None:
        self.duration = 0.0

    def sample(self, t: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        z = np.zeros_like(np.asarray(t, dtype=np.float64))
        return z, z, z


def sample_times(duration_s: float, dt_s: float) -> FloatArray:
    """Cycle times ``dt, 2·dt, ...`` up to and including the first one at or after the end."""
    n = max(1, math.ceil(duration_s / dt_s - 1e-9))
    return np.arange(1, n + 1, dtype=np.float64) * dt_s


def unit_profile(lengths: FloatArray, v: FloatArray, a: FloatArray, j: FloatArray) -> Profile:
    """The profile of ``s`` in [0, 1] for path components of the given lengths and limits.

    ``lengths[i]`` is the distance component i covers for s: 0 → 1 (mm, rad...), and v/a/j its
    limits in the same unit per second; components with zero length impose nothing.
    """
    lengths = np.abs(np.asarray(lengths, dtype=np.float64))
    active = lengths > 1e-12
    if not active.any():
        return _Rest()
    vs = float(np.min(np.asarray(v, dtype=np.float64)[active] / lengths[active]))
    as_ = float(np.min(np.asarray(a, dtype=np.float64)[active] / lengths[active]))
    js = float(np.min(np.asarray(j, dtype=np.float64)[active] / lengths[active]))
    return Profile(vs, as_, js)


class Stopper:
    """Jerk-limited stops of a k-component state (one ruckig instance, reused: no allocation
    per stop). Limits per component and second; the components stop together (time
    synchronisation), so a straight-line motion stays close to its line."""

    def __init__(self, accel: FloatArray, jerk: FloatArray) -> None:
        self.k = len(accel)
        self._otg = Ruckig(self.k)
        inp = InputParameter(self.k)
        inp.control_interface = ControlInterface.Velocity
        inp.synchronization = Synchronization.Time
        inp.max_velocity = [1e9] * self.k
        self._acc = [float(x) for x in accel]
        self._jerk = [float(x) for x in jerk]
        inp.target_velocity = [0.0] * self.k
        inp.target_acceleration = [0.0] * self.k
        self._inp = inp
        self._traj = Trajectory(self.k)
        self._accel = np.asarray(accel, dtype=np.float64)

    def rows(self, p0: FloatArray, v0: FloatArray, a0: FloatArray, dt: float) -> FloatArray:
        """Positions at ``dt, 2·dt, ...`` until rest (the last row is the rest point)."""
        inp = self._inp
        inp.current_position = [float(x) for x in p0]
        inp.current_velocity = [float(x) for x in v0]
        # an acceleration estimate beyond the limit (a held cycle) is clipped: ruckig then
        # brakes from the limit instead of refusing
        inp.current_acceleration = [float(x) for x in np.clip(a0, -self._accel, self._accel)]
        if not _calculate(self._otg, inp, self._traj, self._acc, self._jerk):
            return self._fallback(np.asarray(p0, dtype=np.float64), np.asarray(v0, dtype=np.float64), dt)
        at = self._traj.at_time
        times = sample_times(float(self._traj.duration), dt)
        return np.array([at(float(t))[0] for t in times], dtype=np.float64)

    def _fallback(self, p0: FloatArray, v0: FloatArray, dt: float) -> FloatArray:
        """Should ruckig refuse: velocity ramps down as ``v0·(1 − 3u² + 2u³)`` with the peak
        deceleration ``1.5·|v0|/T`` within each component's limit (acceleration-limited)."""
        t_need = float(np.max(1.5 * np.abs(v0) / self._accel))
        if t_need < dt:
            return p0[None, :] + v0[None, :] * dt * 0.5
        u = np.clip(sample_times(t_need, dt) / t_need, 0.0, 1.0)
        w = t_need * (u - u**3 + 0.5 * u**4)
        return p0[None, :] + w[:, None] * v0[None, :]
