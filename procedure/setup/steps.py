"""The small immutable steps a plan yields; only the runner executes them.

A plan is a generator: ``response = yield step``. Responses are rebuilt from their JSON form
(the journal's) both live and on resume, so a replayed run feeds the plan exactly what a live
run did.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robcal.drivers.robot import SettledSample
from robcal.geometry import Pose


@dataclass(frozen=True)
class Move:
    """Flange move to ``target`` (``base_from_flange``, mm). ``path``: "line", a straight line
    (the axis moves need one), or "joint", no tool path required: a joint path where the robot
    takes one (robcal.drivers.joint_path), else a straight line; ``speed_mm_s`` is the line's."""

    target: Pose
    label: str
    speed_mm_s: float | None = None
    path: str = "line"

    def to_json(self) -> dict[str, Any]:
        return {"kind": "move", "label": self.label, "target": pose_to_json(self.target),
                "speed_mm_s": self.speed_mm_s}


@dataclass(frozen=True)
class Settle:
    """Wait for standstill; the response is the averaged settled robot reading."""

    label: str

    def to_json(self) -> dict[str, Any]:
        return {"kind": "settle", "label": self.label}


@dataclass(frozen=True)
class Measure:
    """Measure the reflector at the current pose. Response: a :class:`MeasuredPoint`.

    What the step needs travels with it: ``settled``, the robot reading the plan's Settle before
    it answered (paired with the measurement; a live Measure without one is refused), and where
    to search when the tracker must (re)acquire the reflector, ``near_tracker_mm`` (tracker frame,
    mm; None: the tracker searches where it looks) within ``search_radius_mm``. Neither is
    journaled with the step (the response holds the reading).
    """

    phase: str
    index: int
    label: str
    repeat: int = 0
    settled: SettledReading | None = field(default=None, repr=False, compare=False)
    near_tracker_mm: tuple[float, float, float] | None = field(default=None, compare=False)
    search_radius_mm: float = field(default=300.0, compare=False)

    def to_json(self) -> dict[str, Any]:
        return {"kind": "measure", "phase": self.phase, "index": self.index, "label": self.label,
                "repeat": self.repeat}


@dataclass(frozen=True)
class MeasureFixed:
    """Aim the tracker at a fixed reflector (a monument) near ``near_tracker_mm`` (tracker frame),
    search there and measure it; the robot does not move. Response: ``{"monument": name,
    "reading": <tracker measurement> | None, "error": text | None}`` (a :class:`FixedReading`;
    journaled, replayed on resume)."""

    name: str
    near_tracker_mm: tuple[float, float, float] | None
    radius_mm: float = 50.0
    replays_response = True
    moves_robot = False  # the pre-flight lets it through (procedure/run/preflight.py simulate)

    @staticmethod
    def response_from_json(d: dict[str, Any]) -> FixedReading:
        return FixedReading.from_json(d)

    @property
    def label(self) -> str:
        return f"monument {self.name}"

    def to_json(self) -> dict[str, Any]:
        return {"kind": "measure_fixed", "name": self.name, "label": self.label,
                "near_tracker_mm": None if self.near_tracker_mm is None else list(self.near_tracker_mm)}


@dataclass(frozen=True)
class Checkpoint:
    """Everything before this point is on disk; a resume restarts after the last checkpoint."""

    name: str

    def to_json(self) -> dict[str, Any]:
        return {"kind": "checkpoint", "name": self.name}


@dataclass(frozen=True)
class Note:
    text: str

    def to_json(self) -> dict[str, Any]:
        return {"kind": "note", "text": self.text}


Step = Move | Settle | Measure | MeasureFixed | Checkpoint | Note


@dataclass(frozen=True)
class SettledReading:
    """A Settle step's response: the driver's averaged reading at standstill
    (:class:`robcal.drivers.robot.SettledSample`: the flange pose in the base frame, mm, the joints,
    rad, the spreads over the samples averaged, the controller's times of the first and last, s)
    and whether the pose is the controller's measured one (else commanded)."""

    sample: SettledSample
    measured: bool

    @property
    def base_from_flange(self) -> Pose:
        return self.sample.base_from_flange

    @staticmethod
    def reached(pose: Pose) -> SettledReading:
        """A stand-in: the robot at ``pose`` exactly, no samples (the pre-flight's answer)."""
        return SettledReading(SettledSample(pose, np.zeros(0), 0, 0.0, 0.0, 0.0, 0.0, 0.0), measured=False)

    def to_json(self) -> dict[str, Any]:
        s = self.sample
        return {"base_from_flange": pose_to_json(s.base_from_flange),
                "joints_rad": [float(v) for v in s.joints_rad],
                "n_samples": s.n_samples, "pose_spread_mm": s.pose_spread_mm,
                "angle_spread_rad": s.angle_spread_rad, "joint_spread_rad": s.joint_spread_rad,
                "t_start_s": s.t_start_s, "t_end_s": s.t_end_s, "measured": self.measured}


@dataclass(frozen=True)
class FixedReading:
    """A :class:`MeasureFixed` step's response: the monument's name, the tracker's measurement of
    it (its JSON record, tracker frame, mm) or None with the ``error`` that prevented it, and the
    point aimed at (tracker frame, mm; None without an aim)."""

    monument: str
    reading: dict[str, Any] | None = None
    error: str | None = None
    aimed_at_mm: list[float] | None = None

    def to_json(self) -> dict[str, Any]:
        return {"monument": self.monument, "reading": self.reading, "error": self.error,
                "aimed_at_mm": self.aimed_at_mm}

    @staticmethod
    def from_json(d: dict[str, Any]) -> FixedReading:
        return FixedReading(str(d["monument"]), d.get("reading"), d.get("error"), d.get("aimed_at_mm"))


@dataclass(frozen=True)
class MeasuredPoint:
    """One paired measurement: the settled flange pose the controller reported (base frame)
    and the reflector centre the tracker measured (tracker frame), with their raw records."""

    phase: str
    index: int
    label: str
    repeat: int
    base_from_flange: Pose
    joints_rad: np.ndarray
    tracker_mm: np.ndarray
    robot: dict[str, Any] = field(repr=False)
    tracker: dict[str, Any] = field(repr=False)

    def to_json(self) -> dict[str, Any]:
        return {"phase": self.phase, "index": self.index, "label": self.label,
                "repeat": self.repeat, "robot": self.robot, "tracker": self.tracker}

    @staticmethod
    def from_json(d: dict[str, Any]) -> MeasuredPoint:
        r, t = d["robot"], d["tracker"]
        return MeasuredPoint(
            phase=d["phase"], index=int(d["index"]), label=d["label"], repeat=int(d["repeat"]),
            base_from_flange=pose_from_json(r["base_from_flange"]),
            joints_rad=np.array(r["joints_rad"], dtype=float),
            tracker_mm=np.array([t["x_mm"], t["y_mm"], t["z_mm"]], dtype=float),
            robot=r, tracker=t,
        )


def pose_to_json(p: Pose) -> dict[str, Any]:
    """Pose as JSON: translation (mm) and unit quaternion (w, x, y, z)."""
    return {"translation_mm": [float(v) for v in p.translation_mm],
            "quat_wxyz": [float(v) for v in p.quat_wxyz()]}


def pose_from_json(d: dict[str, Any]) -> Pose:
    q = np.asarray(d["quat_wxyz"], dtype=float)
    return Pose.from_quat(d["translation_mm"], q / np.linalg.norm(q))
