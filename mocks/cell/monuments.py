"""Monuments in the simulated cell (``[mock.monuments]``): fixed nests in a cell frame, the robot
base's place in that frame, a tracker that can be set up anew for each session, bumped nests.

    [mock.monuments]
    cell_from_base = { translation_mm = [...], kuka_abc_deg = [...] }  # the robot base in the cell
    placement = 0          # 0: the tracker stands where [mock.truth].tracker_from_base puts it;
                           # N > 0: set up anew, a different seeded place per N (±300 mm, ±25° about
                           # its vertical axis), as on a site where it is carried in for each check
    base_moved_mm = [0, 0, 0]   # the robot base moved since (cell frame): the drift to find
    [mock.monuments.points]     # the nests, cell frame (mm)
    M1 = [x, y, z]
    [mock.monuments.bumped_mm]  # an injected fault: nests knocked off their place (cell frame, mm)
    M3 = [0.0, 0.0, 1.5]

Truth: ``tracker_from_cell`` of this session, ``cell_from_base`` (with the move), and so the
cell's ``tracker_from_base`` = tracker_from_cell · cell_from_base. A mock tracker that points its
head within :data:`CAPTURE_HALF_ANGLE_RAD` of a nest sees that nest's reflector
(:meth:`MonumentTruth.nest_near`) instead of the robot's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from robcal.geometry import FloatArray, Pose, rotation_about
from robcal.mocks.cell.config import read_pose
from robcal.tomlcheck import Reader

#: how close to a nest's direction the head must point for the nest to be in the ATR's view
CAPTURE_HALF_ANGLE_RAD = 0.02


@dataclass
class MonumentTruth:
    cell_from_base: Pose                  # the base now (with base_moved_mm)
    tracker_from_cell: Pose               # where the tracker stands this session
    points_cell_mm: dict[str, FloatArray]  # where the nests are now (bumps included)
    nominal_cell_mm: dict[str, FloatArray] = field(default_factory=dict)  # before any bump

    def tracker_mm(self, name: str) -> FloatArray:
        return self.tracker_from_cell.apply(self.points_cell_mm[name])

    def bump(self, name: str, offset_mm: FloatArray) -> None:
        """Inject a fault: knock nest ``name`` by ``offset_mm`` (cell frame)."""
        if name not in self.points_cell_mm:
            raise KeyError(f"no monument {name!r}; known: {', '.join(self.points_cell_mm)}")
        self.points_cell_mm[name] = self.points_cell_mm[name] + np.asarray(offset_mm, dtype=float)

    def nest_near(self, direction: FloatArray) -> FloatArray | None:
        """The nest (tracker frame, mm) whose direction is within the capture angle of the head
        direction ``direction`` (a vector in the tracker frame), the nearest one; else None."""
        d = np.asarray(direction, dtype=float)
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        best, best_ang = None, CAPTURE_HALF_ANGLE_RAD
        for name in self.points_cell_mm:
            p = self.tracker_mm(name)
            ang = math.acos(max(-1.0, min(1.0, float(p @ d) / max(float(np.linalg.norm(p)), 1e-12))))
            if ang <= best_ang:
                best, best_ang = p, ang
        return best


def read_monuments(r: Reader | None, tracker_from_base: Pose,
                   seed: int) -> tuple[MonumentTruth | None, Pose]:
    """``[mock.monuments]`` → the monument truth and this session's ``tracker_from_base``."""
    if r is None:
        return None, tracker_from_base
    cfb0 = read_pose(r, "cell_from_base", Pose.identity())
    placement = r.integer("placement", 0, min=0)
    moved = r.vector("base_moved_mm", 3, [0.0, 0.0, 0.0])
    pts = r.sub("points")
    if pts is None:
        raise r.error("points", "missing: the nests, [mock.monuments.points] NAME = [x, y, z] (mm)")
    names = list(pts.table)
    if len(names) < 3:
        raise pts.error(None, f"expected at least 3 nests, got {len(names)}")
    points = {n: np.asarray(pts.vector(n, 3, None), dtype=float) for n in names}
    pts.done()
    bumped = {}
    b = r.sub("bumped_mm")
    if b is not None:
        for n in list(b.table):
            if n not in points:
                raise b.error(n, f"no such nest; known: {', '.join(names)}")
            bumped[n] = np.asarray(b.vector(n, 3, None), dtype=float)
        b.done()
    r.done()
    # the tracker's place at placement 0: the configured tracker_from_base, the base where it was
    tracker_from_cell = tracker_from_base @ cfb0.inverse()
    if placement > 0:
        rng = np.random.default_rng(np.random.SeedSequence([seed, placement, 0x6D6F6E]))
        turn = rotation_about([0.0, 0.0, 1.0], math.radians(rng.uniform(-25.0, 25.0)))
        shift = np.array([rng.uniform(-300, 300), rng.uniform(-300, 300), rng.uniform(-50, 50)])
        # the tracker turned about its own vertical axis and carried by `shift`: points seen from it
        tracker_from_cell = Pose(turn, shift) @ tracker_from_cell
    cfb = Pose(np.eye(3), np.asarray(moved, dtype=float)) @ cfb0
    now = {n: p + bumped.get(n, 0.0) for n, p in points.items()}
    truth = MonumentTruth(cfb, tracker_from_cell, now, {n: p.copy() for n, p in points.items()})
    return truth, tracker_from_cell @ cfb
