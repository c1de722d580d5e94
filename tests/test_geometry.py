"""robcal.geometry and robcal.net against values worked out by hand (not by the code under test)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robcal.errors import ConfigError, SolverError
from robcal.geometry import (
    Pose,
    Poses,
    atmospheric_ppm,
    exp_so3,
    fanuc_wpr_deg_to_matrix,
    kuka_abc_deg_to_matrix,
    kuka_abc_deg_to_matrix_many,
    log_so3,
    matrix_to_kuka_abc_deg,
    matrix_to_kuka_abc_deg_many,
    matrix_to_quat_wxyz,
    polar_to_xyz,
    polar_to_xyz_many,
    quat_wxyz_to_matrix,
    refractivity_ppm,
    rotation_about,
    skew,
    xyz_to_polar,
    xyz_to_polar_many,
)
from robcal.net import parse_hostport

RZ90 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
RY90 = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])
RX90 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
#: 120° about (1, 1, 1): x → y, y → z, z → x
R120 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
S = math.sqrt(0.5)


# ---- SO(3) -----------------------------------------------------------------------------------
def test_skew_is_the_cross_product_single_and_stacked() -> None:
    k = skew([1.0, 2.0, 3.0])
    assert np.array_equal(k @ [4.0, 5.0, 6.0], [-3.0, 6.0, -3.0])  # (1,2,3) × (4,5,6)
    assert np.array_equal(k, -k.T)
    stack = skew(np.arange(24.0).reshape(2, 4, 3))
    assert stack.shape == (2, 4, 3, 3)
    assert np.array_equal(stack[1, 2] @ [1.0, 0.0, 0.0], [0.0, 20.0, -19.0])  # (18,19,20) × x̂
    with pytest.raises(SolverError, match="length 3"):
        skew([1.0, 2.0])


def test_exp_and_log_quarter_turns_and_half_turn() -> None:
    assert np.allclose(exp_so3([0.0, 0.0, math.pi / 2]), RZ90, atol=1e-15)
    stack = exp_so3([[math.pi / 2, 0.0, 0.0], [0.0, math.pi / 2, 0.0]])
    assert stack.shape == (2, 3, 3)
    assert np.allclose(stack[0], RX90, atol=1e-15) and np.allclose(stack[1], RY90, atol=1e-15)
    assert np.allclose(log_so3(RZ90), [0.0, 0.0, math.pi / 2], atol=1e-15)
    assert np.allclose(log_so3(np.stack([RX90, R120])),
                       [[math.pi / 2, 0, 0], [2 * math.pi / 3 / math.sqrt(3)] * 3], atol=1e-12)
    half = log_so3(np.diag([1.0, -1.0, -1.0]))  # π about x, sign free
    assert np.allclose(np.abs(half), [math.pi, 0.0, 0.0], atol=1e-12)
    assert np.allclose(rotation_about([0.0, 0.0, 2.0], math.pi / 2), RZ90, atol=1e-15)


# ---- vendor conventions ----------------------------------------------------------------------
def test_kuka_abc_by_hand() -> None:
    assert np.allclose(kuka_abc_deg_to_matrix(90.0, 0.0, 0.0), RZ90, atol=1e-15)
    assert np.allclose(kuka_abc_deg_to_matrix(0.0, 90.0, 0.0), RY90, atol=1e-15)
    assert np.allclose(kuka_abc_deg_to_matrix(0.0, 0.0, 90.0), RX90, atol=1e-15)
    # Rz(90)·Ry(90) worked out: [[0,-1,0],[0,0,1],[-1,0,0]]
    both = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])
    assert np.allclose(kuka_abc_deg_to_matrix(90.0, 90.0, 0.0), both, atol=1e-15)
    # A = 30°: x̂ → (cos 30°, sin 30°, 0)
    assert np.allclose(kuka_abc_deg_to_matrix(30.0, 0.0, 0.0) @ [1, 0, 0], [math.sqrt(3) / 2, 0.5, 0])


def test_kuka_abc_back_and_the_gimbal_lock() -> None:
    assert np.allclose(matrix_to_kuka_abc_deg(RZ90 @ RX90), (90.0, 0.0, 90.0), atol=1e-12)
    # B = +90°: only A − C is defined; C is returned as 0
    assert np.allclose(matrix_to_kuka_abc_deg(kuka_abc_deg_to_matrix(50.0, 90.0, 20.0)), (30.0, 90.0, 0.0),
                       atol=1e-6)
    a, b, c = matrix_to_kuka_abc_deg(np.diag([-1.0, -1.0, 1.0]))  # 180° about z: A = 180 (not −180)
    assert (a, b, c) == pytest.approx((180.0, 0.0, 0.0), abs=1e-12)


def test_kuka_stacked_equals_row_by_row() -> None:
    abc = np.array([[10.0, 20.0, 30.0], [-170.0, 45.0, 100.0], [5.0, 90.0, 0.0], [0.0, -89.9, 1.0]])
    m = kuka_abc_deg_to_matrix_many(abc)
    assert m.shape == (4, 3, 3)
    for i, row in enumerate(abc):
        assert np.array_equal(m[i], kuka_abc_deg_to_matrix(*row))
        assert np.allclose(matrix_to_kuka_abc_deg_many(m)[i], matrix_to_kuka_abc_deg(m[i]), atol=1e-12)
    assert np.allclose(matrix_to_kuka_abc_deg_many(m[[0, 1, 3]]), abc[[0, 1, 3]], atol=1e-9)


def test_fanuc_wpr_by_hand() -> None:
    assert np.allclose(fanuc_wpr_deg_to_matrix(90.0, 0.0, 0.0), RX90, atol=1e-15)
    assert np.allclose(fanuc_wpr_deg_to_matrix(0.0, 0.0, 90.0), RZ90, atol=1e-15)
    # W first about fixed X, then R about fixed Z: Rz(90)·Rx(90) = 120° about (1,1,1)
    assert np.allclose(fanuc_wpr_deg_to_matrix(90.0, 0.0, 90.0), R120, atol=1e-15)


def test_quaternion_wxyz_by_hand() -> None:
    assert np.allclose(quat_wxyz_to_matrix([S, 0.0, 0.0, S]), RZ90, atol=1e-15)
    assert np.allclose(quat_wxyz_to_matrix([0.5, 0.5, 0.5, 0.5]), R120, atol=1e-15)
    assert np.allclose(matrix_to_quat_wxyz(RZ90), [S, 0.0, 0.0, S], atol=1e-15)
    # w ≥ 0 on output: 270° about z is −90° about z
    assert np.allclose(matrix_to_quat_wxyz(RZ90.T), [S, 0.0, 0.0, -S], atol=1e-15)
    with pytest.raises(SolverError, match="unit norm"):
        quat_wxyz_to_matrix([1.0, 0.0, 0.0, 0.1])


# ---- Pose and Poses --------------------------------------------------------------------------
def test_pose_vendor_units() -> None:
    p = Pose.from_ur([0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2])  # metres, rotation vector
    assert np.allclose(p.translation_mm, [100.0, 200.0, 300.0])
    assert np.allclose(p.rotation, RZ90, atol=1e-15)
    assert np.allclose(p.to_ur(), [0.1, 0.2, 0.3, 0.0, 0.0, math.pi / 2], atol=1e-15)
    k = Pose.from_kuka(1.0, 2.0, 3.0, 90.0, 0.0, 0.0)
    assert np.allclose(k.apply([10.0, 0.0, 0.0]), [1.0, 12.0, 3.0])  # rotate x̂·10 to ŷ·10, then shift
    assert np.allclose(Pose.from_quat([1, 2, 3], [S, 0, 0, S]).matrix, k.matrix, atol=1e-15)


def test_pose_composition_and_direction() -> None:
    a_from_b = Pose(RZ90, [100.0, 0.0, 0.0])
    b_from_c = Pose(RX90, [0.0, 10.0, 0.0])
    a_from_c = a_from_b @ b_from_c
    # p_c = (0, 0, 1): p_b = Rx90·p_c + (0,10,0) = (0, 9, 0); p_a = Rz90·p_b + (100,0,0) = (91, 0, 0)
    assert np.allclose(a_from_c.apply([0.0, 0.0, 1.0]), [91.0, 0.0, 0.0])
    assert np.allclose((a_from_c.inverse() @ a_from_c).matrix, np.eye(4), atol=1e-15)
    with pytest.raises(SolverError, match="not a proper rotation"):
        Pose(np.diag([1.0, 1.0, -1.0]))


def test_poses_is_one_object_for_a_stack() -> None:
    ps = Poses.from_kuka([[1.0, 2.0, 3.0, 90.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0, 90.0],
                          [5.0, 0.0, 0.0, 0.0, 90.0, 0.0]])
    assert len(ps) == 3
    assert isinstance(ps[0], Pose) and isinstance(ps[1:], Poses) and len(ps[1:]) == 2
    assert np.allclose(ps[1].rotation, RX90, atol=1e-15)
    # one point through every pose, then point i through pose i
    assert np.allclose(ps.apply([10.0, 0.0, 0.0]), [[1.0, 12.0, 3.0], [10.0, 0.0, 0.0], [5.0, 0.0, -10.0]],
                       atol=1e-12)
    assert np.allclose(ps.apply(np.eye(3)), [[1.0, 3.0, 3.0], [0.0, 0.0, 1.0], [6.0, 0.0, 0.0]], atol=1e-12)
    # a single pose broadcasts over the stack on either side; the stack inverts element-wise
    shift = Pose(np.eye(3), [0.0, 0.0, 100.0])
    assert np.allclose((shift @ ps).translation_mm[:, 2], [103.0, 100.0, 100.0])
    assert np.allclose((ps @ shift).translation_mm[2], [105.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose((ps.inverse() @ ps).matrix, np.broadcast_to(np.eye(4), (3, 4, 4)), atol=1e-12)
    assert np.allclose(ps.to_kuka()[0], [1.0, 2.0, 3.0, 90.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(Poses.from_poses(list(ps)).matrix, ps.matrix)
    assert np.allclose(Poses.from_ur(ps.to_ur()).matrix, ps.matrix, atol=1e-12)
    assert np.allclose(Poses.from_quat(ps.translation_mm, ps.quat_wxyz()).matrix, ps.matrix, atol=1e-12)
    assert len(Poses.identity(4)) == 4 and len(Poses.from_poses([])) == 0
    with pytest.raises(SolverError, match="lengths differ"):
        _ = ps @ ps[:2]
    with pytest.raises(SolverError, match=r"translation_mm: expected shape \(3, 3\)"):
        Poses(ps.rotation, np.zeros((2, 3)))


# ---- polar -----------------------------------------------------------------------------------
def test_polar_leica_convention_by_hand() -> None:
    assert np.allclose(polar_to_xyz(math.pi / 2, math.pi / 2, 1000.0), [1000.0, 0.0, 0.0], atol=1e-12)  # east
    assert np.allclose(polar_to_xyz(0.0, math.pi / 2, 1000.0), [0.0, 1000.0, 0.0], atol=1e-12)  # north
    assert np.allclose(polar_to_xyz(1.0, 0.0, 7.0), [0.0, 0.0, 7.0])  # zenith
    # Hz 45°, V 60°, 2 m: x = y = 2000·sin60°·sin45° = 1224.7449, z = 2000·cos60° = 1000
    assert np.allclose(polar_to_xyz(math.pi / 4, math.pi / 3, 2000.0), [1224.744871, 1224.744871, 1000.0])
    hz, v, d = xyz_to_polar([-1.0, 0.0, 0.0])  # west: Hz = 270°, clockwise from north
    assert (hz, v, d) == pytest.approx((1.5 * math.pi, math.pi / 2, 1.0))
    assert xyz_to_polar([0.0, -3.0, -4.0]) == pytest.approx((math.pi, math.pi - math.atan2(3, 4), 5.0))
    with pytest.raises(SolverError, match="own centre"):
        xyz_to_polar([0.0, 0.0, 0.0])
    rows = np.array([[math.pi / 2, math.pi / 2, 1000.0], [math.pi / 4, math.pi / 3, 2000.0]])
    xyz = polar_to_xyz_many(rows)
    assert np.allclose(xyz, [[1000.0, 0.0, 0.0], [1224.744871, 1224.744871, 1000.0]], atol=1e-6)
    assert np.allclose(xyz_to_polar_many(xyz), rows)


# ---- atmosphere ------------------------------------------------------------------------------
def test_leica_ppm_by_hand() -> None:
    # 20 °C, 1013.25 hPa, 50 %: 1 + αt = 1.0732198; 0.29535·1013.25/1.0732198 = 278.84630;
    # x = 150/257.3 + 0.7857 = 1.368677, 10^x = 23.37099; 4.126e-4·50/1.0732198·23.37099 = 0.44925
    assert refractivity_ppm(20.0, 1013.25, 50.0) == pytest.approx(278.39706, abs=2e-5)
    assert atmospheric_ppm(20.0, 1013.25, 50.0) == pytest.approx(286.338 - 278.39706, abs=2e-5)
    # 21 °C, 1005 hPa, 45 %: 1 + αt = 1.0768808; 0.29535·1005/1.0768808 = 275.63565; x = 1.395456,
    # 10^x = 24.85742; 4.126e-4·45/1.0768808·24.85742 = 0.42858: ΔD1 = 286.338 − 275.20707
    assert atmospheric_ppm(21.0, 1005.0, 45.0) == pytest.approx(11.13093, abs=2e-5)
    # the reference atmosphere of the EDM (12 °C, 1013.25 hPa, 60 %) needs no correction
    assert abs(atmospheric_ppm(12.0, 1013.25, 60.0)) < 0.002
    # data-sheet sensitivities: ≈ +1 ppm per °C, ≈ −0.27 ppm per hPa, humidity raises the correction
    assert atmospheric_ppm(21.0, 1013.25, 50.0) - atmospheric_ppm(20.0, 1013.25, 50.0) == pytest.approx(
        0.95, abs=0.05)
    assert atmospheric_ppm(20.0, 1014.25, 50.0) - atmospheric_ppm(20.0, 1013.25, 50.0) == pytest.approx(
        -0.275, abs=0.01)
    assert atmospheric_ppm(20.0, 1013.25, 80.0) > atmospheric_ppm(20.0, 1013.25, 50.0)


# ---- HOST:PORT -------------------------------------------------------------------------------
def test_parse_hostport() -> None:
    assert parse_hostport("127.0.0.1:5501", what="--listen") == ("127.0.0.1", 5501)
    assert parse_hostport("[::1]:0", what="--listen") == ("::1", 0)
    assert parse_hostport(":49152", what="listen", default_host="0.0.0.0") == ("0.0.0.0", 49152)
    for bad in ("127.0.0.1", ":5501", "host:http", "host:70000", "host:-1", ""):
        with pytest.raises(ConfigError, match=r"^--listen: expected HOST:PORT .*got"):
            parse_hostport(bad, what="--listen")


def test_log_of_one_matrix_matches_the_stacked_path_also_near_a_half_turn() -> None:
    """One matrix takes the closed form, a stack scipy: both give the same rotation vector."""
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    for angle in (0.0, 1e-14, 1e-7, 0.3, 2.0, math.pi - 1e-5, math.pi - 1e-8):
        r = exp_so3(axis * angle)
        assert np.allclose(log_so3(r), log_so3(r[None])[0], atol=1e-9), angle
        assert np.allclose(log_so3(r), axis * angle, atol=1e-9), angle
    half = log_so3(rotation_about(axis, math.pi))
    assert np.allclose(np.abs(half), np.abs(axis) * math.pi, atol=1e-9)
