"""Target generation: the poses of the procedure's phases, from the config and a seed.

Nothing here touches a device, a clock or global randomness: every generated set is a pure
function of ``[procedure]`` (its seeds included), so a run, its pre-flight and its result's design
section resolve the same poses. :func:`short_tour` orders any generated set for short moves.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import Pose, exp_so3
from robcal.procedure.design.information import a_optimal_tcp
from robcal.procedure.setup.config import GenerateConfig, RunConfig


@dataclass(frozen=True)
class Target:
    phase: str
    index: int
    pose: Pose

    @property
    def label(self) -> str:
        return f"{self.phase}[{self.index}]"


def axis_targets(home: Pose, distance_mm: float) -> list[Target]:
    """Home and the three axis-move end points (+X, +Y, +Z of the base frame, orientation held)."""
    out = [Target("home", 0, home)]
    for i, axis in enumerate("xyz"):
        d = np.zeros(3)
        d[i] = distance_mm
        out.append(Target(axis, 0, Pose(home.rotation, home.translation_mm + d)))
    return out


def generate_positions(gen: GenerateConfig, orientation: np.ndarray, *, phase: str,
                       accept: Callable[[Pose], bool] | None = None,
                       candidates: int = 150) -> list[Pose]:
    """Spread ``gen.count`` positions over the region (farthest-point selection among seeded
    random candidates), flange orientation ``orientation`` tilted by up to ``gen.tilt_deg``."""
    lo, hi = np.asarray(gen.region_min_mm), np.asarray(gen.region_max_mm)

    def draw(rng: np.random.Generator) -> Pose:
        p = lo + rng.random(3) * (hi - lo)
        return Pose(orientation @ _tilt(rng, gen.tilt_deg), p)

    cands = _candidates(gen.seed, draw, accept, candidates)
    if len(cands) < gen.count:
        raise ConfigError(f"[procedure].{phase}_generate: only {len(cands)} reachable candidate "
                          f"poses found in the region, {gen.count} asked")
    pts = np.array([c.translation_mm for c in cands])
    chosen = [int(np.argmin(np.linalg.norm(pts - (lo + hi) / 2, axis=1)))]
    dmin = np.linalg.norm(pts - pts[chosen[0]], axis=1)
    while len(chosen) < gen.count:
        k = int(np.argmax(dmin))
        chosen.append(k)
        dmin = np.minimum(dmin, np.linalg.norm(pts - pts[k], axis=1))
    return short_tour([cands[k] for k in chosen])


def short_tour(poses: list[Pose]) -> list[Pose]:
    """Visit order: nearest neighbour from the first (the one nearest the region's centre), so
    consecutive moves stay short."""
    left = list(range(1, len(poses)))
    order = [0]
    while left:
        here = poses[order[-1]].translation_mm
        k = min(left, key=lambda j: float(np.linalg.norm(poses[j].translation_mm - here)))
        left.remove(k)
        order.append(k)
    return [poses[k] for k in order]


def _candidates(seed: int, draw: Callable[[np.random.Generator], Pose],
                accept: Callable[[Pose], bool] | None, candidates: int) -> list[Pose]:
    """Up to ``candidates`` poses ``draw`` makes from one generator seeded ``seed`` that
    ``accept`` takes, in at most 20 draws per candidate wanted."""
    rng = np.random.default_rng(seed)
    cands: list[Pose] = []
    tries = 0
    while len(cands) < candidates and tries < candidates * 20:
        tries += 1
        pose = draw(rng)
        if accept is None or accept(pose):
            cands.append(pose)
    return cands


def _tilt(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    if max_deg <= 0:
        return np.eye(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return exp_so3(axis * np.radians(max_deg) * np.sqrt(rng.random()))


def tcp_candidates(gen: GenerateConfig, home: Pose, *, accept: Callable[[Pose], bool] | None = None,
                   candidates: int = 300) -> list[Pose]:
    """The seeded candidate TCP poses: positions in the region, orientations tilted up to
    ``gen.tilt_deg`` and turned up to ``gen.spin_deg`` about the flange axis, reachable."""
    lo, hi = np.asarray(gen.region_min_mm), np.asarray(gen.region_max_mm)

    def draw(rng: np.random.Generator) -> Pose:
        spin = exp_so3([0.0, 0.0, rng.uniform(-1, 1) * np.radians(gen.spin_deg)])
        return Pose(home.rotation @ _tilt(rng, gen.tilt_deg) @ spin, lo + rng.random(3) * (hi - lo))

    cands = _candidates(gen.seed, draw, accept, candidates)
    if len(cands) < max(gen.count, 3):
        raise ConfigError(f"[procedure].tcp_generate: only {len(cands)} reachable candidate poses "
                          f"found, {gen.count} asked")
    return cands


def generate_tcp_poses(gen: GenerateConfig, home: Pose, *,
                       accept: Callable[[Pose], bool] | None = None,
                       common: Iterable[Pose] = (), tcp_guess_mm: np.ndarray | None = None,
                       candidates: int = 300) -> list[Pose]:
    """``gen.count`` flange poses chosen greedily among seeded candidates (:func:`tcp_candidates`)
    to minimise the predicted TCP variance of the joint fit (A-optimal:
    :func:`~robcal.procedure.design.information.a_optimal_tcp`), given the ``common`` poses
    measured anyway (home and axis moves)."""
    cands = tcp_candidates(gen, home, accept=accept, candidates=candidates)
    return a_optimal_tcp(cands, gen.count, common=common, tcp_guess_mm=tcp_guess_mm)


def iso9283_poses(cfg: RunConfig) -> list[Pose]:
    """The ISO 9283 test poses P1…P5 (flange poses, base frame): P1 the cube's centre, P2…P5 on
    the diagonal plane through the cube's ±X edges (C1-C2-C7-C8), each 10 % of the cube's
    diagonal from its corner, i.e. c + 0.8·h·(±1, ±1, ±1) with the Y and Z signs equal:
    P2 (+,+,+), P3 (−,+,+), P4 (−,−,−), P5 (+,−,−); the orientation of P1 throughout."""
    iso = cfg.check.iso9283
    if iso is None:
        return []
    centre = iso.centre or cfg.procedure.home
    h = iso.cube_side_mm / 2.0
    c = centre.translation_mm
    signs = [(1, 1, 1), (-1, 1, 1), (-1, -1, -1), (1, -1, -1)]
    return [centre] + [Pose(centre.rotation, c + 0.8 * h * np.array(sg, dtype=float)) for sg in signs]


__all__ = ["Target", "axis_targets", "generate_positions", "generate_tcp_poses", "iso9283_poses",
           "short_tour"]
