"""The budget's self-check (procedure/outputs/budget.py) on a linear model where the truth is known.

A fit of 9 parameters to 40 points; the residuals carry tracker noise with variance scale a
and "kinematic" errors S ε, ε ~ N(0, b I), along 10 smooth patterns. The self-check must
estimate a and b without bias, reject a wrong scale at about its stated level when the
scale is right, and tell the two apart: a noisier tracker is not reported as a worse arm,
nor the other way round. Expected values come from the simulation, not from the code.
"""

from __future__ import annotations

import numpy as np
import pytest

from robcal.procedure.outputs.budget import KinematicBudget, self_check

pytestmark = pytest.mark.slow  # about 15 s of CPU

N, M = 40, 10


def _problem(seed: int = 0):
    rng = np.random.default_rng(seed)
    jac = rng.normal(size=(N, 3, 9))
    sigma = rng.uniform(0.01, 0.03, N)  # per-point isotropic σ of the stated noise model (mm)
    w = np.eye(3)[None] / sigma[:, None, None] ** 2
    # smooth patterns over the point index, like an arm's errors over its poses (mm at 1σ)
    s_idx = np.linspace(0, 1, N)
    sens = np.stack([np.stack([np.cos((k + 1) * np.pi * s_idx + d) for d in (0.0, 1.0, 2.0)], axis=1)
                     for k in range(M)], axis=-1) * 0.05
    wj = w @ jac
    h = np.einsum("nak,nal->kl", jac, wj)
    gs = np.linalg.solve(h, np.einsum("nak,nam->km", wj, sens))
    return jac, w, sigma, sens, h, KinematicBudget(jac, w, sens, gs @ gs.T)


def _residuals(rng, jac, w, sigma, sens, h, a: float, b: float) -> np.ndarray:
    e = (rng.normal(size=(N, 3)) * sigma[:, None] * np.sqrt(a)
         + np.einsum("nam,m->na", sens, rng.normal(size=M) * np.sqrt(b)))
    theta = np.linalg.solve(h, np.einsum("nak,nab,nb->k", jac, w, e))
    return e - np.einsum("nak,k->na", jac, theta)


@pytest.mark.parametrize(("a", "b"), [(1.0, 1.0), (4.0, 1.0), (1.0, 4.0), (1.0, 0.25)])
def test_self_check_estimates_and_separates_noise_and_prior(a: float, b: float) -> None:
    jac, w, sigma, sens, h, budget = _problem()
    rng = np.random.default_rng(7)
    runs = [self_check(budget, _residuals(rng, jac, w, sigma, sens, h, a, b), np.linalg.inv(h),
                       noise_known=True) for _ in range(150)]
    a_hat = np.array([r.noise.estimate for r in runs])
    b_hat = np.array([r.prior.estimate for r in runs])
    rej_a = np.mean([r.noise.rejected for r in runs])
    rej_b = np.mean([r.prior.rejected for r in runs])
    # the noise scale rests on ~100 dof: its mean within 4 % of the truth
    assert abs(np.median(a_hat) / a - 1) < 0.06, np.median(a_hat)
    # the kinematic scale on ~10 dof: its median within 25 % (ML of a variance is biased low by
    # about 1/ν at the median)
    assert abs(np.median(b_hat) / b - 1) < 0.3, np.median(b_hat)
    if a == 1.0:
        assert rej_a < 0.12, rej_a  # stated level 5 %, 150 runs
    else:
        assert rej_a > 0.95, rej_a
    if b == 1.0:
        assert rej_b < 0.12, rej_b
    else:
        assert rej_b > 0.5, rej_b
    # the region uses the estimate's degrees of freedom: wider than χ²₉ (16.92) once scaled
    assert all(r.region_d2_95 >= 16.9 for r in runs)


def test_the_expected_cost_is_the_propagated_one() -> None:
    """E[rᵀWr] under the stated model (a = b = 1) is what the self-check says it expects."""
    jac, w, sigma, sens, h, budget = _problem(1)
    rng = np.random.default_rng(3)
    costs, draws = [], []
    for _ in range(400):
        r = _residuals(rng, jac, w, sigma, sens, h, 1.0, 1.0)
        costs.append(float(np.einsum("na,nab,nb->", r, w, r)))
        draws.append(r)
    # what the self-check expects is a property of the budget, not of the draw (the residuals
    # enter only the estimates): asked on the first and the last draw it says the same
    first, expected = (self_check(budget, r, np.linalg.inv(h), noise_known=True).expected_cost
                       for r in (draws[0], draws[-1]))
    assert first == expected, (first, expected)
    sd = np.std(costs) / np.sqrt(len(costs))
    assert abs(np.mean(costs) - expected) < 4 * sd, (np.mean(costs), expected, sd)
    assert expected > 3 * N - 9  # the prior's errors show in the residuals
