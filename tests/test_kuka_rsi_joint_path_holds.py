"""Joint paths over KUKA RSI keep to the held-cycle limits, and run as long as the pre-flight planned.

A joint path (drivers/joint_path.py) is planned from the back-end's own dynamics
(``Robot.joint_path_dynamics``): for KUKA RSI its acceleration at most the held-cycle limit and
every joint's speed at most 90 % of the held-cycle speed (drivers/kuka_rsi/holds.py). Here a
joint path whose widest joint would turn at the envelope's 50°/s (45°/s after the joint path's
margin) is streamed to the mock controller, in Cartesian mode (RKorr: every cycle the nominal
forward kinematics of the path's joints) and in axis mode (AKorr), and the axes the controller
drove are read back cycle by cycle. The servo follows an unheld command exactly, one cycle late
(its speed and acceleration limits are far above the plan's), so its axes' per-cycle speed and
second difference are the command's. The control: ``held_cycles = 0`` (the bound off) drives the
same path beyond the held-cycle speed, so the assertion can fail.

The pre-flight (procedure/run/preflight.py) plans joint paths from a driver built but not
connected (``takes_joint_paths``): its planned duration of the same path is compared with the
cycles the driver streamed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from kuka_rsi_rig import DT, options
from kuka_rsi_rig import rig as _rig

from robcal.drivers.joint_path import joint_path_limits, plan_joint_move
from robcal.drivers.kuka_rsi import KukaRsiRobot
from robcal.drivers.path_limits import PathLimiter
from robcal.drivers.robot import SafetyEnvelope
from robcal.kinematics import nominal

pytestmark = pytest.mark.timeout(120)

SAFETY_SPEED = math.radians(50.0)  # the kinematics dry-run's [safety].max_joint_speed_deg_s
JOINT = dict(joint_accel_deg_s2=300.0, joint_jerk_deg_s3=3000.0)  # as the kinematics dry-run's
DQ_DEG = np.array([8.0, 3.0, -4.0, 20.0, 6.0, -25.0])  # A6 turns farthest: it reaches cruise


def _stream(correction: str, held_cycles: int):
    """Stream the joint path from the rig's start by DQ_DEG; returns the rig's controller's
    recorded axes (rad) and applied corrections over the move, the pre-flight's plan of the same
    path, the driver's hold limits and whether the driver moved along a joint path."""
    kin = nominal("kr16_2")
    env = SafetyEnvelope(max_joint_speed_rad_s=SAFETY_SPEED, max_angular_speed_rad_s=math.radians(90.0))
    opts = options(correction=correction, held_cycles=held_cycles, **JOINT)
    # the pre-flight's view: the driver built, not connected (procedure/run/preflight.takes_joint_paths)
    unconnected = KukaRsiRobot(opts, envelope=env)
    r = _rig(opts=opts, envelope=env)
    try:
        robot, ctl = r.robot, r.ctl
        robot.path_limit = PathLimiter(kin, max_joint_speed_rad_s=SAFETY_SPEED,
                                       max_angular_speed_rad_s=math.radians(90.0))
        q0 = robot.read_joints().joints_rad
        target = kin.fk(q0 + np.radians(DQ_DEG))
        jl = joint_path_limits(kin, env, *unconnected.joint_path_dynamics())
        planned = plan_joint_move(kin, q0, target, jl, envelope=env)
        n0 = len(ctl.history)
        how = robot.move_joint_path(target, line_speed_mm_s=100.0, timeout_s=60.0)
        assert ctl.state == "running" and "gear torque" not in ctl.error_text, ctl.error_text
        reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
        assert np.linalg.norm(reached.translation_mm - target.translation_mm) < 0.02
        hist = list(ctl.history)[n0:]
        rows, accepted = ctl.commanded()
        q = np.array([h.q_act_rad for h in hist])
        return q, rows[n0:], accepted[n0:], planned, robot.hold_limits(), how
    finally:
        r.close()


@pytest.mark.parametrize("correction", ["cartesian", "joint"])
def test_a_streamed_joint_path_keeps_every_axis_within_the_hold_limits(correction: str) -> None:
    q, rows, accepted, planned, h, how = _stream(correction, held_cycles=8)
    assert how == "joint"
    qd = np.diff(q, axis=0) / DT
    speed = np.abs(qd)
    # a joint path at [safety] alone would turn A6 at 45°/s: the driver's cap is what holds it
    assert math.degrees(h.joint_speed_rad_s) < 0.9 * math.degrees(SAFETY_SPEED)
    assert speed.max() <= 0.9 * h.joint_speed_rad_s * 1.01, math.degrees(speed.max())
    assert speed[:, 5].max() > 0.8 * 0.9 * h.joint_speed_rad_s  # the path did reach its cruise
    # the second difference over three cycles the controller applied as sent (a held cycle is
    # the controller's own velocity step, not the plan's)
    acc = np.abs(np.diff(qd, axis=0)) / DT
    ok = accepted[2:] & accepted[1:-1] & accepted[:-2]
    assert ok.sum() > 50
    # at most the held-cycle acceleration (here the configured joint acceleration, the lower)
    limit = min(h.joint_accel_rad_s2, math.radians(JOINT["joint_accel_deg_s2"]))
    assert acc[ok].max() <= limit * 1.01, math.degrees(acc[ok].max())
    # the cycles the driver streamed (distinct applied corrections; a held cycle repeats one)
    # span the duration the pre-flight planned, within a cycle at each end
    moving = np.flatnonzero(np.any(np.abs(np.diff(rows, axis=0)) > 1e-9, axis=1))
    streamed_s = (moving[-1] - moving[0] + 1 - int((~accepted[moving[0]:moving[-1] + 1]).sum())) * DT
    assert streamed_s == pytest.approx(planned.duration_s, abs=2 * DT), (streamed_s, planned.duration_s)
    assert float(planned.peak_joint_speed_rad_s.max()) <= 0.9 * h.joint_speed_rad_s * (1 + 1e-9)


def test_without_the_hold_bound_the_same_joint_path_runs_faster_than_the_hold_limits() -> None:
    """The control: held_cycles = 0 leaves only [safety] (45°/s after the joint path's margin)."""
    q, _rows, _acc, planned, _h, how = _stream("cartesian", held_cycles=0)
    assert how == "joint"
    from robcal.drivers.kuka_rsi.holds import hold_limits

    bound = hold_limits(DT, 8, 0.5, 1000.0).joint_speed_rad_s  # the default bound's speed
    assert (np.abs(np.diff(q, axis=0)) / DT).max() > bound
    assert float(planned.peak_joint_speed_rad_s.max()) == pytest.approx(0.9 * SAFETY_SPEED, rel=1e-6)


@pytest.mark.parametrize("controller_ms", [12, 4])
def test_a_controller_cycle_other_than_the_planned_one_is_named(controller_ms, caplog) -> None:
    """Before the first frame (the pre-flight) the limits are planned at ``cycle_ms``, else the
    12 ms of #IPO; connected, the driver keeps to the limits of the cycle the controller runs. A
    4 ms controller (#IPO_FAST) with ``cycle_ms`` unset has a lower bound for 8 held cycles than
    12 ms: the driver then says so, with both speeds and the setting that makes them agree."""
    from robcal.drivers.kuka_rsi.holds import hold_limits
    from robcal.mocks.devices.kuka_rsi_controller import RsiControllerConfig

    opts = options()
    unconnected = KukaRsiRobot(opts)
    planned = unconnected.hold_limits()
    assert planned == hold_limits(0.012, opts.held_cycles, opts.drive_tolerance_deg, opts.drive_brake_deg_s2)
    # a frame every 4 ms of wall time
    cfg = RsiControllerConfig(cycle_ms=controller_ms, time_scale=controller_ms / 4.0)
    with caplog.at_level("WARNING", logger="robcal.drivers.kuka_rsi.driver"):
        r = _rig(opts=opts, cfg=cfg)
    try:
        now = r.robot.hold_limits()
        expected = hold_limits(controller_ms / 1000.0, opts.held_cycles, opts.drive_tolerance_deg,
                               opts.drive_brake_deg_s2)
        assert now == expected
        said = [rec.getMessage() for rec in caplog.records if "pre-flight planned" in rec.getMessage()]
        if controller_ms == 12:
            assert not said
        else:
            assert now.joint_speed_rad_s < planned.joint_speed_rad_s  # the tighter bound runs
            (msg,) = said
            assert "4 ms" in msg and "cycle_ms = 4" in msg
            assert f"{0.9 * math.degrees(planned.joint_speed_rad_s):.1f}°/s" in msg
            assert f"{0.9 * math.degrees(now.joint_speed_rad_s):.1f}°/s" in msg
    finally:
        r.close()
