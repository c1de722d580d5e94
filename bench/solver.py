#!/usr/bin/env python3
"""Solver benchmark: efficiency against the Cramér-Rao bound, time per fit, Monte Carlo time,
and how time and peak memory grow with the number of point pairs (10² … 10⁶).

    python bench/solver.py                    (uses the installed robcal)
    python bench/solver.py --max-pairs 100000 (stop the growth table earlier; 10⁶ takes minutes)

Targets (issue 2): joint fit of 50 points ≤ 20 ms; 10 000 Monte Carlo draws ≤ 2 s.
The bound is computed here from the noise model (range σ 10 µm, angle σ 10 µrad, tracker 8 m
away); the efficiency is 6 / mean(δᵀ F δ) over simulated draws (1 for an efficient estimator).
"""

from __future__ import annotations

import argparse
import time
import tracemalloc

import numpy as np
from scipy.spatial.transform import Rotation

from robcal.solver import Pose, TrackerNoise, adjust_joint, fit_rigid, fit_rigid_batch, monte_carlo_rigid
from robcal.solver.joint import joint_model
from robcal.solver.montecarlo import run_monte_carlo

SR, SA = 0.010, 10e-6


def cell(n: int, dist: float = 8000.0, angle_deg: float = 120.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    ax = np.array([0.1, -0.2, 1.0]) / np.linalg.norm([0.1, -0.2, 1.0])
    r = Rotation.from_rotvec(np.radians(angle_deg) * ax).as_matrix()
    robot = rng.uniform(-600, 600, (n, 3)) + np.array([1500.0, 0.0, 600.0])
    t = np.array([dist, 500.0, 300.0]) - r @ robot.mean(axis=0)
    return rng, r, t, robot


def spherical_noise(rng, y: np.ndarray, draws: int) -> np.ndarray:
    r = np.linalg.norm(y, axis=-1)
    hz = np.arctan2(y[..., 1], y[..., 0])
    v = np.arccos(y[..., 2] / r)
    s = np.stack([r, hz, v], -1)[None] + rng.standard_normal((draws, *y.shape)) * np.array([SR, SA, SA])
    r, hz, v = s[..., 0], s[..., 1], s[..., 2]
    return np.stack([r * np.sin(v) * np.cos(hz), r * np.sin(v) * np.sin(hz), r * np.cos(v)], -1)


def efficiency_table() -> None:
    noise = TrackerNoise(range_mm=SR, angle_rad=SA)
    rng, r, t, robot = cell(20)
    y = robot @ r.T + t
    cov = noise.covariance(y)
    f = np.zeros((6, 6))
    for x, c in zip(robot, cov, strict=True):
        u = r @ x
        a = np.hstack([-np.array([[0, -u[2], u[1]], [u[2], 0, -u[0]], [-u[1], u[0], 0]]), np.eye(3)])
        f += a.T @ np.linalg.inv(c) @ a
    draws = 10000
    ys = spherical_noise(rng, y, draws)
    print(
        f"Efficiency vs the Cramér-Rao bound (20 points, tracker 8 m, range σ {SR * 1e3:g} µm, "
        f"angle σ {SA * 1e6:g} µrad, {draws} draws; 1 = efficient):"
    )
    for method in ("optimal", "kabsch", "cayley"):
        rb, tb = fit_rigid_batch(robot, ys, method=method, noise=noise)
        dth = Rotation.from_matrix(rb @ r.T).as_rotvec()
        dev = np.hstack([dth, tb - t])
        e = 6.0 / np.mean(np.einsum("ni,ij,nj->n", dev, f, dev))
        per = np.diag(np.linalg.inv(f)) / dev.var(axis=0)
        print(
            f"  {method:8s} overall {e:6.3f}   per parameter (rx ry rz tx ty tz) "
            + " ".join(f"{v:5.3f}" for v in per)
        )


def timing(fn, repeat: int) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(repeat):
        fn()
    return (time.perf_counter() - t0) / repeat


def fit_times() -> None:
    noise = TrackerNoise(range_mm=SR, angle_rad=SA)
    print("Time per fit (ms), with the gross-error test and covariance:")
    print("  points   fit_rigid optimal   kabsch   cayley   joint (R, t, TCP)")
    for n in (10, 50, 500):
        rng, r, t, robot = cell(n)
        y = spherical_noise(rng, robot @ r.T + t, 1)[0]
        row = []
        for method in ("optimal", "kabsch", "cayley"):
            row.append(
                timing(lambda m=method: fit_rigid(robot, y, method=m, noise=noise), 20 if n < 500 else 5)  # noqa: B023 (called at once)
            )
        # joint: flange poses with varied orientation, the same reflector offset
        rot = Rotation.random(n, random_state=n).as_matrix() if n else None
        tcp = np.array([-12.0, -60.0, 73.0])
        flange = robot - np.einsum("nij,j->ni", rot, tcp)
        poses = np.zeros((n, 4, 4))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = flange
        poses[:, 3, 3] = 1
        start = Pose(r, t)
        tj = timing(
            lambda: adjust_joint(
                poses, y, initial_tracker_from_base=start, initial_tcp_mm=tcp + 1.0, noise=noise  # noqa: B023
            ),
            20 if n < 500 else 5,
        )
        print(
            f"  {n:6d}   {row[0] * 1e3:17.2f}   {row[1] * 1e3:6.2f}   {row[2] * 1e3:6.2f}   {tj * 1e3:8.2f}"
            + ("   (target ≤ 20 ms)" if n == 50 else "")
        )


def mc_times() -> None:
    noise = TrackerNoise(range_mm=SR, angle_rad=SA)
    rng, r, t, robot = cell(50)
    y = spherical_noise(rng, robot @ r.T + t, 1)[0]
    fit = fit_rigid(robot, y, noise=noise)
    t0 = time.perf_counter()
    mc = monte_carlo_rigid(fit, robot, draws=10000, seed=1)
    dt = time.perf_counter() - t0
    print(
        f"Monte Carlo, rigid fit of 50 points, 10 000 draws: {dt:.2f} s (target ≤ 2 s); "
        f"σ_MC/σ_lin {' '.join(f'{v:.3f}' for v in mc.std_ratio)}"
    )
    rot = Rotation.random(50, random_state=3).as_matrix()
    tcp = np.array([-12.0, -60.0, 73.0])
    poses = np.zeros((50, 4, 4))
    poses[:, :3, :3] = rot
    poses[:, :3, 3] = robot - np.einsum("nij,j->ni", rot, tcp)
    poses[:, 3, 3] = 1
    j = adjust_joint(poses, y, initial_tracker_from_base=Pose(r, t), initial_tcp_mm=tcp, noise=noise)
    t0 = time.perf_counter()
    mcj = run_monte_carlo(
        joint_model(poses),
        j.tracker_from_base[:3, :3],
        j.tracker_from_base[:3, 3],
        j.tcp_mm,
        noise,
        j.sigma0_mm,
        j.covariance,
        draws=10000,
        seed=2,
    )
    dt = time.perf_counter() - t0
    print(
        f"Monte Carlo, joint adjustment of 50 points (9 parameters), 10 000 draws: {dt:.2f} s; "
        f"σ_MC/σ_lin {' '.join(f'{v:.3f}' for v in mcj.std_ratio)}"
    )


def measured(fn) -> tuple[float, float]:
    """(wall time s, peak traced memory MB) of one call (tracemalloc sees numpy's buffers)."""
    tracemalloc.start()
    t0 = time.perf_counter()
    fn()
    dt = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return dt, peak / 1e6


def growth(max_pairs: int) -> None:
    """Every fit with its robust start, gross-error test and covariance must be O(n) in memory
    (issue 10): the peak per pair must stay flat from 10³ to 10⁶ pairs, the time near linear."""
    noise = TrackerNoise(range_mm=SR, angle_rad=SA)
    print("Growth with the number of pairs: wall time s / peak memory MB (bytes per pair)")
    print("  pairs      fit_rigid optimal          kabsch                   cayley                   joint")
    n = 100
    while n <= max_pairs:
        rng, r, t, robot = cell(n)
        y = spherical_noise(rng, robot @ r.T + t, 1)[0]
        cols = [measured(lambda m=method: fit_rigid(robot, y, method=m, noise=noise))  # noqa: B023
                for method in ("optimal", "kabsch", "cayley")]
        rot = Rotation.random(n, random_state=3).as_matrix()
        tcp = np.array([-12.0, -60.0, 73.0])
        poses = np.zeros((n, 4, 4))
        poses[:, :3, :3] = rot
        poses[:, :3, 3] = robot - np.einsum("nij,j->ni", rot, tcp)
        poses[:, 3, 3] = 1
        start = Pose(r, t)
        cols.append(measured(lambda p=poses, yy=y, s=start, c=tcp + 1.0: adjust_joint(
            p, yy, initial_tracker_from_base=s, initial_tcp_mm=c, noise=noise)))
        print(f"  {n:8d}" + "".join(f"   {dt:7.3f} s {mb:7.1f} MB ({mb * 1e6 / n:5.0f})" for dt, mb in cols),
              flush=True)
        n *= 10


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-pairs", type=int, default=1_000_000, help="largest size of the growth table")
    args = ap.parse_args()
    efficiency_table()
    print()
    fit_times()
    print()
    mc_times()
    print()
    growth(args.max_pairs)
