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

from collections.abc import Generator, Sequence
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import Pose
from robcal.procedure.design.generate import Target
from robcal.procedure.setup.config import ProcedureConfig, RunConfig
from robcal.procedure.setup.monuments import aim_for_calibration, aim_for_check
from robcal.procedure.setup.steps import (
    Checkpoint,
    FixedReading,
    Measure,
    MeasuredPoint,
    MeasureFixed,
    Move,
    Note,
    Settle,
    SettledReading,
    Step,
)

Plan = Generator[Step, Any, list[MeasuredPoint]]


class ReflectorAim:
    """Where the tracker should see the reflector at the next measurement, for its search when it
    must (re)acquire it: a point in the tracker frame (mm) and a search radius (mm). A plan holds
    one, shows it every point measured (live or replayed) and puts its answer on each Measure.

    Before the home and axis points (phases ``home``, ``x``, ``y``, ``z``) are measured: the last
    point seen, within 300 mm (None before any). After: the initial rotation R0 of those points
    (:func:`robcal.solver.initial.initial_rotation`) and the home point, applied to the settled
    flange, with the TCP taken as the flange origin (so within about the TCP length: 250 mm).
    """

    AXIS_PHASES = ("home", "x", "y", "z")

    def __init__(self) -> None:
        self.last_seen_tracker_mm: np.ndarray | None = None
        self.axis: dict[str, MeasuredPoint] = {}  # the last point of each axis phase

    def saw(self, point: MeasuredPoint) -> None:
        self.last_seen_tracker_mm = point.tracker_mm
        if point.phase in self.AXIS_PHASES:
            self.axis[point.phase] = point

    def near(self, settled: SettledReading | None) -> tuple[tuple[float, float, float] | None, float]:
        """Where to search at the flange pose ``settled`` holds (None on a replayed settle)."""
        last = None if self.last_seen_tracker_mm is None else _xyz(self.last_seen_tracker_mm)
        if settled is None or len(self.axis) < len(self.AXIS_PHASES):
            return last, 300.0
        from robcal.errors import RobcalError
        from robcal.solver.initial import initial_rotation

        try:
            init = initial_rotation(*(self.axis[k].tracker_mm for k in self.AXIS_PHASES))
        except RobcalError:
            return last, 300.0
        r0 = init.rotation
        home = self.axis["home"]
        t0 = home.tracker_mm - r0 @ home.base_from_flange.translation_mm
        return _xyz(r0 @ settled.base_from_flange.translation_mm + t0), 250.0


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    return (float(v[0]), float(v[1]), float(v[2]))


def settle_and_measure(phase: str, index: int, label: str, repeat: int,
                       reflector: ReflectorAim) -> Generator[Step, Any, MeasuredPoint]:
    """Settle, then measure there (the settled reading and the aim travel with the Measure)."""
    settled = yield Settle(label)
    near, radius = reflector.near(settled)
    point: MeasuredPoint = yield Measure(phase, index, label, repeat, settled=settled,
                                         near_tracker_mm=near, search_radius_mm=radius)
    reflector.saw(point)
    return point


def measure_at(target: Target, proc: ProcedureConfig, speed_mm_s: float,
               reflector: ReflectorAim | None = None, path: str = "line") -> Plan:
    """Move (``path``: steps.Move), settle, measure (``repeats`` times), checkpoint. Returns the
    measured points."""
    reflector = reflector if reflector is not None else ReflectorAim()
    out: list[MeasuredPoint] = []
    yield Move(target.pose, target.label, speed_mm_s, path)
    for rep in range(proc.repeats):
        out.append((yield from settle_and_measure(target.phase, target.index, target.label, rep, reflector)))
    yield Checkpoint(f"after {target.label}")
    return out


def full_calibration(cfg: RunConfig, targets: dict[str, list[Target]]) -> Plan:
    """The paper's whole procedure as one plan (see the module docstring)."""
    proc, speed, reflector = cfg.procedure, cfg.robot.speed_mm_s, ReflectorAim()
    points: list[MeasuredPoint] = []
    yield Note(f"procedure: {len(targets['tcp'])} TCP poses, {len(targets['sample'])} sample "
               f"points, {len(targets['verify'])} verification points, {proc.repeats} repeat(s)")
    home, *axes = targets["axis"]
    yield Note("phase 1: initial rotation from axis moves along base X, Y, Z")
    free = "joint"  # no tool path required: every move but the axis moves themselves
    points += yield from measure_at(home, proc, speed, reflector, free)
    for t in axes:
        points += yield from measure_at(t, proc, speed, reflector)  # straight from home along the axis
        yield Move(home.pose, f"home after {t.label}", speed, free)  # each axis move starts from home
    yield Note("phase 2: optical TCP poses")
    for t in targets["tcp"]:
        points += yield from measure_at(t, proc, speed, reflector, free)
    yield Note("phase 3: sample points")
    yield Move(home.pose, "home before samples", speed, free)
    for t in targets["sample"]:
        points += yield from measure_at(t, proc, speed, reflector, free)
    if targets["verify"]:
        yield Note("phase 4: verification points")
        for t in targets["verify"]:
            points += yield from measure_at(t, proc, speed, reflector, free)
    yield Move(home.pose, "home (end)", speed, free)
    if cfg.cell is not None:
        yield from monument_plan(cfg, aim_for_calibration(cfg.cell, points))
    yield Note("procedure complete")
    return points


def monument_plan(cfg: RunConfig,
                  aim: dict[str, np.ndarray] | None) -> Generator[Step, Any, dict[str, FixedReading]]:
    """Measure every monument (``[cell.monuments]``), aiming where ``aim`` puts it."""
    mc = cfg.cell
    out: dict[str, FixedReading] = {}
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


def iso9283_plan(cfg: RunConfig, poses: Sequence[Pose], reflector: ReflectorAim | None = None) -> Plan:
    """``cycles`` cycles over P1…P5 (``poses``: design.generate.iso9283_poses), each pose
    approached from the previous one in the cycle; a measurement per pose and cycle (phase
    ``iso``, index = pose number, repeat = cycle)."""
    iso = cfg.check.iso9283
    points: list[MeasuredPoint] = []
    if iso is None:
        return points
    if len(poses) != 5:
        raise ConfigError(f"[check.iso9283]: the plan needs the five test poses P1…P5, got {len(poses)} "
                          "(robcal.procedure.design.generate.iso9283_poses makes them)")
    speed = cfg.robot.speed_mm_s
    reflector = reflector if reflector is not None else ReflectorAim()
    yield Note(f"ISO 9283: poses P1…P5 of a {iso.cube_side_mm:g} mm cube, {iso.cycles} cycles")
    for k in range(iso.cycles):
        for j, pose in enumerate(poses, start=1):
            label = f"iso9283 P{j} cycle {k + 1}"
            yield Move(pose, label, speed)
            points.append((yield from settle_and_measure("iso", j, label, k, reflector)))
            yield Checkpoint(f"after {label}")
    return points


def check_plan(cfg: RunConfig, targets: dict[str, list[Target]],
               calibration: dict[str, Any] | None = None, *, iso_poses: Sequence[Pose] = ()) -> Plan:
    """The scheduled recalibration check: measure home and the verification points with the
    robot, to compare with a stored calibration, then (with ``[check.iso9283]``) the ISO 9283
    cycles over ``iso_poses`` (:func:`robcal.procedure.design.generate.iso9283_poses`)."""
    proc, speed, reflector = cfg.procedure, cfg.robot.speed_mm_s, ReflectorAim()
    points: list[MeasuredPoint] = []
    yield Note(f"recalibration check: home and {len(targets['verify'])} verification points")
    home = targets["axis"][0]
    free = "joint"  # no tool path required between the check's points (ISO 9283 stays straight)
    points += yield from measure_at(home, proc, speed, reflector, free)
    for t in targets["verify"]:
        points += yield from measure_at(t, proc, speed, reflector, free)
    points += yield from iso9283_plan(cfg, iso_poses, reflector)
    if cfg.cell is not None:
        yield from monument_plan(cfg, aim_for_check(cfg.cell, points, calibration))
    yield Move(home.pose, "home (end)", speed, free)
    yield Note("check complete")
    return points
