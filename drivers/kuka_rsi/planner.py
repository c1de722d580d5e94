"""Motion planning for RSI: targets → per-cycle correction states → reply bodies. No sockets.

The *correction state* of a cycle is a 6-vector in robcal units:

- Cartesian (``RKorr``, POSCORR in Base, ``#ABSOLUTE``): ``(dx, dy, dz)`` mm from the flange
  position at RSI start and the rotation vector (rad) of ``R_corr`` with commanded orientation
  ``R_corr · R_start``;
- joint (``AKorr``): the axis offsets (rad) from the axes at RSI start.

A move is a fixed geometric path (a straight line with a slerp of the orientation, or a straight
line in joint space) timed by a jerk-limited profile of the path parameter. The limits are
explicit parameters (:class:`PathLimits`): speed, acceleration and jerk of each path component,
so that a caller (the pre-flight, a joint-speed check) can time the same path without a robot.
:func:`to_kuka_rows` converts states to the wire's KUKA units (mm, degrees A-B-C) in one place;
the loop process only formats those rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.kuka_rsi.trajectory import sample_times, unit_profile
from robcal.errors import SafetyError
from robcal.geometry import (
    Pose,
    exp_so3,
    kuka_abc_deg_to_matrix_many,
    log_so3,
    matrix_to_kuka_abc_deg_many,
)

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class PathLimits:
    """Limits of a path's components, per second: ``speed``, ``accel``, ``jerk`` (same length,
    one entry per component: [linear mm, angular rad] for a Cartesian line, one per axis (rad)
    for a joint move)."""

    speed: tuple[float, ...]
    accel: tuple[float, ...]
    jerk: tuple[float, ...]


def to_kuka_rows(states: FloatArray, correction: str) -> FloatArray:
    """Correction states → KUKA units per row: X Y Z mm, A B C deg (``R = Rz(A)·Ry(B)·Rx(C)``,
    intrinsic Z-Y'-X''), or A1..A6 deg."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float64))
    if correction == "cartesian":
        abc = matrix_to_kuka_abc_deg_many(exp_so3(states[:, 3:]))
        return np.concatenate([states[:, :3], abc], axis=1)
    return np.degrees(states)


def korr_kwargs(state: FloatArray, correction: str) -> dict[str, tuple[float, ...]]:
    """The ``rkorr=`` / ``akorr=`` argument of :meth:`ReplyTemplate.body` for one state."""
    row = tuple(float(v) for v in to_kuka_rows(state, correction)[0])
    return {"rkorr": row} if correction == "cartesian" else {"akorr": row}


def cartesian_state(start: Pose, pose: Pose) -> FloatArray:
    """The absolute Cartesian correction that commands ``pose`` (``base_from_flange``)."""
    d = pose.translation_mm - start.translation_mm
    r_corr = pose.rotation @ start.rotation.T
    return np.concatenate([d, log_so3(r_corr)])


def check_cart_limits(state: FloatArray, corr_limit_mm: float, corr_limit_deg: float) -> None:
    d = state[:3]
    ang = float(np.degrees(np.linalg.norm(state[3:])))
    if np.any(np.abs(d) > corr_limit_mm + 1e-9) or ang > corr_limit_deg + 1e-9:
        raise SafetyError(
            f"kuka-rsi: the target needs a correction of ({d[0]:.1f}, {d[1]:.1f}, {d[2]:.1f}) mm "
            f"and {ang:.2f}° from the pose at RSI start, beyond corr_limit_mm = "
            f"{corr_limit_mm:g} per axis / corr_limit_deg = {corr_limit_deg:g}; move the "
            "robot there with a KRL motion first (BCO) or open the POSCORR limits")


def check_axis_limits(state: FloatArray, axis_corr_limit_deg: float) -> None:
    lim = math.radians(axis_corr_limit_deg)
    if np.any(np.abs(state) > lim + 1e-12):
        i = int(np.argmax(np.abs(state)))
        raise SafetyError(f"kuka-rsi: A{i + 1} would need an axis correction of "
                          f"{math.degrees(state[i]):.2f}° from its position at RSI start, beyond "
                          f"axis_corr_limit_deg = {axis_corr_limit_deg:g}")


def linear_states(start: Pose, s0: FloatArray, target: Pose, limits: PathLimits,
                  dt: float) -> FloatArray:
    """Cycle states of a straight line (slerp of the orientation) from correction ``s0`` to
    ``target``; limits are [linear mm, angular rad] per second."""
    s1 = cartesian_state(start, target)
    r0 = exp_so3(s0[3:]) @ start.rotation  # commanded orientation now
    dr = log_so3(r0.T @ target.rotation)  # body-frame rotation of the move
    lengths = np.array([float(np.linalg.norm(s1[:3] - s0[:3])), float(np.linalg.norm(dr))])
    prof = unit_profile(lengths, np.array(limits.speed), np.array(limits.accel),
                        np.array(limits.jerk))
    s, _, _ = prof.sample(sample_times(prof.duration, dt))
    s[-1] = 1.0
    states = np.empty((s.size, 6))
    states[:, :3] = s0[:3] + s[:, None] * (s1[:3] - s0[:3])
    r = r0[None] @ exp_so3(s[:, None] * dr[None, :]) @ start.rotation.T
    states[:, 3:] = log_so3(r)
    states[-1] = s1
    return states


def joint_states(s0: FloatArray, s1: FloatArray, limits: PathLimits, dt: float) -> FloatArray:
    """Cycle states of a straight line in joint space from ``s0`` to ``s1`` (rad offsets)."""
    prof = unit_profile(np.abs(s1 - s0), np.array(limits.speed), np.array(limits.accel),
                        np.array(limits.jerk))
    s, _, _ = prof.sample(sample_times(prof.duration, dt))
    s[-1] = 1.0
    return s0[None, :] + s[:, None] * (s1 - s0)[None, :]


def state_of_kuka_row(row: FloatArray) -> FloatArray:
    """The inverse of :func:`to_kuka_rows` for one Cartesian row (X Y Z mm, A B C deg)."""
    rv = log_so3(kuka_abc_deg_to_matrix_many(np.asarray(row[3:6], dtype=np.float64)))
    return np.concatenate([np.asarray(row[:3], dtype=np.float64), rv])
