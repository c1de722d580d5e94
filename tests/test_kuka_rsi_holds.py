"""Lost replies in the middle of a fast move: what the controller's hold does, what the driver adds.

The faster motion of the kinematics dry-run (500 mm/s, 6000 mm/s², 60 000 mm/s³; 90°/s, 300°/s²,
3000°/s³ for the orientation) on the 12 ms mock controller (#IPO, robot time 3× wall time). A
straight line of 300 mm along X from the rig's start pose turns A3 at ~50°/s in its cruise and
~63°/s at its peak. The replies of 1, 2 or 3 consecutive cycles are lost from the cycle at which
the applied correction reaches a point of the line: the controller injects the fault itself at
that cycle (``inject_when``), so neither machine load nor a wall clock can move it.

What a lost reply does is decided by the controller (HOLDON=1): the command stops for that cycle,
a velocity step from v to 0 that no reply can undo. The arm cannot stop within a cycle at its
acceleration limit a, so it runs ahead of a command held n cycles by about n·v·dt − n(n+1)/2·a·dt²
(12 ms, 1000°/s²: 0.45° for one cycle at 49°/s, 0.61° at 63°/s); the mock reports a gear-torque
fault above 0.5°. The driver's part is what comes after the hold: the rest of the move continues
from the held sample (never a catch-up step) and must add no fault of its own. So each case is
judged by that figure, computed from the mock's parameters and the arm's measured speed:

- below the tolerance: no fault, the move lands, no applied step above speed × cycle and no
  applied acceleration above the limit outside the hold;
- above it: the fault comes in a held cycle (within the servo's lag), before any reply sent after
  the hold could reach the servo: the hold, not the driver's re-plan (docs/kuka-rsi.md, "Late or
  missed cycles at speed").
"""

from __future__ import annotations

import itertools
import math
import threading

import numpy as np
import pytest
from kuka_rsi_rig import DT, moved_mm, offset, options
from kuka_rsi_rig import rig as _rig

from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import RobotFaultError

pytestmark = pytest.mark.timeout(90)

SPEED = 500.0
ACCEL = 6000.0
FASTER = dict(accel_mm_s2=ACCEL, jerk_mm_s3=60000.0, angular_speed_deg_s=90.0,
              angular_accel_deg_s2=300.0, angular_jerk_deg_s3=3000.0)


def _fast_move_losing(n_lost: int, at_mm: float):
    """The 300 mm line at the faster settings; ``n_lost`` consecutive replies lost from the first
    cycle after the applied correction has moved ``at_mm`` (injected by the controller's own
    thread at that cycle). Returns the rig, the target, the mover's errors, the controller's
    record and the indices of the held cycles (the lost replies' cycles)."""
    r = _rig(opts=options(**FASTER), envelope=SafetyEnvelope(max_linear_speed_mm_s=SPEED))
    robot = r.robot
    start = robot.read_pose().base_from_flange
    target = offset(start, dx=300.0)
    errors: list[Exception] = []

    def run():
        try:
            robot.move_linear(target, speed_mm_s=SPEED, timeout_s=30)
        except Exception as exc:  # collected for the test to assert on
            errors.append(exc)

    fired = r.ctl.inject_when(moved_mm(r.ctl, 0, at_mm), "lose_reply", count=n_lost)
    t = threading.Thread(target=run)
    t.start()
    t.join(40)
    assert not t.is_alive()
    assert fired.is_set()
    hist = list(r.ctl.history)
    accepted = np.array([h.accepted for h in hist])
    rows, _ok = r.ctl.commanded()
    k0 = int(np.argmax(np.abs(rows[:, 0]) >= at_mm))  # the cycle the trigger saw
    held = np.flatnonzero(~accepted[k0:]) + k0
    return r, target, errors, hist, held[:n_lost]


def _hold_error_deg(ctl, v_deg_s: float, n: int) -> float:
    """How far an arm moving at ``v_deg_s`` runs ahead of a command held for ``n`` cycles when
    it brakes at the controller's acceleration limit (the mock's servo, from its parameters)."""
    a = ctl.config.max_joint_accel_deg_s2
    n_brake = min(n, int(v_deg_s / (a * DT)))
    return n_brake * v_deg_s * DT - n_brake * (n_brake + 1) / 2 * a * DT**2


# (lost replies, where on the 300 mm line): the cruise at 60 mm (A3 ~50°/s), the acceleration
# phase at 3 mm (A3 ~12°/s), the peak of A3 (~63°/s) at 260 mm
CASES = [(1, 60.0), (2, 3.0), (3, 3.0), (1, 260.0), (2, 260.0), (3, 260.0)]


@pytest.mark.parametrize(("n_lost", "at_mm"), CASES)
def test_lost_replies_in_a_fast_move_fault_only_where_the_hold_itself_exceeds_the_tolerance(
        n_lost, at_mm):
    r, target, errors, hist, held = _fast_move_losing(n_lost, at_mm)
    try:
        ctl, robot = r.ctl, r.robot
        # all lost, or RSI stopped in the middle of them (the mock's last record is the fault)
        assert held.size == n_lost or (ctl.state == "error" and held[-1] == len(hist) - 1)
        assert np.array_equal(held, np.arange(held[0], held[0] + held.size))  # consecutive
        q = np.array([h.q_act_rad for h in hist])
        v_deg_s = float(np.degrees(np.abs(q[held[0] - 1] - q[held[0] - 2])).max()) / DT
        predicted = _hold_error_deg(ctl, v_deg_s, n_lost)
        tol = ctl.config.following_error_deg
        assert abs(predicted - tol) > 0.03, (predicted, v_deg_s)  # each case clearly on one side
        fault_cycle = len(hist) - 1  # when RSI stopped: the mock records that cycle, then stops
        lag = ctl.config.lag_cycles
        if predicted < tol and ctl.state == "error":
            # only a cycle made late by this machine's own load, on a faster part of the line,
            # may stop it, and then in that held cycle too (the same physics): never the re-plan
            accepted = np.array([h.accepted for h in hist])
            others = [k for k in np.flatnonzero(~accepted[held[0]:]) + held[0] if k not in held]
            assert any(k + 1 <= fault_cycle <= k + lag for k in others), (ctl.error_text, others)
        elif predicted < tol:
            # the hold stays within the tolerance: no fault, the move lands, nothing steps after it
            assert not errors, errors
            assert ctl.state == "running" and "gear torque" not in ctl.error_text
            reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3,
                                         poll_s=0.01).base_from_flange
            assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
            rows, acc_ok = ctl.commanded()
            p = rows[:, :3]
            steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
            assert steps.max() <= SPEED * DT * (1 + 1e-6) + 1e-5  # never a catch-up step
            acc = np.linalg.norm(np.diff(p, 2, axis=0), axis=1) / DT**2
            ok = acc_ok[2:] & acc_ok[1:-1] & acc_ok[:-2]  # second differences without a hold
            assert acc[ok].max() <= ACCEL * 1.05
            st = robot.stats()
            assert st.late_cycles >= n_lost  # the controller's Delay grew by the lost replies
            if st.stale_frames == 0 and st.missed_cycles == 0:
                # the driver saw every frame, so it knew each lost reply's cycle was held and sent
                # that sample again (a loaded machine's drained frames hide some holds from it)
                assert st.held_cycles >= n_lost
        else:
            # the arm runs ahead of the held command by more than the tolerance while the
            # controller is still holding: the fault comes in a held cycle (within the servo's
            # lag), before any reply sent after the hold could reach the servo
            assert ctl.state == "error" and "gear torque" in ctl.error_text, ctl.error_text
            assert held[0] + 1 <= fault_cycle <= held[-1] + lag
            fe_deg = float(ctl.error_text.split("following error ")[1].split("°")[0])
            n_seen = fault_cycle - held[0] + 1 - lag  # held cycles the servo saw
            assert math.isclose(fe_deg, _hold_error_deg(ctl, v_deg_s, n_seen), abs_tol=0.03), fe_deg
            assert errors  # the driver reports the stopped controller
    finally:
        r.close()


# ---- the planner's bound: joint speed and acceleration at which k held cycles are absorbed ----

def test_hold_safe_speed_matches_the_closed_form_of_short_holds_and_falls_with_k():
    """One or two held cycles: the error e_k = k·v·dt − k(k+1)/2·a·dt² (the axis braking at a
    while the command stands) reaches the tolerance at v = (e_max + k(k+1)/2·a·dt²)/(k·dt): 53.7°/s
    and 38.8°/s at 12 ms with the mock's drives. Longer holds stop the axis, and its restart
    behind the resumed command bounds the speed too: lower, never higher, with k."""
    from robcal.drivers.kuka_rsi.holds import hold_limits

    a, dt, tol = 1000.0, 0.012, 0.5
    speeds = [math.degrees(hold_limits(dt, k, tol, a).joint_speed_rad_s) for k in range(1, 9)]
    for k in (1, 2):
        closed = (tol + k * (k + 1) / 2 * a * dt**2) / (k * dt)
        assert speeds[k - 1] == pytest.approx(closed, abs=0.25), (k, speeds)
    assert all(b <= s for s, b in itertools.pairwise(speeds)), speeds
    assert 20.0 < speeds[-1] < speeds[1]
    h = hold_limits(dt, 8, tol, a)
    assert math.degrees(h.joint_accel_rad_s2) == pytest.approx(a / 2)
    assert "8 consecutive held RSI cycles of 12 ms" in h.reason
    # a looser drive takes more: twice the tolerance, a higher speed
    assert hold_limits(dt, 8, 2 * tol, a).joint_speed_rad_s > h.joint_speed_rad_s


def test_every_rsi_plan_keeps_to_the_hold_limits():
    """Cartesian moves through the session's joint-speed limiter (capped by the driver), joint
    moves directly; held_cycles = 0 turns the bound off."""
    from robcal.drivers.kuka_rsi.driver import KukaRsiRobot
    from robcal.drivers.kuka_rsi.options import KukaRsiOptions
    from robcal.drivers.path_limits import PathLimiter
    from robcal.kinematics import kr16_2

    kin = kr16_2()
    base = PathLimiter(kin, max_joint_speed_rad_s=math.radians(50.0),
                       max_angular_speed_rad_s=math.radians(90.0))
    robot = KukaRsiRobot(KukaRsiOptions(cycle_ms=12.0))
    robot.path_limit = base
    h = robot.hold_limits()
    capped = robot.path_limit
    assert capped is not base and capped is robot.path_limit  # one capped limiter, kept
    assert np.allclose(capped.max_qd, np.minimum(base.max_qd, h.joint_speed_rad_s))
    assert capped.max_qdd == pytest.approx(h.joint_accel_rad_s2)
    off = KukaRsiRobot(KukaRsiOptions(cycle_ms=12.0, held_cycles=0))
    off.path_limit = base
    assert off.path_limit is base
    with pytest.raises(ValueError, match="held_cycles"):
        KukaRsiOptions(held_cycles=-1)


# lost replies at A3's peak of the 300 mm line; held_cycles 0: the driver's bound off (the control)
HELD = [(3, 8), (5, 8), (8, 8), (3, 0)]


@pytest.mark.parametrize(("n_lost", "held_cycles"), HELD)
def test_with_the_hold_limits_k_lost_replies_at_the_fastest_point_are_absorbed(n_lost, held_cycles):
    """The fast line with the session's joint-speed limiter (50°/s per axis, as the kinematics
    dry-run's [safety]) on the driver: the driver caps it at its held-cycle speed (8 cycles by
    default), so up to 8 consecutive lost replies where A3 turns fastest stop nothing and the move
    lands. Without the cap (held_cycles = 0) the same line at the envelope's 50°/s faults with 3."""
    from robcal.drivers.path_limits import PathLimiter
    from robcal.kinematics import kr16_2

    r = _rig(opts=options(**FASTER, held_cycles=held_cycles),
             envelope=SafetyEnvelope(max_linear_speed_mm_s=SPEED))
    try:
        robot, ctl = r.robot, r.ctl
        robot.path_limit = PathLimiter(kr16_2(), max_joint_speed_rad_s=math.radians(50.0),
                                       max_angular_speed_rad_s=math.radians(90.0),
                                       default_accel_mm_s2=ACCEL)
        start = robot.read_pose().base_from_flange
        target = offset(start, dx=300.0)
        fired = ctl.inject_when(moved_mm(ctl, 0, 260.0), "lose_reply", count=n_lost)
        if not held_cycles:
            with pytest.raises(RobotFaultError):
                robot.move_linear(target, speed_mm_s=SPEED, timeout_s=30)
            assert "gear torque" in ctl.error_text, ctl.error_text
            return
        robot.move_linear(target, speed_mm_s=SPEED, timeout_s=30)
        assert fired.is_set()
        assert ctl.state == "running" and "gear torque" not in ctl.error_text, ctl.error_text
        reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
        assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
        hist = list(ctl.history)
        q = np.array([h.q_act_rad for h in hist])
        rows, _ok = ctl.commanded()
        first_held = int(np.argmax(np.abs(rows[:, 0]) >= 260.0))  # the trigger's cycle
        # the axes up to the hold (after it they catch up with the resumed command)
        peak = float(np.degrees(np.abs(np.diff(q[:first_held], axis=0)).max())) / DT
        assert 15.0 < peak <= math.degrees(robot.hold_limits().joint_speed_rad_s), peak
        assert robot.stats().held_cycles >= n_lost
    finally:
        r.close()
