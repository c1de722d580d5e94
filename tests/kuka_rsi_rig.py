"""Shared set-up of the KUKA RSI tests: the driver against the mock controller on loopback.

Faults are triggered on the controller's cycles (``ctl.wait_for`` a point of the motion), never
after a guessed wall-clock delay; the checks read what the controller applied each cycle
(``ctl.commanded()``), holds included.
"""

from __future__ import annotations

import numpy as np

from robcal.drivers.kuka_rsi import KukaRsiOptions, KukaRsiRobot
from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

START_DEG = (10.0, -80.0, 100.0, 5.0, 40.0, -10.0)  # away from the wrist singularity (A5 = 0)
FAST = {"cycle_ms": 12, "time_scale": 3.0}  # robot time 3x wall: a frame every 4 ms, IPOC += 12
DT = 0.012  # robot seconds per cycle with FAST
ACCEL = 2000.0  # mm/s², the test options' linear acceleration
JERK = 20000.0


def cell():
    """The simulated cell (KR 16-2), its arm at a well-conditioned start pose."""
    c = Cell.default(seed=0)
    c.robot.set_joints(np.radians(START_DEG))
    return c


def options(**kw):
    base = dict(host="127.0.0.1", port=0, connect_timeout_s=20.0, receive_timeout_s=0.5,
                accel_mm_s2=ACCEL, jerk_mm_s3=JERK, angular_speed_deg_s=30.0,
                angular_accel_deg_s2=300.0, angular_jerk_deg_s3=3000.0)
    base.update(kw)
    return KukaRsiOptions(**base)


class Rig:
    def __init__(self, cell, robot, ctl):
        self.cell, self.robot, self.ctl = cell, robot, ctl

    def close(self):
        self.robot.close()
        self.ctl.close()


def rig(c=None, *, opts=None, cfg=None, record=True, envelope=None, connect=True):
    c = c or cell()
    robot = KukaRsiRobot(opts or options(), envelope=envelope)
    host, port = robot.bind()
    ctl = KukaRsiController(c, (host, port), config=cfg or RsiControllerConfig(**FAST), record=record)
    ctl.start()
    if connect:
        try:
            robot.connect()
        except BaseException:
            ctl.close()
            robot.close()
            raise
    return Rig(c, robot, ctl)


def offset(pose: Pose, dx=0.0, dy=0.0, dz=0.0, da=0.0, db=0.0, dc=0.0) -> Pose:
    x, y, z, a, b, c = pose.to_kuka()
    return Pose.from_kuka(x + dx, y + dy, z + dz, a + da, b + db, c + dc)


def moved_mm(ctl: KukaRsiController, axis: int, mm: float):
    """A predicate for ``ctl.wait_for``: the applied correction has moved ``mm`` along ``axis``."""
    def pred(c: KukaRsiController) -> bool:
        for h in reversed(c.history[-4:]):
            if h.accepted and h.rkorr is not None:
                return abs(h.rkorr[axis]) >= mm
        return False
    return pred


def steps_and_accels(ctl: KukaRsiController, dt: float = DT):
    """Per cycle the applied correction's translation step (mm) and, where neither that cycle
    nor its neighbours were late, the second difference as an acceleration (mm/s²)."""
    rows, accepted = ctl.commanded()
    p = rows[:, :3]
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    acc = np.linalg.norm(np.diff(p, 2, axis=0), axis=1) / dt**2
    ok = accepted[2:] & accepted[1:-1] & accepted[:-2]
    return steps, acc[ok], int((~accepted).sum())
