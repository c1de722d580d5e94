"""Plan design: predicted uncertainty matches a Monte Carlo of the model; generated sets help."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from robcal.procedure.design.design import compare_with_paper, paper_tcp_set, predicted_sigmas
from robcal.procedure.design.generate import axis_targets, generate_tcp_poses
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.setup.config import GenerateConfig, load_config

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


def test_moves_saved_only_at_equal_or_better_uncertainty_on_every_parameter() -> None:
    """The generated set may claim saved moves only when no reported parameter (base rotation,
    base translation, TCP) is predicted worse than with the paper-style set. Here a few generated
    poses match the paper set's TCP σ (what the TCP-alone criterion counted as saved moves) but
    leave the base worse at every count up to 10: no moves are saved."""
    cfg = load_config(DATA / "minimal.toml")
    proc = cfg.procedure
    sample = resolve_targets(proc)["sample"]
    gen = GenerateConfig(count=10, region_min_mm=(1000, -300, 800), region_max_mm=(1400, 300, 1200),
                         tilt_deg=30.0, seed=1)
    c = compare_with_paper(proc, gen, sample)
    tcp = np.array([0.0, 0.0, 100.0])
    axes = [t.pose for t in axis_targets(proc.home, proc.axis_distance_mm)]
    common = axes + [t.pose for t in sample]
    poses = generate_tcp_poses(gen, proc.home, common=axes, tcp_guess_mm=tcp)
    per_n = [predicted_sigmas(common + poses[:n], tcp, c.sigma_mm) for n in range(1, 11)]
    tcp_alone = [n for n, s in enumerate(per_n, 1) if s["tcp_mm"] <= c.reference_sigmas["tcp_mm"]]
    assert tcp_alone and tcp_alone[0] < 10  # the old criterion would have claimed saved moves
    every = [n for n, s in enumerate(per_n, 1)
             if all(s[k] <= c.reference_sigmas[k] for k in ("rotation_arcsec", "translation_mm", "tcp_mm"))]
    if every:
        assert c.generated_moves_needed == every[0] and c.saved_moves == 10 - every[0]
        assert "moves saved" in c.sentence()
    else:
        assert c.generated_moves_needed is None and c.saved_moves is None
        assert "no moves are saved" in c.sentence()
        assert c.generated_sigmas == per_n[-1]


def _mc_sigmas(poses, tcp, sigma, draws, seed):
    """Empirical σ (root of the variance sum over 3 axes) of rotation (arcsec), translation and
    TCP (mm) over ``draws`` noisy least-squares fits of the joint model (scipy, not robcal)."""
    r_true = Rotation.from_euler("z", -150, degrees=True).as_matrix()
    t_true = np.array([2900.0, -50.0, 750.0])
    rng = np.random.default_rng(seed)
    clean = np.array([r_true @ (p.rotation @ tcp + p.translation_mm) + t_true for p in poses])
    x0 = np.r_[Rotation.from_matrix(r_true).as_rotvec(), t_true, tcp]
    est = np.array([_fit(poses, clean + rng.normal(0, sigma, clean.shape), x0) for _ in range(draws)])
    rot = Rotation.from_rotvec(est[:, :3]) * Rotation.from_matrix(r_true).inv()
    dth = rot.as_rotvec()
    return {"rotation_arcsec": float(np.sqrt(dth.var(axis=0).sum()) * 206264.806),
            "translation_mm": float(np.sqrt(est[:, 3:6].var(axis=0).sum())),
            "tcp_mm": float(np.sqrt(est[:, 6:].var(axis=0).sum()))}


def test_moves_saved_hold_in_an_independent_monte_carlo() -> None:
    """The design comparison is checked outside the product's predictor: a
    Monte Carlo of scipy least-squares fits on the reference set (axis moves, samples, the
    paper-style 10 TCP poses) and on the generated set (the same axis moves and samples, the
    first n generated poses, or all of them when no n saves moves). Every reported parameter's
    predicted σ agrees with its Monte Carlo σ, and the verdict (moves saved or not) holds in it."""
    cfg = load_config(DATA / "minimal.toml")
    proc = cfg.procedure
    sample = resolve_targets(proc)["sample"]
    gen = GenerateConfig(count=10, region_min_mm=(1000, -300, 800), region_max_mm=(1400, 300, 1200),
                         tilt_deg=30.0, seed=1)
    c = compare_with_paper(proc, gen, sample)
    n_gen = c.generated_moves_needed or c.candidates_tried  # the claimed set, or all when none is
    tcp = np.array([0.0, 0.0, 100.0])  # the guess compare_with_paper designs with
    axes = [t.pose for t in axis_targets(proc.home, proc.axis_distance_mm)]
    common = axes + [t.pose for t in sample]
    ref = common + paper_tcp_set(proc.home)
    g = GenerateConfig(count=10, region_min_mm=gen.region_min_mm, region_max_mm=gen.region_max_mm,
                       tilt_deg=gen.tilt_deg, seed=gen.seed, spin_deg=gen.spin_deg)
    generated = common + generate_tcp_poses(g, proc.home, common=axes, tcp_guess_mm=tcp)[:n_gen]
    draws = 400  # the relative standard error of each σ is about 1/√(2·400) = 3.5 %
    mc_ref = _mc_sigmas(ref, tcp, c.sigma_mm, draws, 11)
    mc_gen = _mc_sigmas(generated, tcp, c.sigma_mm, draws, 12)
    assert c.generated_sigmas is not None
    for key in ("rotation_arcsec", "translation_mm", "tcp_mm"):
        assert abs(mc_ref[key] / c.reference_sigmas[key] - 1) < 0.12, (key, mc_ref, c.reference_sigmas)
        assert abs(mc_gen[key] / c.generated_sigmas[key] - 1) < 0.12, (key, mc_gen, c.generated_sigmas)
    # the claim itself, on every parameter (within the MC's resolution: 3 standard errors of the
    # ratio of two σ estimates, 3·√2·3.5 % ≈ 15 %): saved moves only when none is worse, else
    # the Monte Carlo too sees a parameter worse with all the generated poses
    worse = [k for k in mc_ref if mc_gen[k] > 1.15 * mc_ref[k]]
    if c.saved_moves is not None:
        assert not worse, (mc_gen, mc_ref)
    else:
        assert worse or any(c.generated_sigmas[k] > c.reference_sigmas[k] for k in mc_ref), (mc_gen, mc_ref)
