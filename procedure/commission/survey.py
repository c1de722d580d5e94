"""Commissioning, step 1: what the cell is at the home the operator jogged to.

:func:`survey` reads the robot's flange pose and joints (the home), measures the reflector there
(line of sight, distance, the atmosphere when the tracker reports one) and, with the operator's
yes, makes three short axis moves from home at low speed (+X, +Y, +Z of the base frame, like the
procedure's phase 1) so that the tracker's direction and position in the base frame are known
before any target is designed. Every measurement reaches ``journal`` before the next move; a
fault while moving stops the robot.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robcal.drivers.robot import Robot
from robcal.drivers.tracker import Environment, Tracker
from robcal.errors import ConfigError, DegenerateGeometryError, TrackerError
from robcal.geometry import Pose
from robcal.procedure.setup.journal import Journal
from robcal.procedure.setup.steps import pose_to_json
from robcal.solver.initial import initial_rotation

#: ``ask(question) -> bool``: the operator's answer to a yes/no question (``--yes`` answers yes)
Ask = Callable[[str], bool]


class Declined(ConfigError):
    """The operator answered no: nothing more moves, nothing is written (exit 1)."""

    exit_code = 1


@dataclass(frozen=True)
class Survey:
    """The cell at home. ``home``: base_from_flange read from the controller; ``joints_rad``;
    ``home_point_mm``: the reflector at home in the tracker frame; ``environment``: the weather
    the tracker reported with it (None: it has no station); ``rotation``: tracker_from_base's
    rotation from the axis moves; ``locate_mm``: their length."""

    home: Pose
    joints_rad: np.ndarray
    home_point_mm: np.ndarray
    environment: Environment | None
    rotation: np.ndarray
    locate_mm: float
    tracker: dict[str, Any]
    robot: dict[str, Any]

    @property
    def distance_mm(self) -> float:
        return float(np.linalg.norm(self.home_point_mm))

    def tracker_from_base(self, tcp_mm: np.ndarray) -> Pose:
        """The tracker_from_base the survey implies with the TCP guess ``tcp_mm`` (mm, flange)."""
        b = self.home.apply(tcp_mm)
        return Pose(self.rotation, self.home_point_mm - self.rotation @ b)

    def tracker_in_base_mm(self, tcp_mm: np.ndarray) -> np.ndarray:
        """Where the tracker stands, in the robot base frame (mm)."""
        return self.tracker_from_base(tcp_mm).inverse().translation_mm


def _measure(tracker: Tracker, duration_s: float, timeout_s: float, where: str,
             near_mm: np.ndarray | None = None, radius_mm: float = 300.0) -> Any:
    """One measurement; a tracker that can search looks for the reflector once (near ``near_mm``,
    tracker frame, or wherever it is) before the reflector counts as unseen."""
    try:
        return tracker.measure(duration_s=duration_s, timeout_s=timeout_s)
    except TrackerError as first:
        exc: TrackerError = first
        if tracker.capabilities.search:
            try:
                tracker.search(near_mm, radius_mm)
                return tracker.measure(duration_s=duration_s, timeout_s=timeout_s)
            except (TrackerError, NotImplementedError) as again:
                exc = again if isinstance(again, TrackerError) else first
        raise ConfigError(f"the tracker does not see the reflector {where}: {exc}; turn the reflector "
                          "towards the tracker (or the tracker towards the robot), clear the beam, "
                          "and run robcal init again") from exc


def survey(tracker: Tracker, robot: Robot, journal: Journal, ask: Ask, *, locate_mm: float,
           speed_mm_s: float, measure_s: float = 1.0, timeout_s: float = 30.0,
           move_timeout_s: float = 120.0,
           prepare: Callable[[Pose, np.ndarray], None] | None = None) -> Survey:
    """Read home, measure there, then (after the operator's yes) the three locate moves.
    ``prepare(home, joints)`` runs before anything moves (it refuses a bad home, sets the box)."""
    tid = tracker.connect()
    rid = robot.connect()
    pose, joints = robot.read_pose_and_joints()
    home = pose.base_from_flange
    q = np.asarray(joints.joints_rad, dtype=float)
    journal.append({"type": "home_read", "base_from_flange": pose_to_json(home),
                    "joints_deg": np.degrees(q).round(6).tolist()})
    if prepare is not None:
        prepare(home, q)
    m = _measure(tracker, measure_s, timeout_s, "at home")
    journal.append({"type": "home_measured", "tracker": m.to_json()})
    x, y, z = home.translation_mm
    if not ask(f"move the flange {locate_mm:g} mm along base +X, +Y and +Z from home "
               f"[{x:.1f}, {y:.1f}, {z:.1f}] mm and back, at {speed_mm_s:g} mm/s, to locate the "
               "tracker?"):
        raise Declined("robcal init: the operator declined the locate moves; nothing else moved "
                       "and nothing was written")
    ends = []
    for i, axis in enumerate("xyz"):
        d = np.zeros(3)
        d[i] = locate_mm
        target = Pose(home.rotation, home.translation_mm + d)
        ends.append(visit(tracker, robot, target, speed_mm_s=speed_mm_s, measure_s=measure_s,
                          timeout_s=timeout_s, move_timeout_s=move_timeout_s,
                          where=f"at the +{axis.upper()} locate move"))
        journal.append({"type": "locate_measured", "axis": axis, "tracker": ends[-1].to_json()})
        _move(robot, home, speed_mm_s, move_timeout_s)
    try:
        rot = initial_rotation(m.xyz_mm, *(e.xyz_mm for e in ends),
                               base_moves_mm=[np.eye(3)[i:i + 1] * locate_mm for i in range(3)])
    except DegenerateGeometryError as exc:
        raise ConfigError(f"the locate moves do not give the tracker's direction: {exc}") from exc
    journal.append({"type": "located", "rotation": np.asarray(rot.rotation).round(9).tolist(),
                    "orthogonality_error": rot.orthogonality_error})
    return Survey(home=home, joints_rad=q, home_point_mm=np.asarray(m.xyz_mm, dtype=float),
                  environment=m.environment, rotation=np.asarray(rot.rotation, dtype=float),
                  locate_mm=locate_mm,
                  tracker={"dialect": tid.dialect, "model": tid.model, "serial": tid.serial},
                  robot={k: str(v) for k, v in dict(rid).items()})


def _move(robot: Robot, target: Pose, speed_mm_s: float, timeout_s: float) -> None:
    try:
        robot.move_linear(target, speed_mm_s=speed_mm_s, timeout_s=timeout_s)
        robot.wait_settled(timeout_s=timeout_s, dwell_s=0.2, n_avg=2)
    except BaseException:
        robot.stop()  # a fault or Ctrl-C while moving leaves the arm stopped
        raise


def visit(tracker: Tracker, robot: Robot, target: Pose, *, speed_mm_s: float, measure_s: float,
          timeout_s: float, move_timeout_s: float, where: str,
          near_mm: np.ndarray | None = None) -> Any:
    """Move to ``target`` at ``speed_mm_s``, settle, measure once (raises ConfigError naming
    ``where`` when the tracker sees nothing there). A tracker that can search looks for the
    reflector near ``near_mm`` (tracker frame) once before the target counts as unseen: a beam
    lost on the way is not a target the tracker cannot see."""
    _move(robot, target, speed_mm_s, move_timeout_s)
    return _measure(tracker, measure_s, timeout_s, where, near_mm, 50.0 if near_mm is not None else 300.0)


def incidence_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(a @ b / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))
