"""The order the targets of a phase are visited in: a short tour in joint space.

Where the robot moves between calibration poses along joint paths (robcal.drivers.joint_path),
the time between two targets is the duration of that path: the joint that has the farthest to
turn for its limits sets it, not the flange's distance. :func:`joint_time_tour` orders a phase's
targets to make the sum short: nearest neighbour from the phase's start (where the robot comes
from), then 2-opt (reverse any stretch of the tour that shortens it) until no reversal helps;
with an ``end`` (where the robot goes next, e.g. home after the verification points) that last
leg counts too. The order changes nothing the solver sees but the sequence: each target keeps
its index and label (``tcp[3]`` stays the fourth TCP pose of the config).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from typing import Any

import numpy as np

from robcal.drivers.joint_path import JointLimits, joint_path_limits, path_duration
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import UnreachableError
from robcal.geometry import Pose
from robcal.kinematics import Kinematics

#: ``tour(poses, start, end)`` → the visiting order (indices into ``poses``).
Tour = Callable[[list[Pose], Pose, Pose | None], list[int]]


def joint_time_tour(kin: Any, limits: JointLimits) -> Tour:
    """A :data:`Tour` by joint-path duration for the arm ``kin`` at ``limits``."""

    def tour(poses: list[Pose], start: Pose, end: Pose | None) -> list[int]:
        n = len(poses)
        if n < 3:
            return list(range(n))
        try:
            q0 = kin.ik(start, kin.home_joints_rad)
            qs = [kin.ik(p, q0) for p in poses]
            qe = None if end is None else kin.ik(end, q0)
        except UnreachableError:
            return list(range(n))  # the pre-flight says which target and why
        d = np.array([[path_duration(a, b, limits) for b in qs] for a in qs])
        first = np.array([path_duration(q0, b, limits) for b in qs])
        last = np.zeros(n) if qe is None else np.array([path_duration(a, qe, limits) for a in qs])
        return order(d, first, last)

    return tour


def tour_of(kin: Kinematics | None, safety: SafetyEnvelope,
            joint_paths: tuple[float, float, float | None] | None) -> Tour | None:
    """The visiting order of the targets (:func:`joint_time_tour`) for the nominal arm ``kin``
    taking joint paths with ``joint_paths`` (robcal.procedure.run.session.probe_drivers)
    within ``safety``; None (the configured order) without an arm or joint paths."""
    if kin is None or joint_paths is None:
        return None
    return joint_time_tour(kin, joint_path_limits(kin, safety, *joint_paths))


def order(d: np.ndarray, first: np.ndarray, last: np.ndarray) -> list[int]:
    """An open tour through every node: ``d[i, j]`` the cost from i to j, ``first[j]`` from the
    start to j, ``last[i]`` from i to the end. Nearest neighbour, then 2-opt."""
    n = len(first)

    def cost(o: list[int]) -> float:
        return float(first[o[0]] + sum(d[a, b] for a, b in itertools.pairwise(o)) + last[o[-1]])

    left = set(range(n))
    o: list[int] = []
    while left:
        k = min(left, key=lambda j: (first[j] if not o else d[o[-1], j], j))
        o.append(k)
        left.remove(k)
    best = cost(o)
    improved = True
    while improved:
        improved = False
        for i in range(n - 1):
            for j in range(i + 1, n):
                cand = o[:i] + o[i:j + 1][::-1] + o[j + 1:]
                c = cost(cand)
                if c < best - 1e-9:
                    o, best, improved = cand, c, True
    return o
