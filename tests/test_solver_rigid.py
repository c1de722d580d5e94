"""fit_rigid: the paper's Table 1, synthetic truth, half-turns, invariances, degenerate input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from robcal.errors import DegenerateGeometryError, SolverError
from robcal.solver import RigidFit, TrackerNoise, fit_rigid, fit_rigid_batch

FIXTURE = Path(__file__).parent / "fixtures" / "paper_table1.csv"

# The paper's printed T (Yang et al. 2018, section 5); it maps tracker {L} into base {B}.
PAPER_T_B_FROM_L = np.array(
    [
        [-0.866831636, 0.498565472, -0.00594847, 2599.553058],
        [-0.498576612, -0.866845517, 0.00045985, -363.6409589],
        [-0.004927139, 0.003364381, 0.999982202, -747.2897101],
        [0.0, 0.0, 0.0, 1.0],
    ]
)


def table1() -> tuple[np.ndarray, np.ndarray]:
    rows = [ln for ln in FIXTURE.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    assert rows[0].split(",")[1:] == ["robot_x", "robot_y", "robot_z", "tracker_x", "tracker_y", "tracker_z"]
    d = np.array([[float(v) for v in ln.split(",")] for ln in rows[1:]])
    assert d.shape == (30, 7)
    return d[:, 1:4], d[:, 4:7]


def rmse3d(r: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(r**2, axis=1))))


# ---- the paper's data ------------------------------------------------------------------------


def test_table1_fixture_matches_the_paper_matrix() -> None:
    # The paper's T maps tracker points onto robot points: 0.896 mm 3D, 0.517 mm per axis (method.md).
    robot, tracker = table1()
    pred = tracker @ PAPER_T_B_FROM_L[:3, :3].T + PAPER_T_B_FROM_L[:3, 3]
    err = robot - pred
    assert rmse3d(err) == pytest.approx(0.896, abs=0.001)
    assert np.sqrt(np.mean(err**2)) == pytest.approx(0.517, abs=0.001)


@pytest.mark.parametrize("method", ["optimal", "kabsch"])
def test_table1_reaches_the_least_squares_optimum(method: str) -> None:
    robot, tracker = table1()
    fit = fit_rigid(robot, tracker, method=method)
    assert fit.rmse_mm == pytest.approx(0.6728, abs=5e-5)
    # residuals are per point, in input order, and give the RMSE
    assert fit.residuals_mm.shape == (30, 3)
    pred = robot @ fit.rotation.T + fit.translation_mm
    np.testing.assert_allclose(fit.residuals_mm, tracker - pred, atol=1e-9)
    assert rmse3d(fit.residuals_mm) == pytest.approx(fit.rmse_mm, rel=1e-12)


def test_table1_optimal_beats_the_paper_matrix_and_inverts_to_it() -> None:
    robot, tracker = table1()
    fit = fit_rigid(robot, tracker)
    b_from_l = fit.base_from_tracker
    # same direction as the paper's T: close to it (the paper's was fitted on other points)
    assert np.abs(b_from_l[:3, :3] - PAPER_T_B_FROM_L[:3, :3]).max() < 0.01
    assert np.abs(b_from_l[:3, 3] - PAPER_T_B_FROM_L[:3, 3]).max() < 20.0
    # any perturbation of the optimum makes the RMSE worse
    for d in np.eye(6) * 1e-4:
        r = Rotation.from_rotvec(d[:3]).as_matrix() @ fit.rotation
        t = fit.translation_mm + d[3:] * 100
        assert rmse3d(tracker - (robot @ r.T + t)) > fit.rmse_mm


def test_table1_cayley_is_worse_than_optimal() -> None:
    robot, tracker = table1()
    fit = fit_rigid(robot, tracker, method="cayley")
    assert fit.rmse_mm > 0.6728 + 0.05  # the base is rotated ~150°, where Cayley is poor
    # the paper's (a, b, c) are (v_x, −v_y, v_z) of the Cayley/Gibbs vector v = tan(θ/2)·n of the
    # fitted rotation (θ n its rotation vector)
    assert fit.cayley_parameters is not None
    a, b, c = fit.cayley_parameters
    rotvec = Rotation.from_matrix(fit.rotation).as_rotvec()
    theta = np.linalg.norm(rotvec)
    np.testing.assert_allclose([a, -b, c], np.tan(theta / 2) * rotvec / theta, rtol=1e-9)


def test_table1_outliers_listed_but_kept_unless_rejected() -> None:
    robot, tracker = table1()
    fit = fit_rigid(robot, tracker)
    assert fit.used.all()
    # row 19 (0-based 18) has a 2 mm residual, many times the others: it must be flagged
    assert 18 in fit.outliers
    rej = fit_rigid(robot, tracker, reject_outliers=True)
    assert set(rej.outliers) >= {18}
    assert not rej.used[list(rej.outliers)].any()
    assert rej.rmse_mm < fit.rmse_mm


# ---- synthetic truth ---------------------------------------------------------------------------


def make_cell(rng: np.random.Generator, angle_deg: float, n: int = 20, dist_mm: float = 3000.0):
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    r = Rotation.from_rotvec(np.radians(angle_deg) * axis).as_matrix()
    robot = rng.uniform(-600, 600, (n, 3)) + np.array([1200.0, 0.0, 500.0])
    t = np.array([dist_mm, 200.0, 100.0]) - r @ robot.mean(axis=0)
    return r, t, robot


@pytest.mark.parametrize("angle", [0.0, 30.0, 120.0, 179.0, 180.0])
@pytest.mark.parametrize("method", ["optimal", "kabsch"])
def test_recovers_known_pose_exactly_without_noise(angle: float, method: str) -> None:
    rng = np.random.default_rng(int(angle))
    r, t, robot = make_cell(rng, angle)
    tracker = robot @ r.T + t
    fit = fit_rigid(robot, tracker, method=method)
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)
    np.testing.assert_allclose(fit.translation_mm, t, atol=1e-6)
    assert fit.rmse_mm < 1e-6


def test_cayley_recovers_moderate_rotations_and_refuses_a_half_turn() -> None:
    rng = np.random.default_rng(5)
    r, t, robot = make_cell(rng, 60.0)
    fit = fit_rigid(robot, robot @ r.T + t, method="cayley")
    np.testing.assert_allclose(fit.rotation, r, atol=1e-9)
    r180 = Rotation.from_rotvec(np.pi * np.array([0.0, 0.6, 0.8])).as_matrix()
    with pytest.raises(SolverError, match="half-turn"):
        fit_rigid(robot, robot @ r180.T + t, method="cayley")
    # the optimal fit has no trouble there
    fit = fit_rigid(robot, robot @ r180.T + t)
    np.testing.assert_allclose(fit.rotation, r180, atol=1e-9)


def test_fit_result_is_frozen_and_readonly() -> None:
    robot, tracker = table1()
    fit = fit_rigid(robot, tracker)
    assert isinstance(fit, RigidFit)
    with pytest.raises(AttributeError):
        fit.rmse_mm = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError, match="read-only"):
        fit.tracker_from_base[0, 0] = 1.0
    assert fit.covariance.shape == (6, 6)
    np.testing.assert_allclose(fit.covariance, fit.covariance.T)
    assert np.all(np.linalg.eigvalsh(fit.covariance) > 0)


def test_batch_fit_equals_single_fits() -> None:
    rng = np.random.default_rng(11)
    r, t, robot = make_cell(rng, 140.0, n=12, dist_mm=6000.0)
    noise = TrackerNoise(range_mm=0.01, angle_rad=1e-5)
    ys = robot @ r.T + t + rng.normal(0, 0.05, (8, 12, 3))
    for method in ("optimal", "kabsch", "cayley"):
        rb, tb = fit_rigid_batch(robot, ys, method=method, noise=noise)
        for k in range(8):
            f = fit_rigid(robot, ys[k], method=method, noise=noise)
            np.testing.assert_allclose(rb[k], f.rotation, atol=1e-10)
            np.testing.assert_allclose(tb[k], f.translation_mm, atol=1e-7)


# ---- invariances (hypothesis) -------------------------------------------------------------------

rotvecs = st.tuples(*[st.floats(-1, 1)] * 3).filter(lambda v: np.linalg.norm(v) > 1e-3)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 2**31 - 1),
    axis=rotvecs,
    angle=st.one_of(st.floats(0.0, np.pi), st.floats(np.pi - 1e-4, np.pi)),
    shift=st.tuples(*[st.floats(-5000, 5000)] * 3),
)
def test_fit_is_equivariant_to_a_rigid_change_of_tracker_frame(seed, axis, angle, shift) -> None:
    """Moving the tracker frame by G moves the fitted pose by G and leaves the residuals' norms."""
    rng = np.random.default_rng(seed)
    r, t, robot = make_cell(rng, 90.0, n=8)
    tracker = robot @ r.T + t + rng.normal(0, 0.3, (8, 3))
    g = Rotation.from_rotvec(angle * np.asarray(axis) / np.linalg.norm(axis)).as_matrix()
    s = np.asarray(shift)
    a = fit_rigid(robot, tracker)
    b = fit_rigid(robot, tracker @ g.T + s)
    np.testing.assert_allclose(b.rotation, g @ a.rotation, atol=1e-8)
    np.testing.assert_allclose(b.translation_mm, g @ a.translation_mm + s, atol=1e-5)
    np.testing.assert_allclose(b.errors_mm, a.errors_mm, atol=1e-6)
    assert b.rmse_mm == pytest.approx(a.rmse_mm, abs=1e-8)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31 - 1), perm_seed=st.integers(0, 1000))
def test_fit_is_invariant_to_point_order_and_base_frame_change(seed, perm_seed) -> None:
    rng = np.random.default_rng(seed)
    r, t, robot = make_cell(rng, 170.0, n=9)
    tracker = robot @ r.T + t + rng.normal(0, 0.2, (9, 3))
    a = fit_rigid(robot, tracker)
    perm = np.random.default_rng(perm_seed).permutation(9)
    b = fit_rigid(robot[perm], tracker[perm])
    np.testing.assert_allclose(b.tracker_from_base, a.tracker_from_base, atol=1e-7)
    np.testing.assert_allclose(b.residuals_mm, a.residuals_mm[perm], atol=1e-7)
    # re-expressing the robot points in another base frame H: tracker_from_base' = T H⁻¹
    h = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    c = fit_rigid(robot @ h.T + 100.0, tracker)
    np.testing.assert_allclose(c.rotation, a.rotation @ h.T, atol=1e-8)
    assert c.rmse_mm == pytest.approx(a.rmse_mm, abs=1e-8)


# ---- degenerate and bad input -----------------------------------------------------------------------


def test_too_few_points_raise() -> None:
    with pytest.raises(DegenerateGeometryError, match="at least 3"):
        fit_rigid(np.array([[0.0, 0, 0], [1, 0, 0]]), np.zeros((2, 3)))


def test_collinear_points_raise() -> None:
    line = np.outer(np.linspace(0, 1000, 6), [1.0, 2.0, 3.0])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        fit_rigid(line, line + 5.0)
    with pytest.raises(DegenerateGeometryError, match="coincide"):
        fit_rigid(np.ones((5, 3)), np.ones((5, 3)))


def test_bad_arrays_raise() -> None:
    robot, tracker = table1()
    with pytest.raises(SolverError, match="differ"):
        fit_rigid(robot, tracker[:-1])
    bad = tracker.copy()
    bad[3, 1] = np.nan
    with pytest.raises(SolverError, match="point 3"):
        fit_rigid(robot, bad)
    with pytest.raises(SolverError, match="unknown fit method"):
        fit_rigid(robot, tracker, method="svd")
    with pytest.raises(SolverError, match="shape"):
        fit_rigid(robot[:, :2], tracker)
