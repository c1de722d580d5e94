"""The simulated arm: the joints the mock controller sets, nominal and true flange poses."""

from __future__ import annotations

import itertools
import math
import threading
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from robcal.errors import ConfigError, UnreachableError
from robcal.geometry import FloatArray, Pose
from robcal.kinematics import Kinematics


class SimRobot:
    """The arm: joints the mock controller sets, nominal and true flange poses (base frame)."""

    def __init__(self, nominal: Kinematics, true: Kinematics, home_joints_rad: FloatArray,
                 repeatability_mm: float, link_radius_mm: float, rng: np.random.Generator,
                 lock: threading.RLock, clock: Any = None) -> None:
        self.nominal = nominal
        self.true = true
        self._home = np.array(home_joints_rad, dtype=np.float64)
        self._home.setflags(write=False)
        self.repeatability_mm = float(repeatability_mm)
        #: per-axis σ of the rest-position scatter: ISO 9283 RP = mean + 3·std of the 3-D
        #: distance; for an isotropic Gaussian that is 3.62 σ per axis.
        self.repeatability_sigma_mm = self.repeatability_mm / 3.62
        self.link_radius_mm = float(link_radius_mm)
        self._rng = rng
        self._lock = lock
        self._q = np.array(self._home)
        self._rest_offset_mm: FloatArray | None = None
        self._moving = False  # set_joints(moving=True): on a path, not at a rest position
        self._clock = clock  # the cell's clock (now()): when the arm last moved
        self._moved_at = -math.inf
        if not nominal.within_limits(self._q):
            raise ConfigError("home joints outside the limits: "
                              + "; ".join(nominal.limit_violations(self._q)))

    @property
    def home_joints_rad(self) -> FloatArray:
        return np.array(self._home)

    @property
    def joints_rad(self) -> FloatArray:
        """Current actual joints (rad), a copy."""
        with self._lock:
            return np.array(self._q)

    @property
    def moving(self) -> bool:
        """The last :meth:`set_joints` was a point on a path (``moving=True``)."""
        with self._lock:
            return self._moving

    @property
    def last_moved_s(self) -> float:
        """The cell clock's time (s) the joints last changed by more than :data:`MOVED_RAD` or were
        set on a path; -inf when they never did (or the arm has no clock)."""
        with self._lock:
            return self._moved_at

    def set_joints(self, q_rad: ArrayLike, *, moving: bool = False) -> None:
        """The mock controller moves the arm to ``q_rad`` (rad). Outside the limits: UnreachableError.

        ``moving=True``: a point on a path the controller is still moving along, not a rest
        position. A look at the true flange there (a tracker following the arm) draws nothing
        from the repeatability stream, so how often the arm was looked at while moving, which
        depends on timing, cannot shift the draws of the rest positions after it (the stream
        is consumed once per rest position looked at, in the order the arm reaches them). The
        controller's last call of a move, at rest, leaves ``moving`` False."""
        q = np.asarray(q_rad, dtype=np.float64).reshape(-1)
        if q.shape != (self.nominal.n_joints,) or not np.all(np.isfinite(q)):
            raise ValueError(f"set_joints: expected {self.nominal.n_joints} finite joint values (rad), "
                             f"got {q_rad!r}")
        if not self.nominal.within_limits(q):
            raise UnreachableError(f"set_joints: {'; '.join(self.nominal.limit_violations(q))}")
        with self._lock:
            if self._clock is not None and (moving or float(np.max(np.abs(q - self._q))) > MOVED_RAD):
                self._moved_at = float(self._clock.now())
            if not np.array_equal(q, self._q) or moving != self._moving:
                self._q = q.copy()
                self._rest_offset_mm = None  # a new rest position: a new repeatability draw
            self._moving = moving

    def move_to(self, base_from_flange: Pose) -> FloatArray:
        """Convenience for tests and the dry run: nominal IK from the current joints, then set."""
        q = self.nominal.ik(base_from_flange, self.joints_rad)
        self.set_joints(q)
        return q

    def flange_nominal(self) -> Pose:
        """base_from_flange as the controller reports it (nominal model, current joints)."""
        return self.nominal.fk(self.joints_rad)

    def flange_true(self) -> Pose:
        """base_from_flange of the real arm (true model + this rest position's repeatability;
        on a path, ``set_joints(moving=True)``, the true model alone: no draw)."""
        with self._lock:
            q = np.array(self._q)
            if self._moving:
                off = np.zeros(3)
            else:
                if self._rest_offset_mm is None:
                    self._rest_offset_mm = self._rng.normal(0.0, 1.0, 3) * self.repeatability_sigma_mm
                off = self._rest_offset_mm
        p = self.true.fk(q)
        return Pose(p.rotation, p.translation_mm + off)

    def link_segments_base_mm(self) -> list[tuple[FloatArray, FloatArray]]:
        """The arm's bulky links as segments in the base frame (true arm): base column to wrist."""
        pts = self.true.joint_positions_mm(self.joints_rad)
        chain = [np.zeros(3), *pts[: WRIST_INDEX.get(self.nominal.name, 3) + 1]]
        return [(a, b) for a, b in itertools.pairwise(chain)
                if float(np.linalg.norm(b - a)) > 1e-6]


#: a change of a joint larger than this (rad) is motion (for :attr:`SimRobot.last_moved_s`)
MOVED_RAD = 1e-9

#: index of the first wrist joint per model: links up to there can block the beam
WRIST_INDEX = {"kr16_2": 3, "ur5e": 3}


__all__ = ["MOVED_RAD", "WRIST_INDEX", "SimRobot"]
