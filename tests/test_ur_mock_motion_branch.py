"""The UR mock's movel follows its straight line continuously however many controller cycles
one iteration of its loop advances (a time scale of 100 makes a punctual iteration 100 cycles,
a starved process many more): its joints stay on the branch the line starts on, as a real
controller's do, instead of jumping to another branch of the inverse kinematics in one step (the
mock walks a movel on a fixed 10 mm grid of its path, Move.joints_at)."""

from __future__ import annotations

import numpy as np

from robcal.geometry import Pose, exp_so3, log_so3
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.ur_controller.controller import UrController

# two flange poses (base frame, mm and rotation vector rad) of a UR5e TCP design: a 170 mm line
# with a large reorientation, from the joints the arm holds at the first (degrees)
START_MM_RV = [-559.4025, -57.0798, 562.9513, 1.10953817, 1.63978466, -1.0969186]
END_MM_RV = [-475.0483, -45.4664, 385.9427, -1.44548924, -1.46446256, -0.71732894]
START_JOINTS_DEG = [-17.1, -71.42, 55.24, -13.74, -30.58, -75.46]


def _pose(v: list[float]) -> Pose:
    return Pose.from_ur(np.array([v[0] / 1000.0, v[1] / 1000.0, v[2] / 1000.0, *v[3:]]))


def _continuous_end(kin, a: Pose, b: Pose, q: np.ndarray, n: int = 2000) -> np.ndarray:
    """The joints at ``b`` reached along the line a → b in ``n`` small IK steps."""
    w = log_so3(a.rotation.T @ b.rotation)
    for k in range(1, n + 1):
        s = k / n
        p = a.translation_mm + (b.translation_mm - a.translation_mm) * s
        q = kin.ik(Pose(a.rotation @ exp_so3(w * s), p), q)
    return q


def test_movel_in_one_starved_iteration_ends_on_the_branch_it_started_on() -> None:
    ctl = UrController(Cell.default(seed=0, robot="ur5e"))
    kin = ctl.kin
    a, b = _pose(START_MM_RV), _pose(END_MM_RV)
    q0 = kin.ik(a, np.radians(START_JOINTS_DEG))
    ctl.cell.robot.set_joints(q0)
    expected = _continuous_end(kin, a, b, q0)
    # the pair is one where a single IK step over the whole line lands on another branch
    assert np.abs(kin.ik(b, q0) - expected).max() > np.radians(90.0)
    ctl.start_move("movel", list(b.to_ur()), 0.25, 1.2, is_async=True)
    assert ctl.move is not None and not ctl.errors
    ctl._motion_tick(60.0)  # one iteration covering the whole move (60 s of robot time)
    assert ctl.move is None and not ctl.errors, ctl.errors
    q = np.asarray(ctl.cell.robot.joints_rad)
    assert np.abs(q - expected).max() < np.radians(0.01), np.degrees(q - expected)
    assert np.allclose(kin.fk(q).translation_mm, b.translation_mm, atol=1e-6)
