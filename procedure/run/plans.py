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

from collections.abc import Generator
from typing import Any

import numpy as np

from robcal.geometry import Pose
from robcal.procedure.design.generate import Target, iso9283_poses
from robcal.procedure.setup.config import ProcedureConfig, RunConfig
from robcal.procedure.setup.steps import (
    Checkpoint,
    Measure,
    MeasuredPoint,
    MeasureFixed,
    Move,
    Note,
    Settle,
    Step,
)

Plan = Generator[Step, Any, list[MeasuredPoint]]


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
    yield Note("phase 1: initial rotation from axis moves along base X, Y, Z")
    free = "joint"  # no tool path required: every move but the axis moves themselves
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
    from robcal.procedure.setup.monuments import approx_monuments_in_tracker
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
    from robcal.procedure.setup.monuments import approx_monuments_in_tracker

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
    free = "joint"  # no tool path required between the check's points (ISO 9283 stays straight)
    points += yield from measure_at(home, proc, speed, free)
    for t in targets["verify"]:
        points += yield from measure_at(t, proc, speed, free)
    points += yield from iso9283_plan(cfg)
    if cfg.cell is not None:
        yield from monument_plan(cfg, aim_for_check(cfg, points, calibration))
    yield Move(home.pose, "home (end)", speed, free)
    yield Note("check complete")
    return points
