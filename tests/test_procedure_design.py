"""Plan design: predicted uncertainty matches a Monte Carlo of the model; generated sets help."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from robcal.procedure.config import GenerateConfig, load_config
from robcal.procedure.design import compare_with_paper, paper_tcp_set, predicted_sigmas
from robcal.procedure.plans import axis_targets, resolve_targets

DATA = Path(__file__).parent / "procedure_data"


def _fit(poses, y, x0):
    rs = np.array([p.rotation for p in poses])
    ts = np.array([p.translation_mm for p in poses])

    def res(v):
        r = Rotation.from_rotvec(v[:3]).as_matrix()
        b = np.einsum("nij,j->ni", rs, v[6:]) + ts
        return (b @ r.T + v[3:6] - y).ravel()

    return least_squares(res, x0, method="lm").x


def test_predicted_tcp_sigma_matches_monte_carlo_scatter() -> None:
    cfg = load_config(DATA / "minimal.toml")
    home = cfg.procedure.home
    poses = [t.pose for t in axis_targets(home, 300.0)] + paper_tcp_set(home)
    tcp = np.array([10.0, -5.0, 90.0])
    r_true = Rotation.from_euler("z", -150, degrees=True).as_matrix()
    t_true = np.array([2900.0, -50.0, 750.0])
    sigma = 0.02
    rng = np.random.default_rng(5)
    clean = np.array([r_true @ (p.rotation @ tcp + p.translation_mm) + t_true for p in poses])
    x0 = np.r_[Rotation.from_matrix(r_true).as_rotvec(), t_true, tcp]
    est = np.array([_fit(poses, clean + rng.normal(0, sigma, clean.shape), x0)
                    for _ in range(300)])
    empirical = float(np.sqrt(est[:, 6:].var(axis=0).sum()))
    predicted = predicted_sigmas(poses, tcp, sigma)["tcp_mm"]
    # 300 draws: the variance sum's relative standard error is about 5 %; allow 15 % on σ
    assert abs(empirical / predicted - 1.0) < 0.15, (empirical, predicted)


def test_same_orientation_cannot_determine_the_tcp() -> None:
    cfg = load_config(DATA / "minimal.toml")
    poses = [t.pose for t in axis_targets(cfg.procedure.home, 300.0)]
    assert predicted_sigmas(poses, np.zeros(3), 0.02)["tcp_mm"] == np.inf


def test_generated_tcp_poses_save_moves_against_the_paper_set() -> None:
    cfg = load_config(DATA / "minimal.toml")
    sample = resolve_targets(cfg.procedure)["sample"]
    gen = GenerateConfig(count=10, region_min_mm=(1000, -300, 800), region_max_mm=(1400, 300, 1200),
                         tilt_deg=30.0, seed=1)
    c = compare_with_paper(cfg.procedure, gen, sample)
    assert c.generated_moves_needed is not None and c.generated_moves_needed < 10
    assert c.generated_sigmas["tcp_mm"] <= c.reference_sigmas["tcp_mm"]
    assert c.saved_moves == 10 - c.generated_moves_needed
    assert "moves saved" in c.sentence()
