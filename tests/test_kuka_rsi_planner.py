"""RSI motion planning without a socket: paths, limits, stops from any state."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robcal.drivers.kuka_rsi import planner
from robcal.drivers.kuka_rsi.planner import PathLimits
from robcal.drivers.kuka_rsi.trajectory import Stopper
from robcal.errors import SafetyError
from robcal.geometry import Pose

DT = 0.004


def _start() -> Pose:
    return Pose.from_kuka(1000.0, 0.0, 1200.0, 180.0, 60.0, 180.0)


def test_a_linear_move_keeps_every_limit_and_ends_on_the_target():
    start = _start()
    target = Pose.from_kuka(1100.0, 50.0, 1150.0, 175.0, 62.0, 178.0)
    lim = PathLimits(speed=(200.0, math.radians(30.0)), accel=(2000.0, math.radians(300.0)),
                     jerk=(20000.0, math.radians(3000.0)))
    states = planner.linear_states(start, np.zeros(6), target, lim, DT)
    assert np.allclose(states[-1], planner.cartesian_state(start, target), atol=1e-12)
    p = np.vstack([np.zeros(3), states[:, :3]])
    v = np.linalg.norm(np.diff(p, axis=0), axis=1) / DT
    a = np.linalg.norm(np.diff(p, 2, axis=0), axis=1) / DT**2
    assert v.max() <= 200.0 * (1 + 1e-9)
    assert v.max() > 0.99 * 200.0  # it does reach the speed it was given
    assert a.max() <= 2000.0 * 1.01
    # every sample on the straight line between start and target
    d = states[:, :3] / np.linalg.norm(states[-1, :3])
    u = states[-1, :3] / np.linalg.norm(states[-1, :3])
    assert np.abs(d - (d @ u)[:, None] * u[None, :]).max() < 1e-9


def test_the_move_duration_follows_the_speed_it_is_timed_to():
    start = _start()
    target = Pose.from_kuka(1300.0, 0.0, 1200.0, 180.0, 60.0, 180.0)  # 300 mm, no rotation
    slow = PathLimits(speed=(50.0, 1.0), accel=(2000.0, 5.0), jerk=(20000.0, 50.0))
    fast = PathLimits(speed=(400.0, 1.0), accel=(2000.0, 5.0), jerk=(20000.0, 50.0))
    n_slow = planner.linear_states(start, np.zeros(6), target, slow, DT).shape[0]
    n_fast = planner.linear_states(start, np.zeros(6), target, fast, DT).shape[0]
    # rest to rest, double S worked out by hand: T = L/v + t_a with t_a = v/a + a/j when v·j >= a²
    # (400 mm/s: 0.2 + 0.1 s), else 2·sqrt(v/j) (50 mm/s: a is never reached, 0.1 s)
    assert abs(n_slow * DT - (300.0 / 50.0 + 2.0 * math.sqrt(50.0 / 20000.0))) <= DT
    assert abs(n_fast * DT - (300.0 / 400.0 + 400.0 / 2000.0 + 2000.0 / 20000.0)) <= DT


def test_correction_limits_refuse_before_anything_moves():
    with pytest.raises(SafetyError, match="corr_limit_mm"):
        planner.check_cart_limits(np.array([600.0, 0, 0, 0, 0, 0]), 500.0, 30.0)
    with pytest.raises(SafetyError, match="corr_limit_deg"):
        planner.check_cart_limits(np.array([0, 0, 0, math.radians(31.0), 0, 0]), 500.0, 30.0)
    with pytest.raises(SafetyError, match="A3"):
        planner.check_axis_limits(np.radians([0, 0, 91.0, 0, 0, 0]), 90.0)


def test_kuka_rows_round_trip_and_match_the_documented_convention():
    rv = np.array([0.1, -0.2, 0.3])
    row = planner.to_kuka_rows(np.concatenate([[1.0, 2.0, 3.0], rv]), "cartesian")[0]
    # R = Rz(A)·Ry(B)·Rx(C), worked out with plain matrices
    a, b, c = np.radians(row[3:])
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rx = np.array([[1, 0, 0], [0, np.cos(c), -np.sin(c)], [0, np.sin(c), np.cos(c)]])
    th = np.linalg.norm(rv)
    k = rv / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    r = np.eye(3) + np.sin(th) * kx + (1 - np.cos(th)) * kx @ kx  # Rodrigues
    assert np.allclose(rz @ ry @ rx, r, atol=1e-12)
    assert np.allclose(planner.state_of_kuka_row(row), [1.0, 2.0, 3.0, *rv], atol=1e-12)


def _accels(p0, v0, a0, rows, dt):
    pre = np.array([p0 - 2 * v0 * dt + 2 * a0 * dt * dt, p0 - v0 * dt + 0.5 * a0 * dt * dt, p0])
    x = np.concatenate([pre, rows])
    return np.diff(x, 2) / dt**2


@pytest.mark.parametrize(("v0", "a0"), [(200.0, 0.0), (200.0, 3000.0), (150.0, -3000.0),
                                        (200.0000000000003, 0.0)])
def test_a_stop_from_any_state_keeps_acceleration_and_jerk_limits(v0, a0):
    """Mid-acceleration, mid-deceleration, at cruise, and the boundary case v0 = a²/j to the
    last bit (where ruckig 0.19 raises; the stopper retries)."""
    st = Stopper(np.array([2000.0]), np.array([20000.0]))
    # the limits here are 2000 / 20000; a0 beyond them is clipped
    a0c = float(np.clip(a0, -2000.0, 2000.0))
    rows = st.rows(np.zeros(1), np.array([v0]), np.array([a0c]), DT)[:, 0]
    acc = _accels(0.0, v0, a0c, rows, DT)
    assert np.abs(acc).max() <= 2000.0 * 1.02
    assert np.abs(np.diff(acc)).max() / DT <= 20000.0 * 1.05  # jerk-limited, from the first cycle
    steps = np.diff(np.concatenate([[0.0], rows]))
    assert steps[-1] == pytest.approx(0.0, abs=0.01) and np.all(steps >= -1e-9)  # rests, no backing up
