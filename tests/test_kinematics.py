"""Kinematics of the simulated arms: FK against hand-computed geometry, IK round trips, limits,
unreachable poses, and the "true" arm's deviation from the nominal one."""

from __future__ import annotations

import math

import numpy as np
import pytest

from robcal.errors import UnreachableError
from robcal.geometry import Pose
from robcal.kinematics import kr16_2, nominal, ur5e
from robcal.kinematics.kr16 import kuka6_ik
from robcal.mocks.cell.kinematics import perturbed


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


# ---- FK against the published geometry, by hand --------------------------------------------
def test_kr16_2_fk_matches_published_geometry() -> None:
    k = kr16_2()
    # KR 16-2: A1 at 675 mm, A2 offset 260 mm, lower arm 680 mm, forearm 670 mm with a 35 mm
    # drop, flange 158 mm past the wrist centre; $FLANGE z out of the flange.
    # All joints 0: the arm stretched forward along +x.
    p0 = k.fk(np.zeros(6))
    np.testing.assert_allclose(p0.translation_mm, [260 + 680 + 670 + 158, 0.0, 675 - 35], atol=1e-9)
    np.testing.assert_allclose(p0.rotation, _ry(math.pi / 2), atol=1e-12)
    # KUKA HOME (0, -90, 90, 0, 0, 0): lower arm vertical, forearm horizontal.
    home = np.radians([0, -90, 90, 0, 0, 0])
    ph = k.fk(home)
    np.testing.assert_allclose(ph.translation_mm, [260 + 670 + 158, 0.0, 675 + 680 - 35], atol=1e-9)
    assert ph.to_kuka()[3:] == pytest.approx((0.0, 90.0, 0.0), abs=1e-9)
    # A1 = +90° turns the arm clockwise seen from above (KUKA: A1 axis points down): +x → −y
    p1 = k.fk(np.radians([90, -90, 90, 0, 0, 0]))
    np.testing.assert_allclose(p1.translation_mm, [0.0, -(260 + 670 + 158), 675 + 680 - 35], atol=1e-9)
    # A5 = +90° at HOME points the flange straight down; the flange centre sits 158 mm below
    # the wrist centre (1088 - 158, 0, 1320)
    p5 = k.fk(np.radians([0, -90, 90, 0, 90, 0]))
    np.testing.assert_allclose(p5.translation_mm, [260 + 670, 0.0, 675 + 680 - 35 - 158], atol=1e-9)
    np.testing.assert_allclose(p5.rotation[:, 2], [0, 0, -1], atol=1e-12)


def test_ur5e_fk_matches_dh_by_hand() -> None:
    k = ur5e()
    # all zero: the arm stretched along −x (a2 + a3 = −817.2 mm); wrist offsets d4 along −y ... as
    # the DH table gives: x = a2 + a3, y = −(d4 + d6)?? computed from the frames below.
    d1, a2, a3, d4, d5, d6 = 162.5, -425.0, -392.2, 133.3, 99.7, 99.6
    # q = 0: frame 1 = Rx(90°) after d1; joints 2,3 along x1; frame 4 Rx(90°) with d4 along z3
    # (= −y0); frame 5 Rx(−90°) with d5 along z4 (= −z0 ... ) — evaluate the chain by hand:
    def a(theta, d, aa, alpha):
        ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
        return np.array([[ct, -st * ca, st * sa, aa * ct], [st, ct * ca, -ct * sa, aa * st],
                         [0, sa, ca, d], [0, 0, 0, 1]])
    q = np.radians([10, -60, 80, -100, -90, 30])
    m = np.eye(4)
    for qi, di, ai, al in zip(q, [d1, 0, 0, d4, d5, d6], [0, a2, a3, 0, 0, 0],
                              [math.pi / 2, 0, 0, math.pi / 2, -math.pi / 2, 0], strict=True):
        m = m @ a(qi, di, ai, al)
    np.testing.assert_allclose(k.fk(q).matrix, m, atol=1e-9)
    # zero pose, known numbers: x = a2 + a3, y = −d4 − d6... (tool0 of a UR5e at zero)
    np.testing.assert_allclose(k.fk(np.zeros(6)).translation_mm, [a2 + a3, -d4 - d6, d1 - d5], atol=1e-9)


# ---- IK ----------------------------------------------------------------------------------------
def _random_q(k, rng):
    lo, hi = k.joint_limits_rad.T
    return rng.uniform(np.maximum(lo, -math.pi), np.minimum(hi, math.pi))


@pytest.mark.parametrize("model", ["kr16_2", "ur5e"])
def test_ik_round_trip_nominal_and_true(model: str) -> None:
    rng = np.random.default_rng(7)
    nom = nominal(model)
    true = perturbed(nom, rng, joint_offset_sigma_rad=math.radians(0.01), link_error_sigma_mm=0.1,
                         axis_tilt_sigma_rad=math.radians(0.005))
    for kin, n in ((nom, 60), (true, 25)):
        for _ in range(n):
            q = _random_q(kin, rng)
            target = kin.fk(q)
            seed = q + rng.normal(0.0, 0.2, kin.n_joints)
            sol = kin.ik(target, seed)
            assert kin.within_limits(sol)
            got = kin.fk(sol)
            assert np.abs(got.translation_mm - target.translation_mm).max() < 1e-6
            assert np.abs(got.rotation - target.rotation).max() < 1e-9
            # nearest to the seed: never farther than the configuration we started from
            assert np.linalg.norm(sol - seed) <= np.linalg.norm(q - seed) + 1e-9


def test_kr16_ik_picks_the_branch_of_the_seed() -> None:
    k = kr16_2()
    q_up = np.radians([20, -70, 100, 30, 40, -20])
    target = k.fk(q_up)
    np.testing.assert_allclose(k.ik(target, q_up), q_up, atol=1e-9)
    # the wrist-flipped branch (A4 + 180°, A5 negated, A6 + 180°) is the same pose
    q_flip = q_up + np.radians([0, 0, 0, 180, 0, 180])
    q_flip[4] = -q_up[4]
    np.testing.assert_allclose(k.fk(q_flip).matrix, target.matrix, atol=1e-9)
    np.testing.assert_allclose(k.ik(target, q_flip), q_flip, atol=1e-9)


def test_kr16_ik_at_the_wrist_singularity_keeps_a4() -> None:
    k = kr16_2()
    home = np.radians([0, -90, 90, 0, 0, 0])  # A5 = 0: A4 and A6 aligned, only A4 + A6 defined
    seed = home + np.radians([0, 0, 0, 17, 0, 0])
    sol = k.ik(k.fk(home), seed)
    assert np.abs(k.fk(sol).translation_mm - k.fk(home).translation_mm).max() < 1e-6
    assert sol[3] == pytest.approx(math.radians(17), abs=1e-9)  # A4 kept at the seed's value
    assert sol[5] == pytest.approx(math.radians(-17), abs=1e-9)


def test_joint_limits_respected_or_unreachable() -> None:
    k = kr16_2()
    rng = np.random.default_rng(2)
    for _ in range(50):
        q = _random_q(k, rng)
        sol = k.ik(k.fk(q), rng.uniform(-3, 3, 6))  # any seed: the answer is within the limits
        assert k.within_limits(sol), np.degrees(sol)
    # geometrically in reach but only with A2 = 63° (limit +35°) or A3 beyond -130°
    for q_deg, joint in (([0, 60, 0, 0, 0, 0], "joint 2"), ([0, -90, -150, 0, 0, 0], "joint 3")):
        free = k.__class__(k.name, list(k._origins), list(k._axes), k._tool,
                           np.radians([[-360, 360]] * 6), k.max_joint_speed_rad_s, closed_form=kuka6_ik)
        target = free.fk(np.radians(q_deg))
        with pytest.raises(UnreachableError, match=f"violate the joint limits .*{joint} ="):
            k.ik(target, np.radians(q_deg))
    with pytest.raises(UnreachableError, match="joint 5"):
        from robcal.mocks.cell.world import Cell
        Cell.default().robot.set_joints(np.radians([0, -90, 90, 0, 140, 0]))


@pytest.mark.parametrize("model", ["kr16_2", "ur5e"])
def test_out_of_reach_raises_with_reason(model: str) -> None:
    k = nominal(model)
    far = Pose(np.eye(3), [5000.0, 0.0, 500.0])
    with pytest.raises(UnreachableError, match=r"unreachable: .*reach"):
        k.ik(far, k.home_joints_rad)
    true = perturbed(k, np.random.default_rng(1), joint_offset_sigma_rad=1e-4, link_error_sigma_mm=0.1)
    with pytest.raises(UnreachableError):
        true.ik(far, k.home_joints_rad)


def test_jacobian_matches_finite_differences() -> None:
    rng = np.random.default_rng(3)
    for k in (kr16_2(), ur5e()):
        q = _random_q(k, rng)
        j = k.jacobian(q)
        h = 1e-7
        m0 = k.fk(q)
        for i in range(k.n_joints):
            dq = np.zeros(k.n_joints)
            dq[i] = h
            m1 = k.fk(q + dq)
            v = (m1.translation_mm - m0.translation_mm) / h
            w_skew = (m1.rotation @ m0.rotation.T - np.eye(3)) / h
            w = np.array([w_skew[2, 1], w_skew[0, 2], w_skew[1, 0]])
            np.testing.assert_allclose(j[:3, i], v, atol=1e-3)
            np.testing.assert_allclose(j[3:, i], w, atol=1e-6)


# ---- the true arm ------------------------------------------------------------------------------
@pytest.mark.parametrize("model", ["kr16_2", "ur5e"])
def test_true_arm_differs_by_a_few_tenths_of_a_mm(model: str) -> None:
    nom = nominal(model)
    rng = np.random.default_rng(11)
    medians, maxima = [], []
    for seed in range(5):
        true = perturbed(nom, np.random.default_rng(seed), joint_offset_sigma_rad=math.radians(0.01),
                             link_error_sigma_mm=0.1)
        errs = [np.linalg.norm(true.fk(q).translation_mm - nom.fk(q).translation_mm)
                for q in (_random_q(nom, rng) for _ in range(200))]
        medians.append(float(np.median(errs)))
        maxima.append(float(np.max(errs)))
    assert all(0.1 < m < 1.0 for m in medians), medians
    assert max(maxima) < 2.0, maxima
    # and the same generator state gives the same arm
    a = perturbed(nom, np.random.default_rng(5), joint_offset_sigma_rad=1e-4, link_error_sigma_mm=0.1)
    b = perturbed(nom, np.random.default_rng(5), joint_offset_sigma_rad=1e-4, link_error_sigma_mm=0.1)
    q = nom.home_joints_rad
    np.testing.assert_array_equal(a.fk(q).matrix, b.fk(q).matrix)


def test_kr16_ik_is_continuous_through_small_steps_at_the_wrist_singularity() -> None:
    """HOME has A5 = 0 (wrist singular): tiny Cartesian steps must give tiny joint steps, not a
    jump to another branch (a mock controller would fault on the discontinuity)."""
    from robcal.geometry import Pose
    from robcal.kinematics import nominal

    k = nominal("kr16_2")
    q = k.home_joints_rad
    start = k.fk(q)
    for d_mm in (1e-6, 1e-4, 1e-3, 1e-2, 0.1, 0.5, 2.0, 5.0):
        target = Pose(start.rotation, start.translation_mm + np.array([d_mm, 0.0, 0.0]))
        q_new = k.ik(target, q)
        assert np.abs(q_new - q).max() < np.radians(1.0), (d_mm, np.degrees(q_new))
        np.testing.assert_allclose(k.fk(q_new).translation_mm, target.translation_mm, atol=1e-6)
        q = q_new


def test_with_errors_one_parameter_at_a_time() -> None:
    """The error vector's order (offsets, link shifts, tilts) against what each entry must do."""
    k = kr16_2()
    q = k.home_joints_rad + np.radians([10.0, 5.0, -5.0, 20.0, 30.0, 10.0])
    assert k.n_error_parameters == 6 + 3 * 7 + 2 * 6
    # a zero offset on A1 is the same as turning A1 further
    e = np.zeros(k.n_error_parameters)
    e[0] = 0.01
    dq = np.zeros(6)
    dq[0] = 0.01
    np.testing.assert_allclose(k.with_errors(e).fk(q).matrix, k.fk(q + dq).matrix, atol=1e-9)
    # the tool translation's z shift (last link-shift triple) moves the flange along the last
    # joint frame's z: here the tool frame is Ry(90°) from it, so along the flange's −x
    e = np.zeros(k.n_error_parameters)
    e[6 + 3 * 6 + 2] = 0.5
    d = k.with_errors(e).fk(q).translation_mm - k.fk(q).translation_mm
    np.testing.assert_allclose(d, -0.5 * k.fk(q).rotation[:, 0], atol=1e-9)
    # the base joint origin's x shift moves everything by 0.5 mm along base x
    e = np.zeros(k.n_error_parameters)
    e[6] = 0.5
    np.testing.assert_allclose(k.with_errors(e).fk(q).translation_mm - k.fk(q).translation_mm,
                               [0.5, 0.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="39 entries"):
        k.with_errors(np.zeros(5))


def test_gear_ratio_errors_scale_each_joint_angle() -> None:
    """A transmission error g turns joint i by (1 + g_i)·q_i: the true arm at q is the nominal
    arm at the scaled angles, the same at q = 0, and the draws of the other errors (which come
    first) are unchanged by asking for gear errors."""
    nom = kr16_2()
    kw = dict(joint_offset_sigma_rad=math.radians(0.01), link_error_sigma_mm=0.1)
    plain = perturbed(nom, np.random.default_rng(5), **kw)
    geared = perturbed(nom, np.random.default_rng(5), **kw, gear_ratio_sigma=200e-6)
    only = perturbed(nom, np.random.default_rng(5), joint_offset_sigma_rad=0.0, link_error_sigma_mm=0.0,
                     gear_ratio_sigma=200e-6)
    g = only.joint_scales - 1.0
    assert np.all(np.abs(g) > 0) and np.all(np.abs(g) < 5 * 200e-6)
    q = np.radians([30.0, -60.0, 80.0, 20.0, 40.0, -90.0])
    np.testing.assert_allclose(only.fk_matrix(q), nom.fk_matrix(q * (1.0 + g)), atol=1e-9)
    np.testing.assert_allclose(only.fk_matrix(np.zeros(6)), nom.fk_matrix(np.zeros(6)), atol=1e-9)
    # 200 ppm of 90° on A6 alone is 0.018°: the flange turns by that much more about its axis
    d = only.fk(q).rotation @ nom.fk(q).rotation.T
    assert 0 < math.degrees(math.acos(min(1.0, (np.trace(d) - 1) / 2))) < 0.2
    # the other errors are drawn first, so adding gear errors keeps them
    np.testing.assert_allclose(plain.joint_offsets_rad, geared.joint_offsets_rad)
    np.testing.assert_allclose(plain.fk_matrix(np.zeros(6)), geared.fk_matrix(np.zeros(6)), atol=1e-9)
    # the analytic Jacobian follows the scaled joints
    j = geared.jacobian(q)
    h = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = h
        fd = (geared.fk_matrix(q + dq)[:3, 3] - geared.fk_matrix(q - dq)[:3, 3]) / (2 * h)
        np.testing.assert_allclose(j[:3, i], fd, rtol=1e-5, atol=1e-6)
