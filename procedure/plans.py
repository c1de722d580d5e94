"""Plans: generators of steps for the paper's calibration procedure (and its parts).

Plans touch no drivers, clocks or randomness except a seed from the config; only the runner
executes their steps. The full procedure (Yang et al. 2018, restated in docs/procedure.md):

1. home, then axis moves along +X, +Y, +Z of the base frame from home (orientation held);
2. TCP poses (clearly different flange orientations);
3. sample points around home;
4. verification points (never used in the fit);
5. back to home.

Every measurement is followed by a checkpoint, so a resume restarts with a move.
"""

from __future__ import annotations

from collections.abc import Callable, Generator, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import Pose, exp_so3
from robcal.procedure.config import GenerateConfig, ProcedureConfig, RunConfig
from robcal.procedure.information import information, tcp_variance_sum
from robcal.procedure.steps import (
    Checkpoint,
    Measure,
    MeasuredPoint,
    MeasureFixed,
    Move,
    Note,
    Settle,
    Step,
)
from robcal.procedure.tour import Tour

Plan = Generator[Step, Any, list[MeasuredPoint]]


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
    rng = np.random.default_rng(gen.seed)
    lo, hi = np.asarray(gen.region_min_mm), np.asarray(gen.region_max_mm)
    cands: list[Pose] = []
    tries = 0
    while len(cands) < candidates and tries < candidates * 20:
        tries += 1
        p = lo + rng.random(3) * (hi - lo)
        r = orientation @ _tilt(rng, gen.tilt_deg)
        pose = Pose(r, p)
        if accept is None or accept(pose):
            cands.append(pose)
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
    return _short_tour([cands[k] for k in chosen])


def _short_tour(poses: list[Pose]) -> list[Pose]:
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


def _tilt(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    if max_deg <= 0:
        return np.eye(3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return exp_so3(axis * np.radians(max_deg) * np.sqrt(rng.random()))


def generate_tcp_poses(gen: GenerateConfig, home: Pose, *,
                       accept: Callable[[Pose], bool] | None = None,
                       common: Iterable[Pose] = (), tcp_guess_mm: np.ndarray | None = None,
                       candidates: int = 300) -> list[Pose]:
    """``gen.count`` flange poses chosen greedily among seeded candidates (positions in the
    region, orientations tilted up to ``gen.tilt_deg`` and turned up to ``gen.spin_deg`` about the
    flange axis) to minimise the predicted TCP variance of the joint fit (A-optimal), given the
    ``common`` poses measured anyway (home and axis moves)."""
    rng = np.random.default_rng(gen.seed)
    lo, hi = np.asarray(gen.region_min_mm), np.asarray(gen.region_max_mm)
    tcp = np.array([0.0, 0.0, 100.0]) if tcp_guess_mm is None else np.asarray(tcp_guess_mm, float)
    cands: list[Pose] = []
    tries = 0
    while len(cands) < candidates and tries < candidates * 20:
        tries += 1
        spin = exp_so3([0.0, 0.0, rng.uniform(-1, 1) * np.radians(gen.spin_deg)])
        pose = Pose(home.rotation @ _tilt(rng, gen.tilt_deg) @ spin, lo + rng.random(3) * (hi - lo))
        if accept is None or accept(pose):
            cands.append(pose)
    if len(cands) < max(gen.count, 3):
        raise ConfigError(f"[procedure].tcp_generate: only {len(cands)} reachable candidate poses "
                          f"found, {gen.count} asked")
    base = information(common, tcp)
    each = [information([c], tcp) for c in cands]
    chosen: list[int] = []
    h = base.copy()
    while len(chosen) < gen.count:
        # regularised until the set determines everything, then the true A-criterion
        reg = np.eye(9) * 1e-9 * max(np.trace(h), 1.0)
        scores = [np.inf if k in chosen else tcp_variance_sum(h + each[k] + reg)
                  for k in range(len(cands))]
        k = int(np.argmin(scores))
        chosen.append(k)
        h = h + each[k]
    return [cands[k] for k in chosen]


def resolve_targets(proc: ProcedureConfig, accept: Callable[[Pose], bool] | None = None, *,
                    designs: dict[str, Any] | None = None,
                    tour: Tour | None = None) -> dict[str, list[Target]]:
    """All targets of the procedure by phase, generated ones included (deterministic).
    ``designs`` receives the identification's pose design (``"kinematics"``) when there is one.
    ``tour`` (procedure/tour.py) orders the TCP poses and the sample points from home and the
    verification points from the last sample point back to home; each keeps its index."""
    axes = axis_targets(proc.home, proc.axis_distance_mm)
    tcp = list(proc.tcp_poses) or generate_tcp_poses(
        proc.tcp_generate, proc.home, accept=accept,  # type: ignore[arg-type]
        common=[t.pose for t in axes])
    if proc.sample_poses:
        sample = list(proc.sample_poses)
    else:
        sample = generate_positions(proc.sample_generate, proc.home.rotation,  # type: ignore[arg-type]
                                    phase="sample", accept=accept)
    if proc.kinematics is not None and proc.kinematics.count > 0:
        # the identification's poses, measured after the sample points (procedure/kindesign.py)
        from robcal.procedure.kindesign import design_kinematics

        kd = design_kinematics(proc.kinematics, proc.home, accept=accept,
                               common=[t.pose for t in axes] + list(tcp) + sample)
        sample = sample + kd.poses
        if designs is not None:
            designs["kinematics"] = kd
    if proc.verify_poses:
        verify = list(proc.verify_poses)
    elif proc.verify_generate is not None:
        verify = generate_positions(proc.verify_generate, proc.home.rotation, phase="verify",
                                    accept=accept)
    else:
        verify = []
    out = {
        "axis": axes,
        "tcp": [Target("tcp", i, p) for i, p in enumerate(tcp)],
        "sample": [Target("sample", i, p) for i, p in enumerate(sample)],
        "verify": [Target("verify", i, p) for i, p in enumerate(verify)],
    }
    if tour is not None:
        home = proc.home
        for phase, start, end in (("tcp", home, None), ("sample", home, None), ("verify", None, home)):
            ts = out[phase]
            if not ts:
                continue
            begin = start if start is not None else (out["sample"][-1].pose if out["sample"] else home)
            out[phase] = [ts[k] for k in tour([t.pose for t in ts], begin, end)]
    return out


def measure_at(target: Target, proc: ProcedureConfig, speed_mm_s: float, path: str = "line") -> Plan:
    """Move (``path``: steps.Move), settle, measure (``repeats`` times), checkpoint. Returns the
    measured points."""
    out: list[MeasuredPoint] = []
    yield Move(target.pose, target.label, speed_mm_s, path)
    for rep in range(proc.repeats):
        yield Settle(target.label)
        point = yield Measure(target.phase, target.index, target.label, rep)
        out.append(point)
    yield Checkpoint(f"after {target.label}")
    return out


def full_calibration(cfg: RunConfig, targets: dict[str, list[Target]]) -> Plan:
    """The paper's whole procedure as one plan (see the module docstring)."""
    proc, speed = cfg.procedure, cfg.robot.speed_mm_s
    points: list[MeasuredPoint] = []
    yield Note(f"procedure: {len(targets['tcp'])} TCP poses, {len(targets['sample'])} sample "
               f"points, {len(targets['verify'])} verification points, {proc.repeats} repeat(s)")
    home, *axes = targets["axis"]
    free = "joint"  # no tool path required: every move but the axis moves themselves
    yield Note("phase 1: initial rotation from axis moves along base X, Y, Z")
    points += yield from measure_at(home, proc, speed, free)
    for t in axes:
        points += yield from measure_at(t, proc, speed)  # straight from home along the axis
        yield Move(home.pose, f"home after {t.label}", speed, free)  # each axis move starts from home
    yield Note("phase 2: optical TCP poses")
    for t in targets["tcp"]:
        points += yield from measure_at(t, proc, speed, free)
    yield Note("phase 3: sample points")
    yield Move(home.pose, "home before samples", speed, free)
    for t in targets["sample"]:
        points += yield from measure_at(t, proc, speed, free)
    if targets["verify"]:
        yield Note("phase 4: verification points")
        for t in targets["verify"]:
            points += yield from measure_at(t, proc, speed, free)
    yield Move(home.pose, "home (end)", speed, free)
    if cfg.cell is not None:
        yield from monument_plan(cfg, _aim_for_calibration(cfg, points))
    yield Note("procedure complete")
    return points


def _tracker_from_base_now(points: list[MeasuredPoint], tcp_mm: np.ndarray) -> Pose | None:
    """This session's tracker_from_base, roughly (an unweighted fit of its robot points), to aim
    at the monuments; None when the points do not determine it (e.g. in the pre-flight)."""
    from robcal.errors import RobcalError
    from robcal.solver.rigid import fit_rigid

    if len(points) < 3:
        return None
    try:
        fit = fit_rigid(np.array([p.base_from_flange.apply(tcp_mm) for p in points]),
                        np.array([p.tracker_mm for p in points]), method="kabsch")
    except RobcalError:
        return None
    return fit.pose


def _aim_for_calibration(cfg: RunConfig, points: list[MeasuredPoint]) -> dict[str, np.ndarray] | None:
    """Where the nests are, from this run's points (a quick joint fit for base and TCP) and the
    layout's ``[cell].base_in_cell_approx``."""
    from robcal.errors import RobcalError
    from robcal.procedure.monuments import approx_monuments_in_tracker
    from robcal.solver.calibrate import Measurements, calibrate

    mc = cfg.cell
    if mc is None or mc.base_in_cell_approx is None:
        return None
    try:
        meas = Measurements.from_poses([p.phase for p in points], [p.base_from_flange for p in points],
                                       np.array([p.tracker_mm for p in points]))
        cal = calibrate(meas)
    except (RobcalError, ValueError, np.linalg.LinAlgError):
        return None
    return approx_monuments_in_tracker(mc, cal.pose, mc.base_in_cell_approx)


def aim_for_check(cfg: RunConfig, points: list[MeasuredPoint],
                  calibration: dict[str, Any] | None) -> dict[str, np.ndarray] | None:
    """Where the nests are for a check: this check's robot points through the stored TCP give the
    tracker's new place roughly; the stored ``cell_from_base`` gives the nests'."""
    from robcal.procedure.monuments import approx_monuments_in_tracker

    mc = cfg.cell
    stored = ((calibration or {}).get("cell_frame") or {}).get("cell_from_base")
    if mc is None or stored is None:
        return None
    tfb = _tracker_from_base_now(points, np.asarray(calibration["tcp_mm"], dtype=float))  # type: ignore[index]
    if tfb is None:
        return None
    return approx_monuments_in_tracker(mc, tfb, Pose.from_matrix(np.asarray(stored, dtype=float)))


def monument_plan(cfg: RunConfig, aim: dict[str, np.ndarray] | None) -> Plan:
    """Measure every monument (``[cell.monuments]``), aiming where ``aim`` puts it."""
    mc = cfg.cell
    out: dict[str, Any] = {}
    if mc is None:
        return out
    yield Note(f"monuments: {len(mc.names)} fixed nests locate the tracker in the cell")
    for name in mc.names:
        near = None if aim is None or name not in aim else tuple(float(v) for v in aim[name])
        out[name] = yield MeasureFixed(name, near, mc.search_radius_mm)  # type: ignore[arg-type]
        yield Checkpoint(f"after monument {name}")
    return out


def check_targets(targets: dict[str, list[Target]]) -> dict[str, list[Target]]:
    """The targets of a recalibration check: home and the verification points."""
    return {"axis": targets["axis"][:1], "tcp": [], "sample": [], "verify": targets["verify"]}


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


def iso9283_plan(cfg: RunConfig) -> Plan:
    """``cycles`` cycles over P1…P5, each pose approached from the previous one in the cycle;
    a measurement per pose and cycle (phase ``iso``, index = pose number, repeat = cycle)."""
    iso = cfg.check.iso9283
    points: list[MeasuredPoint] = []
    if iso is None:
        return points
    poses, speed = iso9283_poses(cfg), cfg.robot.speed_mm_s
    yield Note(f"ISO 9283: poses P1…P5 of a {iso.cube_side_mm:g} mm cube, {iso.cycles} cycles")
    for k in range(iso.cycles):
        for j, pose in enumerate(poses, start=1):
            label = f"iso9283 P{j} cycle {k + 1}"
            yield Move(pose, label, speed)
            yield Settle(label)
            points.append((yield Measure("iso", j, label, k)))
            yield Checkpoint(f"after {label}")
    return points


def check_plan(cfg: RunConfig, targets: dict[str, list[Target]],
               calibration: dict[str, Any] | None = None) -> Plan:
    """The scheduled recalibration check: measure home and the verification points with the
    robot, to compare with a stored calibration, then (with ``[check.iso9283]``) the ISO 9283
    cycles."""
    proc, speed = cfg.procedure, cfg.robot.speed_mm_s
    points: list[MeasuredPoint] = []
    yield Note(f"recalibration check: home and {len(targets['verify'])} verification points")
    home = targets["axis"][0]
    points += yield from measure_at(home, proc, speed)
    for t in targets["verify"]:
        points += yield from measure_at(t, proc, speed)
    points += yield from iso9283_plan(cfg)
    if cfg.cell is not None:
        yield from monument_plan(cfg, aim_for_check(cfg, points, calibration))
    yield Move(home.pose, "home (end)", speed)
    yield Note("check complete")
    return points
