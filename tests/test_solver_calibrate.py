"""Steps 1-7: initial rotation, TCP by the distance principle, joint adjustment, calibrate()."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.solver import (
    Measurements,
    Pose,
    TrackerNoise,
    adjust_joint,
    calibrate,
    initial_rotation,
    tcp_distance_principle,
    verify,
)

TRUE_R = Rotation.from_rotvec(
    np.radians(160.0) * np.array([0.01, -0.02, 1.0]) / np.linalg.norm([0.01, -0.02, 1.0])
)
TRUE_T = np.array([2600.0, -400.0, 750.0])
TRUE_TCP = np.array([-12.5, -60.7, 73.0])
HOME_R = Rotation.from_euler("ZYX", [0.0, 90.0, 0.0], degrees=True)
HOME_P = np.array([1500.0, -900.0, 700.0])


def synthetic_run(
    seed: int = 0,
    *,
    sigma: float = 0.01,
    gross: dict[int, np.ndarray] | None = None,
    n_sample: int = 8,
    n_verify: int = 6,
):
    """(Measurements, truth tracker_from_base 4×4) of a cell with isotropic tracker noise."""
    rng = np.random.default_rng(seed)
    phases, poses = [], []

    def add(ph: str, r: Rotation, p: np.ndarray) -> None:
        phases.append(ph)
        poses.append(Pose(r.as_matrix(), p))

    add("home", HOME_R, HOME_P)
    for j, ph in enumerate("xyz"):
        d = np.zeros(3)
        d[j] = 150.0
        add(ph, HOME_R, HOME_P + d)
    for k in range(5):
        c = HOME_P + rng.uniform(-300, 300, 3)
        for s in (-1, 1):
            rz = Rotation.from_rotvec([0, 0, s * np.radians(20)])
            r6 = Rotation.from_rotvec(HOME_R.apply([1, 0, 0]) * s * np.radians(35 + 8 * k))
            add("tcp", rz * Rotation.from_rotvec(rng.normal(0, 0.2, 3)) * r6 * HOME_R, rz.apply(c))
    for _ in range(n_sample):
        add(
            "sample",
            Rotation.from_rotvec(rng.normal(0, 0.15, 3)) * HOME_R,
            HOME_P + rng.uniform(-400, 400, 3),
        )
    for _ in range(n_verify):
        add(
            "verify", Rotation.from_rotvec(rng.normal(0, 0.2, 3)) * HOME_R, HOME_P + rng.uniform(-450, 450, 3)
        )
    b = np.array([p.rotation @ TRUE_TCP + p.translation_mm for p in poses])
    y = b @ TRUE_R.as_matrix().T + TRUE_T + rng.normal(0, sigma, b.shape)
    for i, e in (gross or {}).items():
        y[i] += e
    truth = np.eye(4)
    truth[:3, :3] = TRUE_R.as_matrix()
    truth[:3, 3] = TRUE_T
    return Measurements.from_poses(phases, poses, y), truth


def angle_between(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(Rotation.from_matrix(a @ b.T).as_rotvec()))


# ---- step 1 ---------------------------------------------------------------------------------------


def test_initial_rotation_recovers_the_axes_and_reports_non_orthogonality() -> None:
    r = TRUE_R.as_matrix()
    p0 = np.array([1000.0, 200.0, 1300.0])
    ends = [p0 + 200.0 * r[:, j] for j in range(3)]
    ends[2] = ends[2] + np.array([1.0, 0.0, 0.0])  # the z move is off by 1 mm sideways
    ini = initial_rotation(p0, *ends)
    np.testing.assert_allclose(ini.raw[:, :2], r[:, :2], atol=1e-12)
    assert ini.orthogonality_error == pytest.approx(abs(np.dot(r[:, 0], ini.raw[:, 2])), rel=1e-6)
    assert ini.orthogonality_error > 1e-3
    assert abs(ini.axis_angles_deg[2] - 90.0) > 0.1
    rot = ini.rotation
    np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-12)
    assert np.linalg.det(rot) == pytest.approx(1.0)
    assert angle_between(rot, r) < np.radians(0.3)


def test_initial_rotation_uses_move_signs_and_checks_lengths() -> None:
    r = TRUE_R.as_matrix()
    p0 = np.zeros(3) + 500.0
    ini = initial_rotation(
        p0,
        [p0 - 100 * r[:, 0]],
        [p0 + 100 * r[:, 1]],
        [p0 + 100 * r[:, 2]],
        base_moves_mm=[[[-100.0, 0, 0]], [[0, 100.0, 0]], [[0, 0, 100.0]]],
    )
    np.testing.assert_allclose(ini.rotation, r, atol=1e-12)
    np.testing.assert_allclose(ini.length_errors_mm, 0.0, atol=1e-9)


def test_initial_rotation_degenerate_moves_raise() -> None:
    p0 = np.zeros(3)
    with pytest.raises(DegenerateGeometryError, match="no displacement"):
        initial_rotation(p0, p0, [0, 1.0, 0], [0, 0, 1.0])
    with pytest.raises(DegenerateGeometryError, match="left-handed"):
        initial_rotation(p0, [1.0, 0, 0], [0, 1.0, 0], [0, 0, -1.0])
    with pytest.raises(DegenerateGeometryError, match="coplanar"):
        initial_rotation(p0, [1.0, 0, 0], [0, 1.0, 0], [1.0, 1.0, 0.01])


# ---- step 2 ---------------------------------------------------------------------------------------


def test_tcp_distance_principle_recovers_the_tcp() -> None:
    meas, _ = synthetic_run(1, sigma=0.0)
    it = meas.indices("tcp")
    for pairing in ("centroid", "consecutive"):
        est = tcp_distance_principle(
            meas.base_from_flange[it], meas.tracker_mm[it], TRUE_R.as_matrix(), pairing=pairing
        )
        np.testing.assert_allclose(est.tcp_mm, TRUE_TCP, atol=1e-8)
        assert 1.0 <= est.condition_number < 20.0


def test_tcp_with_noise_is_within_its_uncertainty() -> None:
    meas, _ = synthetic_run(2, sigma=0.02)
    it = meas.indices("tcp")
    est = tcp_distance_principle(meas.base_from_flange[it], meas.tracker_mm[it], TRUE_R.as_matrix())
    sd = np.sqrt(np.diag(est.covariance))
    assert np.all(np.abs(est.tcp_mm - TRUE_TCP) < 5 * sd + 1e-9)
    assert np.all(sd < 0.1)


def test_tcp_ill_posed_pose_sets_raise_naming_why() -> None:
    rot = TRUE_R.as_matrix()

    def measure(rs: list[Rotation], ps: list[np.ndarray]):
        poses = [Pose(r.as_matrix(), p) for r, p in zip(rs, ps, strict=True)]
        y = np.array([rot @ (p.rotation @ TRUE_TCP + p.translation_mm) + TRUE_T for p in poses])
        return poses, y

    with pytest.raises(DegenerateGeometryError, match="at least 3"):
        tcp_distance_principle(*measure([HOME_R] * 2, [HOME_P, HOME_P + 10]), rot)
    # orientations nearly identical
    rs = [Rotation.from_rotvec([0, 0, 0.001 * k]) * HOME_R for k in range(6)]
    with pytest.raises(DegenerateGeometryError, match="too similar"):
        tcp_distance_principle(*measure(rs, [HOME_P + 20 * k for k in range(6)]), rot)
    # rotations all about one flange axis: the TCP along that axis is undetermined
    axis = HOME_R.apply([0, 0, 1.0])
    rs = [Rotation.from_rotvec(axis * np.radians(30 * k)) * HOME_R for k in range(6)]
    with pytest.raises(DegenerateGeometryError, match="one axis"):
        tcp_distance_principle(*measure(rs, [HOME_P + 20 * k for k in range(6)]), rot)


# ---- steps 4-7 ------------------------------------------------------------------------------------


def test_joint_adjustment_recovers_truth_from_a_rough_start() -> None:
    meas, truth = synthetic_run(3, sigma=0.0)
    idx = meas.indices("home", "x", "y", "z", "tcp", "sample")
    start = Pose(Rotation.from_rotvec([0.01, -0.02, 0.03]).as_matrix() @ truth[:3, :3], truth[:3, 3] + 5.0)
    j = adjust_joint(
        meas.base_from_flange[idx],
        meas.tracker_mm[idx],
        initial_tracker_from_base=start,
        initial_tcp_mm=TRUE_TCP + 3.0,
    )
    np.testing.assert_allclose(j.tracker_from_base, truth, atol=1e-6)
    np.testing.assert_allclose(j.tcp_mm, TRUE_TCP, atol=1e-6)
    assert j.covariance.shape == (9, 9)
    assert j.converged


@pytest.mark.slow
def test_joint_covariance_agrees_with_repeated_runs() -> None:
    sigma = 0.02
    noise = TrackerNoise.isotropic(sigma)
    devs, covs = [], []
    for seed in range(150):
        meas, truth = synthetic_run(100 + seed, sigma=sigma)
        cal = calibrate(meas, noise=noise)
        d_th = Rotation.from_matrix(cal.tracker_from_base[:3, :3] @ truth[:3, :3].T).as_rotvec()
        devs.append(np.hstack([d_th, cal.tracker_from_base[:3, 3] - truth[:3, 3], cal.tcp_mm - TRUE_TCP]))
        covs.append(cal.covariance)
    dev = np.array(devs)
    c = np.mean(covs, axis=0)
    d2 = np.einsum("ni,ij,nj->n", dev, np.linalg.inv(c), dev)
    # each run's geometry differs a little (seeded poses); mean of χ²₉ over 150: 9 ± 0.35
    assert abs(d2.mean() - 9.0) < 1.5
    ratio = dev.var(axis=0) / np.diag(c)
    assert np.all((ratio > 0.6) & (ratio < 1.5)), ratio


def test_calibrate_recovers_truth_and_reports_everything() -> None:
    meas, truth = synthetic_run(4, sigma=0.01)
    noise = TrackerNoise.isotropic(0.01)
    cal = calibrate(meas, noise=noise, tolerance_mm=0.1, monte_carlo=500, seed=1)
    sd = np.sqrt(np.diag(cal.covariance))
    d_th = Rotation.from_matrix(cal.tracker_from_base[:3, :3] @ truth[:3, :3].T).as_rotvec()
    dev = np.hstack([d_th, cal.tracker_from_base[:3, 3] - truth[:3, 3], cal.tcp_mm - TRUE_TCP])
    assert np.all(np.abs(dev) < 5 * sd)
    assert cal.joint is not None and cal.joint.chi2 is not None and cal.joint.chi2.passed
    assert cal.outliers == ()
    assert cal.verification is not None and cal.verification.passed
    assert cal.verification.n_points == 6
    assert cal.paper is not None
    assert cal.paper_verification is not None and cal.initial_verification is not None
    # the paper's sequential solution and the initial (R0) one are checked on the same 6 points
    assert cal.paper_verification.n_points == cal.initial_verification.n_points == 6
    assert cal.paper_verification.tolerance_mm == 0.1
    # R0 was close to the truth
    assert angle_between(cal.initial.rotation, truth[:3, :3]) < np.radians(0.05)
    assert cal.monte_carlo is not None and cal.monte_carlo.agrees
    u = cal.uncertainty
    np.testing.assert_allclose(u.translation_expanded_mm, 2 * sd[3:6])
    np.testing.assert_allclose(u.tcp_expanded_mm, 2 * sd[6:9])
    np.testing.assert_allclose(u.rotation_expanded_arcsec, 2 * np.degrees(sd[:3]) * 3600)
    d = cal.as_dict()
    for key in (
        "tracker_from_base",
        "base_from_tracker",
        "tcp_mm",
        "covariance",
        "rmse_mm",
        "rmse_axis_mm",
        "max_error_mm",
        "residuals_mm",
        "outliers",
        "initial_rotation",
        "paper",
        "verification",
        "cross_check",
        "uncertainty",
        "monte_carlo",
    ):
        assert key in d, key
    assert np.array(d["covariance"]).shape == (9, 9)


def test_verify_points_are_never_used_in_the_fit() -> None:
    meas, _ = synthetic_run(5, sigma=0.01)
    cal_a = calibrate(meas)
    # wreck the verify points: the fit must not change, only the verification
    iv = meas.indices("verify")
    y = np.array(meas.tracker_mm)
    y[iv] += 50.0
    cal_b = calibrate(Measurements(meas.phases, meas.base_from_flange, y), tolerance_mm=1.0)
    np.testing.assert_allclose(cal_b.tracker_from_base, cal_a.tracker_from_base, atol=1e-12)
    np.testing.assert_allclose(cal_b.tcp_mm, cal_a.tcp_mm, atol=1e-12)
    assert cal_b.verification is not None and cal_b.verification.passed is False
    assert cal_b.verification.rmse_mm > 80


def test_calibrate_flags_and_rejects_a_gross_error() -> None:
    meas0, _ = synthetic_run(6, sigma=0.01)
    i_bad = int(meas0.indices("sample")[2])
    meas, _truth = synthetic_run(6, sigma=0.01, gross={i_bad: np.array([0.0, 0.7, 0.7])})
    noise = TrackerNoise.isotropic(0.01)
    kept = calibrate(meas, noise=noise)
    assert i_bad in kept.outliers
    assert kept.joint is not None and not kept.joint.chi2.passed
    rej = calibrate(meas, noise=noise, reject_outliers=True)
    assert rej.outliers == (i_bad,)
    assert rej.joint is not None and rej.joint.chi2.passed
    assert np.linalg.norm(rej.tcp_mm - TRUE_TCP) < np.linalg.norm(kept.tcp_mm - TRUE_TCP)


def test_calibrate_half_turn_base_paper_method_fails_gracefully() -> None:
    global TRUE_R
    saved = TRUE_R
    try:
        TRUE_R = Rotation.from_rotvec(np.pi * np.array([0.0, 0.0, 1.0]))
        meas, truth = synthetic_run(7, sigma=0.0)
        cal = calibrate(meas)
        np.testing.assert_allclose(cal.tracker_from_base, truth, atol=1e-6)
        assert cal.paper is None and cal.paper_error is not None and "half-turn" in cal.paper_error
        assert not cal.cross_check.consistent
    finally:
        TRUE_R = saved


def test_sequential_methods_are_available_as_headline() -> None:
    meas, truth = synthetic_run(8, sigma=0.01)
    for method in ("cayley", "kabsch"):
        cal = calibrate(meas, method=method)
        assert cal.joint is None
        assert cal.covariance.shape == (9, 9)
        assert angle_between(cal.tracker_from_base[:3, :3], truth[:3, :3]) < 1e-4


def test_calibrate_input_errors() -> None:
    meas, _ = synthetic_run(9)
    keep = [*[i for i, p in enumerate(meas.phases) if p != "tcp"][:-1], int(meas.indices("tcp")[0])]
    m2 = Measurements(tuple(meas.phases[i] for i in keep), meas.base_from_flange[keep], meas.tracker_mm[keep])
    with pytest.raises(SolverError, match="tcp"):
        calibrate(m2)
    with pytest.raises(SolverError, match="unknown phase"):
        Measurements(("home", "elsewhere"), meas.base_from_flange[:2], meas.tracker_mm[:2])
    with pytest.raises(SolverError, match="unit norm"):
        Measurements.from_arrays(["home"], [[0, 0, 0]], [[1.0, 0.1, 0, 0]], [[0, 0, 0]])
    with pytest.raises(SolverError, match="unknown fit method"):
        calibrate(meas, method="best")


def test_verify_metrics() -> None:
    robot = np.array([[0.0, 0, 0], [100, 0, 0], [0, 100, 0], [0, 0, 100]])
    tracker = robot + np.array([[0.0, 0, 0.3], [0.0, 0.4, 0], [0, 0, 0], [0.1, 0, 0]])
    v = verify(np.eye(4), robot, tracker, tolerance_mm=0.35)
    np.testing.assert_allclose(v.errors_mm, [0.3, 0.4, 0.0, 0.1])
    assert v.rmse_mm == pytest.approx(np.sqrt((0.09 + 0.16 + 0.01) / 4))
    np.testing.assert_allclose(v.rmse_axis_mm, np.sqrt(np.array([0.01, 0.16, 0.09]) / 4))
    assert v.max_error_mm == pytest.approx(0.4) and v.max_index == 1
    assert v.passed is False and v.n_within_tolerance == 3
    assert verify(np.eye(4), robot, tracker, tolerance_mm=0.5).passed is True
    assert verify(np.eye(4), robot, tracker).passed is None




@pytest.mark.slow
def test_joint_fit_and_tcp_are_unbiased() -> None:
    """Over 200 simulated runs the mean error of each of the 9 joint-fit parameters, and of the
    distance-principle TCP, is within 3.5 standard errors of 0 (standard errors from the spread
    of the runs themselves, not from the reported covariance). A bias of 0.3σ on one parameter
    would show as 4.2 standard errors."""
    sigma = 0.02
    noise = TrackerNoise.isotropic(sigma)
    devs, tcp_devs = [], []
    for seed in range(200):
        meas, truth = synthetic_run(500 + seed, sigma=sigma)
        cal = calibrate(meas, noise=noise)
        d_th = Rotation.from_matrix(truth[:3, :3] @ cal.tracker_from_base[:3, :3].T).as_rotvec()
        devs.append(np.hstack([d_th, cal.tracker_from_base[:3, 3] - truth[:3, 3], cal.tcp_mm - TRUE_TCP]))
        it = meas.indices("tcp")
        est = tcp_distance_principle(meas.base_from_flange[it], meas.tracker_mm[it], TRUE_R.as_matrix())
        tcp_devs.append(est.tcp_mm - TRUE_TCP)
    for name, dev in (("joint fit (rot, t, tcp)", np.array(devs)),
                      ("distance-principle TCP", np.array(tcp_devs))):
        z = dev.mean(axis=0) / (dev.std(axis=0, ddof=1) / np.sqrt(len(dev)))
        assert np.all(np.abs(z) < 3.5), (name, np.round(z, 2))


def test_the_solver_takes_a_stack_of_poses() -> None:
    """A ``Poses`` stack is what the solver computes on: the same TCP and the same measurements
    as from the list of ``Pose`` or the (n, 4, 4) matrices, the truth recovered."""
    from robcal.geometry import Poses

    meas, _ = synthetic_run(1, sigma=0.0)
    it = meas.indices("tcp")
    matrices = meas.base_from_flange[it]
    stack = Poses.from_matrix(matrices)
    est = tcp_distance_principle(stack, meas.tracker_mm[it], TRUE_R.as_matrix())
    np.testing.assert_allclose(est.tcp_mm, TRUE_TCP, atol=1e-8)
    from_list = tcp_distance_principle(list(stack), meas.tracker_mm[it], TRUE_R.as_matrix())
    assert np.array_equal(est.tcp_mm, from_list.tcp_mm)
    again = Measurements.from_poses(list(meas.phases), Poses.from_matrix(meas.base_from_flange),
                                    meas.tracker_mm)
    assert np.array_equal(again.base_from_flange, meas.base_from_flange)
