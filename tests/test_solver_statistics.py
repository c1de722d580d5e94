"""Statistical behaviour of the rigid fits against the test's own noise model and bound.

The noise is generated here in spherical coordinates (range, horizontal angle, zenith angle),
and the Cramér-Rao bound is computed here from that model: the library's code is only the
estimator under test. Seeded; thresholds are several standard errors from the expected value.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robcal.solver import TrackerNoise, fit_rigid, fit_rigid_batch, monte_carlo_rigid

RANGE_SIGMA = 0.010  # mm
ANGLE_SIGMA = 10e-6  # rad


def to_sph(p: np.ndarray) -> np.ndarray:
    r = np.linalg.norm(p, axis=-1)
    return np.stack([r, np.arctan2(p[..., 1], p[..., 0]), np.arccos(p[..., 2] / r)], axis=-1)


def to_xyz(s: np.ndarray) -> np.ndarray:
    r, hz, v = s[..., 0], s[..., 1], s[..., 2]
    return np.stack([r * np.sin(v) * np.cos(hz), r * np.sin(v) * np.sin(hz), r * np.cos(v)], axis=-1)


def model_cov(p: np.ndarray, sr: float, sa: float) -> np.ndarray:
    """Σ = J diag(σr², σa², σa²) Jᵀ with J the numerical Jacobian of the spherical map."""
    s = to_sph(p)
    out = np.empty((p.shape[0], 3, 3))
    for i, si in enumerate(s):
        j = np.empty((3, 3))
        for k in range(3):
            h = np.zeros(3)
            h[k] = 1e-7 * (1.0 if k else max(si[0], 1.0))
            j[:, k] = (to_xyz(si + h) - to_xyz(si - h)) / (2 * h[k])
        out[i] = j @ np.diag([sr**2, sa**2, sa**2]) @ j.T
    return out


def crb_information(r: np.ndarray, robot: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """Fisher information of (δθ left, δt) for y = R x + t + ε, ε ~ N(0, Σ_i)."""
    f = np.zeros((6, 6))
    for x, c in zip(robot, cov, strict=True):
        u = r @ x
        a = np.hstack([-np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]]), np.eye(3)])
        f += a.T @ np.linalg.inv(c) @ a
    return f


def deviations(r_hat: np.ndarray, t_hat: np.ndarray, r: np.ndarray, t: np.ndarray) -> np.ndarray:
    dth = Rotation.from_matrix(r_hat @ r.T).as_rotvec()
    return np.hstack([dth, t_hat - t])


def far_cell(seed: int, angle_deg: float = 120.0, n: int = 20, dist: float = 8000.0):
    rng = np.random.default_rng(seed)
    r = Rotation.from_rotvec(
        np.radians(angle_deg) * np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    )
    r = r.as_matrix()
    robot = rng.uniform(-600, 600, (n, 3)) + np.array([1500.0, 0.0, 600.0])
    t = np.array([dist, 500.0, 300.0]) - r @ robot.mean(axis=0)
    return rng, r, t, robot


def spherical_draws(rng, y_true: np.ndarray, draws: int, sr: float = RANGE_SIGMA, sa: float = ANGLE_SIGMA):
    s = to_sph(y_true)[None] + rng.standard_normal((draws, *y_true.shape)) * np.array([sr, sa, sa])
    return to_xyz(s)


@pytest.fixture(scope="module")
def far() -> dict:
    rng, r, t, robot = far_cell(1)
    y_true = robot @ r.T + t
    ys = spherical_draws(rng, y_true, 6000)
    cov = model_cov(y_true, RANGE_SIGMA, ANGLE_SIGMA)
    info = crb_information(r, robot, cov)
    noise = TrackerNoise(range_mm=RANGE_SIGMA, angle_rad=ANGLE_SIGMA)
    out = {"r": r, "t": t, "robot": robot, "ys": ys, "info": info, "noise": noise}
    for method in ("optimal", "kabsch"):
        rb, tb = fit_rigid_batch(robot, ys, method=method, noise=noise)
        out[method] = np.array([deviations(rb[k], tb[k], r, t) for k in range(len(ys))])
    return out


def efficiency(dev: np.ndarray, info: np.ndarray) -> float:
    """6 / mean(δᵀ F δ): 1 for an efficient estimator (δᵀFδ ~ χ²₆), < 1 otherwise."""
    return 6.0 / float(np.mean(np.einsum("ni,ij,nj->n", dev, info, dev)))


def test_noise_model_matches_the_test_model(far: dict) -> None:
    y = far["robot"] @ far["r"].T + far["t"]
    np.testing.assert_allclose(
        far["noise"].covariance(y), model_cov(y, RANGE_SIGMA, ANGLE_SIGMA), rtol=1e-5, atol=1e-12
    )


def test_optimal_reaches_the_cramer_rao_bound_far_anisotropic_tracker(far: dict) -> None:
    # 6000 draws: the standard error of the efficiency is √(1/(3·6000)) ≈ 0.0075
    e = efficiency(far["optimal"], far["info"])
    assert e >= 0.97
    assert e <= 1.03  # cannot beat the bound (beyond sampling error)


def test_kabsch_falls_short_of_the_bound_on_a_far_tracker(far: dict) -> None:
    e_k = efficiency(far["kabsch"], far["info"])
    e_o = efficiency(far["optimal"], far["info"])
    assert e_k < 0.85
    assert e_k < e_o - 0.1


def test_reported_covariance_agrees_with_scatter(far: dict) -> None:
    ys, robot, noise = far["ys"], far["robot"], far["noise"]
    for method in ("optimal", "kabsch"):
        c = fit_rigid(robot, ys[0], method=method, noise=noise).covariance
        dev = far[method]
        d2 = np.einsum("ni,ij,nj->n", dev, np.linalg.inv(c), dev)
        # mean of χ²₆ over 6000 draws: 6 ± 0.045
        assert abs(d2.mean() - 6.0) < 0.3, method
        ratio = dev.var(axis=0) / np.diag(c)
        assert np.all(np.abs(ratio - 1.0) < 0.08), (method, ratio)
    # and the optimal fit's covariance is the bound itself
    c = fit_rigid(robot, ys[0], noise=noise).covariance
    np.testing.assert_allclose(np.diag(c), np.diag(np.linalg.inv(far["info"])), rtol=0.01)


def test_estimates_are_unbiased(far: dict) -> None:
    dev = far["optimal"]
    se = dev.std(axis=0) / np.sqrt(len(dev))
    assert np.all(np.abs(dev.mean(axis=0)) < 4.5 * se)


def test_chi2_test_has_its_nominal_size(far: dict) -> None:
    ys, robot, noise = far["ys"], far["robot"], far["noise"]
    passed = [fit_rigid(robot, y, noise=noise).chi2.passed for y in ys[:300]]
    # α = 0.05: expect 95 % ± 1.3 %
    assert 0.90 <= np.mean(passed) <= 0.99
    # a model that is 2× optimistic fails it
    small = TrackerNoise(range_mm=RANGE_SIGMA / 2, angle_rad=ANGLE_SIGMA / 2)
    failed = [not fit_rigid(robot, y, noise=small).chi2.passed for y in ys[:50]]
    assert np.mean(failed) > 0.95


def test_cayley_falls_short_near_a_half_turn() -> None:
    rng = np.random.default_rng(7)
    r = Rotation.from_rotvec(np.radians(170.0) * np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0]))
    r = r.as_matrix()
    robot = rng.uniform(-500, 500, (10, 3)) + np.array([1200.0, 0.0, 500.0])
    t = np.array([2500.0, 0.0, 0.0]) - r @ robot.mean(axis=0)
    y_true = robot @ r.T + t
    ys = y_true + rng.normal(0, 0.05, (4000, 10, 3))
    err = {}
    for m in ("optimal", "cayley"):
        rb, _ = fit_rigid_batch(robot, ys, method=m)
        err[m] = np.mean(np.sum(Rotation.from_matrix(rb @ r.T).as_rotvec() ** 2, axis=1))
    # method.md: ~20-30 % larger rotation error at 150-175°; the standard error of a ratio of
    # two means of 4000 draws is ~3 %
    assert err["cayley"] > 1.12 * err["optimal"]
    # and at a small angle it is as good as optimal
    r10 = Rotation.from_rotvec(np.radians(10.0) * np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0]))
    y10 = robot @ r10.as_matrix().T + t + rng.normal(0, 0.05, (4000, 10, 3))
    e10 = {}
    for m in ("optimal", "cayley"):
        rb, _ = fit_rigid_batch(robot, y10, method=m)
        e10[m] = np.mean(np.sum(Rotation.from_matrix(rb @ r10.as_matrix().T).as_rotvec() ** 2, axis=1))
    assert e10["cayley"] < 1.05 * e10["optimal"]


def test_cayley_reported_covariance_agrees_with_scatter() -> None:
    rng = np.random.default_rng(8)
    r = Rotation.from_rotvec(np.radians(150.0) * np.array([0.0, 0.0, 1.0])).as_matrix()
    robot = rng.uniform(-500, 500, (8, 3)) + np.array([1200.0, 0.0, 500.0])
    t = np.array([2500.0, 0.0, 0.0]) - r @ robot.mean(axis=0)
    ys = robot @ r.T + t + rng.normal(0, 0.05, (4000, 8, 3))
    rb, tb = fit_rigid_batch(robot, ys, method="cayley")
    dev = np.array([deviations(rb[k], tb[k], r, t) for k in range(len(ys))])
    c = fit_rigid(robot, ys[0], method="cayley", noise=TrackerNoise.isotropic(0.05)).covariance
    ratio = dev.var(axis=0) / np.diag(c)
    assert np.all(np.abs(ratio - 1.0) < 0.1), ratio


def test_monte_carlo_agrees_with_the_linearised_covariance(far: dict) -> None:
    fit = fit_rigid(far["robot"], far["ys"][0], noise=far["noise"])
    mc = monte_carlo_rigid(fit, far["robot"], draws=3000, seed=3)
    assert mc.agrees
    assert np.all(np.abs(mc.std_ratio - 1.0) < 0.08)
    # unknown noise: simulated with the a-posteriori σ0
    fit_u = fit_rigid(far["robot"], far["ys"][1])
    mc_u = monte_carlo_rigid(fit_u, far["robot"], draws=2000, seed=4)
    assert mc_u.agrees
    # the interval covers ±1.96 σ
    lo, hi = mc.interval_95[:, 0], mc.interval_95[:, 1]
    np.testing.assert_allclose(hi - lo, 2 * 1.96 * np.sqrt(np.diag(fit.covariance)), rtol=0.1)


# ---- gross errors --------------------------------------------------------------------------------


@pytest.mark.parametrize("known", [True, False])
def test_gross_error_is_flagged_and_rejected_on_request(known: bool) -> None:
    rng = np.random.default_rng(9)
    r = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    robot = rng.uniform(-500, 500, (12, 3))
    t = np.array([3000.0, 100.0, -200.0])
    tracker = robot @ r.T + t + rng.normal(0, 0.02, (12, 3))
    tracker[4] += np.array([0.6, -0.5, 0.4])  # 0.9 mm, a reflector not seated
    noise = TrackerNoise.isotropic(0.02) if known else None
    kept = fit_rigid(robot, tracker, noise=noise)
    assert kept.outliers == (4,)
    assert kept.used.all()
    rej = fit_rigid(robot, tracker, noise=noise, reject_outliers=True)
    assert rej.outliers == (4,)
    assert not rej.used[4] and rej.used.sum() == 11
    assert np.linalg.norm(rej.translation_mm - t) < np.linalg.norm(kept.translation_mm - t)
    assert np.abs(Rotation.from_matrix(rej.rotation @ r.T).as_rotvec()).max() < 1e-4
    # the rejected point's residual is still reported
    assert np.linalg.norm(rej.residuals_mm[4]) > 0.7


def test_two_gross_errors_are_both_flagged() -> None:
    rng = np.random.default_rng(10)
    robot = rng.uniform(-500, 500, (15, 3))
    tracker = robot + 2000.0 + rng.normal(0, 0.02, (15, 3))
    tracker[2] += [0.0, 0.0, 1.0]
    tracker[11] += [0.5, 0.5, 0.0]
    fit = fit_rigid(robot, tracker, noise=TrackerNoise.isotropic(0.02))
    assert fit.outliers == (2, 11)


def test_false_alarm_rate_is_low() -> None:
    rng = np.random.default_rng(12)
    robot = rng.uniform(-500, 500, (12, 3))
    noise = TrackerNoise.isotropic(0.02)
    alarms = 0
    for _ in range(200):
        tracker = robot + 1000.0 + rng.normal(0, 0.02, (12, 3))
        alarms += bool(fit_rigid(robot, tracker, noise=noise).outliers)
    # family-wise α = 0.01 → expect ~2 of 200
    assert alarms <= 8
