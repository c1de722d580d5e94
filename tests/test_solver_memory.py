"""Cost that grows with the input (issue 10): a fit's memory is O(n).

A tracker in continuous mode gives thousands of points. The robust start, the gross-error test
and the covariances of every estimator must not build n×n arrays: 10⁵ pairs stay within a
fixed number of bytes per pair (an n×n×3 array of float64 would need 240 GB). Measured with
tracemalloc, which traces numpy's buffers; time is measured in bench/solver.py, not here.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from robcal.solver import Pose, TrackerNoise, adjust_joint, fit_rigid

pytestmark = pytest.mark.slow

N = 100_000
#: measured about 1.1-1.3 kB per pair (bench/solver.py); a quadratic term at 10⁵ is 10⁵ times more
BYTES_PER_PAIR = 3000


def _peak(fn) -> float:
    tracemalloc.start()
    try:
        fn()
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def _pairs(n: int):
    rng = np.random.default_rng(4)
    r = Rotation.from_rotvec([0.2, -0.4, 2.0]).as_matrix()
    robot = rng.uniform(-600, 600, (n, 3)) + np.array([1500.0, 0.0, 600.0])
    y = robot @ r.T + np.array([6000.0, 400.0, 200.0]) + rng.normal(0, 0.02, (n, 3))
    return r, robot, y


@pytest.mark.parametrize("method", ["cayley", "kabsch"])
def test_rigid_fit_of_1e5_pairs_is_linear_in_memory(method: str) -> None:
    r, robot, y = _pairs(N)
    noise = TrackerNoise(range_mm=0.01, angle_rad=10e-6)
    out = {}
    peak = _peak(lambda: out.setdefault("fit", fit_rigid(robot, y, method=method, noise=noise)))
    assert peak < BYTES_PER_PAIR * N, f"{peak / N:.0f} bytes per pair"
    fit = out["fit"]
    assert np.allclose(fit.rotation, r, atol=1e-6)
    assert np.all(np.sqrt(np.diag(fit.covariance))[3:] < 0.05)


def test_joint_fit_of_1e5_points_is_linear_in_memory() -> None:
    r, robot, y = _pairs(N)
    rot = Rotation.random(N, random_state=3).as_matrix()
    tcp = np.array([-12.0, -60.0, 73.0])
    poses = np.zeros((N, 4, 4))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = robot - np.einsum("nij,j->ni", rot, tcp)
    poses[:, 3, 3] = 1
    t = y.mean(axis=0) - r @ robot.mean(axis=0)
    out = {}
    peak = _peak(lambda: out.setdefault("fit", adjust_joint(
        poses, y, initial_tracker_from_base=Pose(r, t), initial_tcp_mm=tcp + 1.0,
        noise=TrackerNoise.isotropic(0.02))))
    assert peak < BYTES_PER_PAIR * N, f"{peak / N:.0f} bytes per pair"
    assert np.allclose(out["fit"].tcp_mm, tcp, atol=0.01)


def test_cayley_covariance_in_closed_form_matches_finite_differences() -> None:
    """The O(n) closed-form derivative of the Cayley estimator against central differences of
    the estimator itself (computed here, one coordinate at a time)."""
    from robcal.solver.estimators import cayley_batch, cayley_covariance

    rng = np.random.default_rng(2)
    x = rng.uniform(-500, 500, (15, 3))
    r = Rotation.from_rotvec([0.3, -1.2, 2.0]).as_matrix()
    y = x @ r.T + np.array([3000.0, 100.0, 200.0]) + rng.normal(0, 0.02, (15, 3))
    cov = TrackerNoise(range_mm=0.01, angle_rad=1e-5).covariance(y)
    r0, t0, _ = cayley_batch(x, y[None])
    g = np.zeros((6, 45))
    h = 1e-4
    for k in range(45):
        out = []
        for sign in (1.0, -1.0):
            yy = y.copy()
            yy[k // 3, k % 3] += sign * h
            rr, tt, _ = cayley_batch(x, yy[None])
            out.append(np.concatenate([Rotation.from_matrix(rr[0] @ r0[0].T).as_rotvec(), tt[0] - t0[0]]))
        g[:, k] = (out[0] - out[1]) / (2 * h)
    big = np.zeros((45, 45))
    for i in range(15):
        big[3 * i:3 * i + 3, 3 * i:3 * i + 3] = cov[i]
    np.testing.assert_allclose(cayley_covariance(x, y, cov), g @ big @ g.T, rtol=1e-5, atol=1e-14)


def test_monte_carlo_of_a_large_fit_batches_by_points_not_draws() -> None:
    """100 Monte Carlo draws of a 2·10⁴-point fit: each batch holds at most 10⁵ simulated
    points, so the peak stays within the per-pair bound (2000 draws at once would need 0.5 GB
    for the draws alone and several times that for the Gauss-Newton arrays)."""
    from robcal.solver import monte_carlo_rigid

    n = 20_000
    _, robot, y = _pairs(n)
    noise = TrackerNoise(range_mm=0.01, angle_rad=10e-6)
    fit = fit_rigid(robot, y, noise=noise)
    out = {}
    peak = _peak(lambda: out.setdefault("mc", monte_carlo_rigid(fit, robot, draws=100, seed=1)))
    assert peak < BYTES_PER_PAIR * N, f"{peak / 1e6:.0f} MB"
    assert out["mc"].draws == 100 and np.all(np.isfinite(out["mc"].std_ratio))
