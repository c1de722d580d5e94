"""robcal.geometry: vendor conventions and Pose, with round trips near the singularities."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from robcal.errors import SolverError
from robcal.geometry import (
    Pose,
    exp_so3,
    fanuc_wpr_deg_to_matrix,
    kuka_abc_deg_to_matrix,
    log_so3,
    matrix_to_fanuc_wpr_deg,
    matrix_to_kuka_abc_deg,
    matrix_to_quat_wxyz,
    matrix_to_rotvec,
    quat_wxyz_to_matrix,
    rotation_angle_rad,
    rotvec_to_matrix,
    skew,
)


def rz(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def ry(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def rx(a: float) -> np.ndarray:
    c, s = np.cos(np.radians(a)), np.sin(np.radians(a))
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


angles = st.floats(-180.0, 180.0, allow_nan=False)
near_lock = st.one_of(
    st.floats(89.0, 90.0), st.floats(-90.0, -89.0), st.floats(89.999999, 90.0), st.sampled_from([90.0, -90.0])
)
unit_axes = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 0.1)


def rand_rotation(seed: int) -> np.ndarray:
    m: np.ndarray = Rotation.random(random_state=seed).as_matrix()
    return m


# ---- definitions against hand-written elementary rotations ------------------------------------


def test_kuka_abc_is_rz_ry_rx() -> None:
    for a, b, c in [(10.0, 20.0, 30.0), (-170.0, 45.0, 100.0), (90.0, -89.0, -45.0)]:
        np.testing.assert_allclose(kuka_abc_deg_to_matrix(a, b, c), rz(a) @ ry(b) @ rx(c), atol=1e-12)


def test_fanuc_wpr_is_rz_r_ry_p_rx_w() -> None:
    for w, p, r in [(10.0, 20.0, 30.0), (179.0, -60.0, -120.0)]:
        np.testing.assert_allclose(fanuc_wpr_deg_to_matrix(w, p, r), rz(r) @ ry(p) @ rx(w), atol=1e-12)


def test_quaternion_convention_is_wxyz() -> None:
    # 90° about z: q = (cos45°, 0, 0, sin45°)
    q = np.array([np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)])
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), rz(90.0), atol=1e-12)
    np.testing.assert_allclose(matrix_to_quat_wxyz(rz(90.0)), q, atol=1e-12)
    # w ≥ 0 on output: -170° about z is (cos 85°, 0, 0, -sin 85°), not its negative
    np.testing.assert_allclose(matrix_to_quat_wxyz(rz(-170.0)),
                               [np.cos(np.radians(85.0)), 0.0, 0.0, -np.sin(np.radians(85.0))], atol=1e-12)


def test_ur_pose_units_and_rotvec() -> None:
    p = Pose.from_ur([0.1, -0.2, 0.3, 0.0, 0.0, np.pi / 2])
    np.testing.assert_allclose(p.translation_mm, [100.0, -200.0, 300.0])
    np.testing.assert_allclose(p.rotation, rz(90.0), atol=1e-12)
    np.testing.assert_allclose(p.to_ur(), [0.1, -0.2, 0.3, 0.0, 0.0, np.pi / 2], atol=1e-12)


def test_pose_direction_compose_inverse_apply() -> None:
    a_from_b = Pose(rz(30.0), np.array([10.0, 0.0, 0.0]))
    b_from_c = Pose(rx(40.0), np.array([0.0, 5.0, 0.0]))
    pc = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose((a_from_b @ b_from_c).apply(pc), a_from_b.apply(b_from_c.apply(pc)))
    np.testing.assert_allclose(a_from_b.inverse().apply(a_from_b.apply(pc)), pc, atol=1e-12)
    np.testing.assert_allclose(Pose.from_matrix(a_from_b.matrix).matrix, a_from_b.matrix)
    np.testing.assert_allclose(a_from_b.apply(np.stack([pc, pc])), np.stack([a_from_b.apply(pc)] * 2))


def test_invalid_input_raises() -> None:
    with pytest.raises(SolverError, match="unit norm"):
        quat_wxyz_to_matrix([1.0, 0.01, 0.0, 0.0])
    with pytest.raises(SolverError, match="unit norm"):
        quat_wxyz_to_matrix([np.nan, 0, 0, 0])
    with pytest.raises(SolverError, match="proper rotation"):
        Pose(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(SolverError, match="proper rotation"):
        Pose(np.eye(3) * 1.01)
    with pytest.raises(SolverError, match="non-finite"):
        Pose(np.eye(3), np.array([0.0, np.inf, 0.0]))
    with pytest.raises(SolverError, match="4×4"):
        Pose.from_matrix(np.eye(3))
    p = Pose()
    with pytest.raises(ValueError, match="read-only"):
        p.rotation[0, 0] = 2.0


def test_skew_exp_log() -> None:
    v = np.array([0.1, -0.2, 0.3])
    w = np.array([1.0, 2.0, -0.5])
    np.testing.assert_allclose(skew(v) @ w, np.cross(v, w))
    np.testing.assert_allclose(log_so3(exp_so3(v)), v, atol=1e-12)
    assert rotation_angle_rad(exp_so3(v)) == pytest.approx(np.linalg.norm(v))


# ---- round trips (hypothesis) -------------------------------------------------------------------


@settings(max_examples=200, deadline=None)
@given(a=angles, b=st.floats(-89.9, 89.9), c=angles)
def test_kuka_round_trip_generic(a: float, b: float, c: float) -> None:
    m = kuka_abc_deg_to_matrix(a, b, c)
    a2, b2, c2 = matrix_to_kuka_abc_deg(m)
    np.testing.assert_allclose(kuka_abc_deg_to_matrix(a2, b2, c2), m, atol=1e-9)
    assert -90.0 <= b2 <= 90.0
    assert -180.0 <= a2 <= 180.0 and -180.0 <= c2 <= 180.0


@settings(max_examples=200, deadline=None)
@given(a=angles, b=near_lock, c=angles)
def test_kuka_round_trip_near_gimbal_lock(a: float, b: float, c: float) -> None:
    """Near B = ±90° the angles are ill-conditioned but the matrix must survive the round trip."""
    m = kuka_abc_deg_to_matrix(a, b, c)
    a2, b2, c2 = matrix_to_kuka_abc_deg(m)
    np.testing.assert_allclose(kuka_abc_deg_to_matrix(a2, b2, c2), m, atol=1e-6)


@settings(max_examples=100, deadline=None)
@given(w=angles, p=st.one_of(st.floats(-89.9, 89.9), near_lock), r=angles)
def test_fanuc_round_trip(w: float, p: float, r: float) -> None:
    m = fanuc_wpr_deg_to_matrix(w, p, r)
    np.testing.assert_allclose(fanuc_wpr_deg_to_matrix(*matrix_to_fanuc_wpr_deg(m)), m, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(
    axis=unit_axes,
    angle=st.one_of(st.floats(0.0, np.pi), st.floats(np.pi - 1e-6, np.pi), st.floats(0.0, 1e-6)),
)
def test_rotvec_round_trip_including_half_turn(axis, angle: float) -> None:
    u = np.asarray(axis) / np.linalg.norm(axis)
    m = rotvec_to_matrix(angle * u)
    v = matrix_to_rotvec(m)
    assert np.linalg.norm(v) <= np.pi + 1e-12
    np.testing.assert_allclose(rotvec_to_matrix(v), m, atol=1e-9)
    if angle < np.pi - 1e-3:
        np.testing.assert_allclose(v, angle * u, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(axis=unit_axes, angle=st.one_of(st.floats(0.0, np.pi), st.floats(np.pi - 1e-6, np.pi)))
def test_quaternion_round_trip_including_half_turn(axis, angle: float) -> None:
    u = np.asarray(axis) / np.linalg.norm(axis)
    m = rotvec_to_matrix(angle * u)
    q = matrix_to_quat_wxyz(m)
    assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(quat_wxyz_to_matrix(q), m, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), t=st.tuples(*[st.floats(-3000, 3000)] * 3))
def test_pose_conversions_round_trip(seed: int, t) -> None:
    p = Pose(rand_rotation(seed), np.asarray(t))
    q = Pose.from_kuka(*p.to_kuka())
    np.testing.assert_allclose(q.matrix, p.matrix, atol=1e-6)
    u = Pose.from_ur(p.to_ur())
    np.testing.assert_allclose(u.matrix, p.matrix, atol=1e-9)
    w = Pose.from_quat(p.translation_mm, p.quat_wxyz())
    np.testing.assert_allclose(w.matrix, p.matrix, atol=1e-9)
    np.testing.assert_allclose((p @ p.inverse()).matrix, np.eye(4), atol=1e-9)


@settings(max_examples=50, deadline=None)
@given(a=angles, c=angles, sign=st.sampled_from([1.0, -1.0]))
def test_gimbal_lock_exact(a: float, c: float, sign: float) -> None:
    m = kuka_abc_deg_to_matrix(a, 90.0 * sign, c)
    a2, b2, c2 = matrix_to_kuka_abc_deg(m)
    assert b2 == pytest.approx(90.0 * sign, abs=1e-6)
    assert c2 == 0.0
    np.testing.assert_allclose(kuka_abc_deg_to_matrix(a2, b2, c2), m, atol=1e-9)
