"""Jerk-limited rest-to-rest time scaling (double-S / 7-segment profile) and move sampling.

A move follows a fixed geometric path ``p(s)``, ``s`` in [0, 1] (a straight line with a slerp
of the orientation for Cartesian moves, a straight line in joint space for axis moves); the
profile ``s(t)`` has bounded velocity, acceleration and jerk, starts and ends at rest with zero
acceleration. The limits on ``s`` are the tightest of each path component's limit divided by
its length, so every component respects its own limit.

Pure numpy, no I/O. Reference: Biagiotti & Melchiorri, *Trajectory Planning for Automatic
Machines and Robots* (2008), §3.4 (double S with v0 = v1 = 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class SCurve:
    """Rest-to-rest double-S profile over ``distance`` with limits ``v``, ``a``, ``j``.

    ``tj``: duration of each jerk phase, ``ta``: acceleration phase (including its two jerk
    phases), ``tv``: constant-velocity phase. Total duration ``2·ta + tv``.
    """

    distance: float
    v: float
    a: float
    j: float
    tj: float
    ta: float
    tv: float

    @property
    def duration(self) -> float:
        return 2.0 * self.ta + self.tv

    @staticmethod
    def plan(distance: float, v_max: float, a_max: float, j_max: float) -> SCurve:
        if distance < 0 or not all(x > 0 and math.isfinite(x) for x in (v_max, a_max, j_max)):
            raise ValueError(f"bad profile: distance {distance}, v {v_max}, a {a_max}, j {j_max}")
        if distance == 0:
            return SCurve(0.0, v_max, a_max, j_max, 0.0, 0.0, 0.0)
        # Acceleration phase reaching v_max.
        if v_max * j_max >= a_max * a_max:
            tj = a_max / j_max
            ta = tj + v_max / a_max
        else:
            tj = math.sqrt(v_max / j_max)
            ta = 2.0 * tj
        tv = distance / v_max - ta
        if tv >= 0:
            return SCurve(distance, v_max, a_max, j_max, tj, ta, tv)
        # No cruise: v_max is not reached.
        tj = a_max / j_max
        delta = a_max**4 / j_max**2 + 4.0 * a_max * distance
        ta = (a_max * a_max / j_max + math.sqrt(delta)) / (2.0 * a_max)
        if ta < 2.0 * tj:  # a_max not reached either: pure jerk phases
            tj = (distance / (2.0 * j_max)) ** (1.0 / 3.0)
            ta = 2.0 * tj
        return SCurve(distance, v_max, a_max, j_max, tj, ta, 0.0)

    def _accel_half(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """Position, velocity, acceleration of the acceleration phase at 0 <= t <= ta."""
        j, tj, ta = self.j, self.tj, self.ta
        alim = j * tj
        p = np.empty_like(t)
        v = np.empty_like(t)
        acc = np.empty_like(t)
        m1 = t < tj
        m3 = t >= ta - tj
        m2 = ~m1 & ~m3
        t1 = t[m1]
        p[m1], v[m1], acc[m1] = j * t1**3 / 6.0, j * t1**2 / 2.0, j * t1
        t2 = t[m2]
        p[m2] = alim / 6.0 * (3.0 * t2**2 - 3.0 * tj * t2 + tj * tj)
        v[m2] = alim * (t2 - tj / 2.0)
        acc[m2] = alim
        vlim = alim * (ta - tj)
        t3 = ta - t[m3]
        p[m3] = vlim * ta / 2.0 - vlim * t3 + j * t3**3 / 6.0
        v[m3] = vlim - j * t3**2 / 2.0
        acc[m3] = j * t3
        return p, v, acc

    def sample(self, t: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """``(s, ds/dt, d²s/dt²)`` at times ``t`` (clipped to [0, duration])."""
        t = np.clip(np.asarray(t, dtype=np.float64), 0.0, self.duration)
        if self.distance == 0:
            z = np.zeros_like(t)
            return z, z, z
        ta, tv = self.ta, self.tv
        vlim = self.j * self.tj * (ta - self.tj)
        s = np.empty_like(t)
        v = np.empty_like(t)
        acc = np.empty_like(t)
        ma = t < ta
        md = t > ta + tv
        mc = ~ma & ~md
        s[ma], v[ma], acc[ma] = self._accel_half(t[ma])
        pa = vlim * ta / 2.0
        s[mc] = pa + vlim * (t[mc] - ta)
        v[mc] = vlim
        acc[mc] = 0.0
        pd, vd, ad = self._accel_half(self.duration - t[md])
        s[md] = self.distance - pd
        v[md] = vd
        acc[md] = -ad
        return s, v, acc


def sample_times(duration_s: float, dt_s: float) -> NDArray[np.float64]:
    """Cycle times ``dt, 2·dt, ...`` up to and including the first one at or after the end."""
    n = max(1, math.ceil(duration_s / dt_s - 1e-9))
    return np.arange(1, n + 1, dtype=np.float64) * dt_s


def unit_profile(lengths: NDArray[np.float64], v: NDArray[np.float64], a: NDArray[np.float64],
                 j: NDArray[np.float64]) -> SCurve:
    """The profile of ``s`` in [0, 1] for path components of the given lengths and limits.

    ``lengths[i]`` is the distance component i covers for s: 0 → 1 (mm, rad...), and v/a/j its
    limits in the same unit per second; components with zero length impose nothing.
    """
    lengths = np.abs(np.asarray(lengths, dtype=np.float64))
    active = lengths > 1e-12
    if not active.any():
        return SCurve.plan(0.0, 1.0, 1.0, 1.0)
    vs = float(np.min(np.asarray(v)[active] / lengths[active]))
    as_ = float(np.min(np.asarray(a)[active] / lengths[active]))
    js = float(np.min(np.asarray(j)[active] / lengths[active]))
    return SCurve.plan(1.0, vs, as_, js)


def smooth_stop(c0: NDArray[np.float64], v0: NDArray[np.float64], a_max: NDArray[np.float64],
                dt_s: float) -> NDArray[np.float64]:
    """Samples bringing a point moving at ``v0`` (per second) from ``c0`` to rest.

    Velocity ramps down as ``v0·(1 − 3u² + 2u³)``, ``u = t/T`` (continuous velocity and
    acceleration, peak deceleration ``1.5·|v0|/T``), with ``T`` so that no component exceeds its
    ``a_max``. Returns an (n, k) array; the last row is the rest point.
    """
    c0 = np.asarray(c0, dtype=np.float64)
    v0 = np.asarray(v0, dtype=np.float64)
    t_need = float(np.max(1.5 * np.abs(v0) / np.asarray(a_max, dtype=np.float64)))
    if t_need < dt_s:
        return c0[None, :] + v0[None, :] * dt_s * 0.5
    t = sample_times(t_need, dt_s)
    u = np.clip(t / t_need, 0.0, 1.0)
    w = t_need * (u - u**3 + 0.5 * u**4)
    return c0[None, :] + w[:, None] * v0[None, :]
