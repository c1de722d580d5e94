"""Object-level fakes of a robot and a tracker for plan/runner unit tests only.

(Device-level tests use the protocol mocks over real sockets; these fakes exist so that the
runner's bookkeeping — journal, retries, resume — is tested fast and deterministically.)
"""

from __future__ import annotations

import numpy as np

from robcal.drivers.robot import Capabilities, JointSample, PoseSample, Robot, RobotStatus
from robcal.drivers.tracker import Measurement, Tracker, TrackerIdentity
from robcal.errors import BeamBrokenError, RobotFaultError
from robcal.geometry import Pose

TRUE_TRACKER_FROM_BASE = Pose.from_kuka(2900.0, -50.0, 750.0, -150.0, 0.3, -0.2)
TRUE_TCP_MM = np.array([12.0, -8.0, 95.0])


class FakeRobot(Robot):
    name = "fake"
    capabilities = Capabilities(cartesian_moves=True, joint_moves=False, streaming=False,
                                native_rotation="quat_wxyz", pose_resolution_mm=1e-6,
                                angle_resolution_rad=1e-9, joint_resolution_rad=1e-9,
                                measured_pose=True, measured_joints=True)

    def __init__(self, envelope=None, *, fail_on_move: int | None = None, serial: str = "R1"):
        super().__init__(envelope)
        self.pose = Pose.from_kuka(1200.0, 0.0, 1000.0, 0.0, 90.0, 0.0)
        self.moves = 0
        self.fail_on_move = fail_on_move
        self.stops = 0
        self.serial = serial

    def _connect_internal(self):
        return {"controller": "fake", "serial": self.serial}

    def _close_internal(self):
        pass

    def _status_internal(self):
        return RobotStatus(enabled=True, moving=False)

    def _read_pose_internal(self):
        return PoseSample(self.pose)

    def _read_joints_internal(self):
        return JointSample(np.zeros(6))

    def _stop_internal(self):
        self.stops += 1

    def _move_linear_internal(self, target, speed_mm_s, accel_mm_s2, timeout_s):
        self.moves += 1
        if self.fail_on_move is not None and self.moves == self.fail_on_move:
            raise RobotFaultError("injected controller fault", code=42, device="fake")
        self.pose = target


class FakeTracker(Tracker):
    dialect = "fake"

    def __init__(self, robot: FakeRobot, *, seed: int = 0, sigma_mm: float = 0.02,
                 beam_breaks: int = 0, tracker_from_base: Pose = TRUE_TRACKER_FROM_BASE,
                 tcp_mm: np.ndarray = TRUE_TCP_MM, fixed_mm: dict[str, np.ndarray] | None = None):
        super().__init__()
        self.fixed_mm = dict(fixed_mm or {})  # fixed reflectors (monuments), tracker frame
        self.aim: np.ndarray | None = None
        self.tracker_from_base = tracker_from_base
        self.tcp_mm = np.asarray(tcp_mm, dtype=float)
        self.robot = robot
        self.rng = np.random.default_rng(seed)
        self.sigma_mm = sigma_mm
        self.beam_breaks = beam_breaks
        self.searches = 0
        self.calls = 0

    def true_point(self) -> np.ndarray:
        return self.tracker_from_base.apply(self.robot.pose.apply(self.tcp_mm))

    def _connect_internal(self):
        return TrackerIdentity(dialect="fake", model="FT-1", serial="T1")

    def _close_internal(self):
        pass

    def _search_internal(self, near, radius_mm):
        self.searches += 1
        if near is not None:
            self.aim = np.asarray(near, dtype=float)

    def _point_to_internal(self, xyz_mm):
        self.aim = np.asarray(xyz_mm, dtype=float)

    def _target(self) -> np.ndarray:
        """The fixed reflector the head points at (within 50 mm), else the robot's."""
        if self.aim is not None and self.fixed_mm:
            name = min(self.fixed_mm, key=lambda n: np.linalg.norm(self.fixed_mm[n] - self.aim))
            if np.linalg.norm(self.fixed_mm[name] - self.aim) < 50.0:
                return np.asarray(self.fixed_mm[name], dtype=float)
        return self.true_point()

    def _measure_internal(self, duration_s, timeout_s):
        self.calls += 1
        if self.beam_breaks > 0:
            self.beam_breaks -= 1
            raise BeamBrokenError("beam interrupted", code=1, device="fake")
        return Measurement(xyz_mm=self._target() + self.rng.normal(0, self.sigma_mm, 3))
