"""Motion of the mock UR controller: trapezoidal velocity profiles along a path parameter.

URScript's ``movej`` and ``movel`` move along a path with a trapezoidal speed profile
(accelerate at ``a``, cruise at ``v``, decelerate at ``a``; a triangle when the path is short):
for ``movej`` the path is the joint-space line and the leading joint runs the profile (rad/s,
rad/s²), the others follow in proportion; for ``movel`` the TCP moves on a straight line and its
orientation is interpolated along the same parameter (m/s, m/s²). The mock measures a ``movel``
path as max(translation in m, rotation in rad × :data:`ROTATION_LEVER_M`), so a pure rotation
turns at ``v / ROTATION_LEVER_M`` rad/s; that is this mock's model, not UR's specification.
``stopl`` / ``stopj`` and a protective stop decelerate along the path to rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from robcal.geometry import Pose, exp_so3, log_so3

#: a movel's rotation counts as a path of this many metres per radian (mock model)
ROTATION_LEVER_M = 0.1
#: the spacing of a linear move's joint grid along its path (mm, or mm of ROTATION_LEVER_M)
GRID_STEP_MM = 10.0


@dataclass
class _Phase:
    t0: float
    d0: float
    v0: float
    acc: float
    dur: float


class Profile:
    """Distance along a path of ``length`` as a function of time since its start."""

    def __init__(self, length: float, v: float, a: float) -> None:
        if not (v > 0 and a > 0 and math.isfinite(v) and math.isfinite(a)):
            raise ValueError(f"speed and acceleration must be positive (v={v!r}, a={a!r})")
        self.length = max(0.0, float(length))
        d = self.length
        t_acc = v / a
        if a * t_acc * t_acc >= d:  # triangle: never reaches v
            t_acc = math.sqrt(d / a) if d > 0 else 0.0
            v_peak = a * t_acc
            t_cruise = 0.0
        else:
            v_peak = v
            t_cruise = (d - a * t_acc * t_acc) / v
        d_acc = 0.5 * a * t_acc * t_acc
        self.phases = [
            _Phase(0.0, 0.0, 0.0, a, t_acc),
            _Phase(t_acc, d_acc, v_peak, 0.0, t_cruise),
            _Phase(t_acc + t_cruise, d_acc + v_peak * t_cruise, v_peak, -a, t_acc),
        ]
        self.duration = 2.0 * t_acc + t_cruise

    def at(self, t: float) -> tuple[float, float]:
        """(distance, speed) at ``t`` seconds after the start."""
        if t <= 0:
            return 0.0, 0.0
        for ph in self.phases:
            if t < ph.t0 + ph.dur:
                dt = t - ph.t0
                d = ph.d0 + ph.v0 * dt + 0.5 * ph.acc * dt * dt
                return min(d, self.length), max(0.0, ph.v0 + ph.acc * dt)
        return self.length, 0.0

    def stop(self, t: float, decel: float) -> None:
        """From ``t`` on, decelerate at ``decel`` to rest (the path ends where it stops)."""
        d, v = self.at(t)
        decel = max(float(decel), 1e-9)
        t_stop = v / decel
        self.phases = [ph for ph in self.phases if ph.t0 + ph.dur <= t]
        self.phases.append(_Phase(t, d, v, -decel, t_stop))
        self.length = min(self.length, d + 0.5 * v * t_stop)
        self.duration = t + t_stop


class Move:
    """One movej/movel in progress (units: rad, m)."""

    def __init__(self, kind: str, q0: NDArray[np.float64], profile: Profile, *,
                 q1: NDArray[np.float64] | None = None, p0: Pose | None = None,
                 p1: Pose | None = None, is_async: bool) -> None:
        self.kind = kind  # "joint" | "linear"
        self.q0 = q0
        self.q1 = q1
        self.p0 = p0
        self.p1 = p1
        self.profile = profile
        self.t = 0.0
        self.is_async = is_async
        if kind == "linear":
            assert p0 is not None and p1 is not None
            self.dp = p1.translation_mm - p0.translation_mm
            self.dr = log_so3(p0.rotation.T @ p1.rotation)

        self.full = profile.length  # the planned path; a stop ends it earlier
        #: a linear move's joints on a fixed grid of the path parameter, s = k / grid_n, each
        #: solved from the one before (the controller extends it as the move advances): the
        #: IK at any s is seeded from the grid, so the branch the arm follows does not depend on
        #: the ticks the wall clock cut the move into
        self.grid_n = max(1, math.ceil(profile.length * 1000.0 / GRID_STEP_MM))
        self.grid_q: list[NDArray[np.float64]] = [np.array(q0)]

    @property
    def done(self) -> bool:
        return self.t >= self.profile.duration

    def tcp_at(self, s: float) -> Pose:
        assert self.p0 is not None
        return Pose(self.p0.rotation @ exp_so3(s * self.dr), self.p0.translation_mm + s * self.dp)

    def joints_at(self, s: float, kin: Any, flange_from_tcp: Pose) -> NDArray[np.float64]:
        """A linear move's joints at path parameter ``s``: the grid extended up to ``s`` (each
        point solved by ``kin.ik`` from the one before), then ``s`` solved from the grid point
        at or below it; on a grid point, that point. ``flange_from_tcp``: the inverse TCP offset."""
        n = self.grid_n
        k = min(n, math.floor(s * n))
        while len(self.grid_q) <= k:
            j = len(self.grid_q)
            self.grid_q.append(kin.ik(self.tcp_at(j / n) @ flange_from_tcp, self.grid_q[-1]))
        if s * n == k:
            return np.array(self.grid_q[k])
        return kin.ik(self.tcp_at(s) @ flange_from_tcp, self.grid_q[k])
