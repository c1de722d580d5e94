"""Issue 21: one stop contract over every back-end (docs/robots.md, "Faults during a move").

For each back-end × the fault classes its mock can inject, a move is interrupted and the test
checks: (1) the stop / halt was commanded where the link allowed it (the mock's own log or state
shows it arriving, or shows that nothing could arrive); (2) the error ends with exactly one of
the three outcomes of :mod:`robcal.drivers.stop_outcome`, the true one, also on
``exc.stop_outcome``; (3) it is a RobcalError, which the runner's guard turns into a resumable
``RunStopped``. The harnesses are the back-ends' own (tests/kuka_rsi_rig.py, tests/ur_harness.py,
tests/test_modbus_faults.py, tests/test_cia402_driver.py's rig); faults fire on the devices'
events (a point of the motion, "when moving"), never after a guessed delay.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from kuka_rsi_rig import moved_mm
from kuka_rsi_rig import offset as rsi_offset
from kuka_rsi_rig import options as rsi_options
from kuka_rsi_rig import rig as rsi_rig
from test_modbus_faults import FAST as MODBUS_FAST
from test_modbus_faults import MockTarget, resumable
from test_modbus_faults import offset as modbus_offset
from ur_harness import HAVE_UR_RTDE, MockUr
from waiting import wait_until

from robcal.drivers.cia402_can.driver import DriveFaultError, HeartbeatLostError
from robcal.drivers.modbus.driver import DeviceFailureError, MoveInterruptedError
from robcal.drivers.piper_can.driver import PiperFaultError
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope
from robcal.drivers.stop_outcome import STOP_CONFIRMED, STOP_NOT_SENT, STOP_OUTCOMES, STOP_SENT
from robcal.errors import (
    ConnectionLostError,
    DeviceTimeoutError,
    ProgramStoppedError,
    ProtectiveStopError,
    ProtocolError,
    RobcalError,
    RobotFaultError,
)
from robcal.geometry import Pose
from robcal.mocks.can.cia402_arm import Cia402ArmMock, axes_from
from robcal.mocks.can.piper_controller import PiperMock
from robcal.mocks.cell import Cell


class Case:
    """One fault on one back-end: ``run()`` returns (robot, the error, the evidence that the stop
    arrived: True / False as the device saw it, None where the device cannot tell)."""

    def __init__(self, backend: str, fault: str, error: type[BaseException], outcome: str,
                 run: Callable[[], tuple[Any, BaseException, bool | None]]) -> None:
        self.backend, self.fault, self.error, self.outcome, self.run = backend, fault, error, outcome, run


# ---- Modbus (robcal's mock; the peer is tests/test_modbus_faults.py's) -------------------------
def modbus(fault: str) -> tuple[Any, BaseException, bool | None]:
    t = MockTarget()
    try:
        robot = open_robot("modbus", {"url": t.url, "profile": "robcal-mailbox", **MODBUS_FAST})
        with pytest.raises(RobcalError) as ei, robot:
            start = robot.read_pose().base_from_flange
            t.arm(fault)
            robot.move_linear(modbus_offset(start, -60.0), speed_mm_s=20.0)
        stops = t.received("stop")  # the fault's stop, then close's where the link allows it
        return robot, ei.value, bool(stops)
    finally:
        t.close()


# ---- KUKA RSI -------------------------------------------------------------------------------------
def rsi(fault: str) -> tuple[Any, BaseException, bool | None]:
    opts = {"malformed": {"max_malformed_frames": 4}, "late": {"max_late_cycles": 3}}.get(fault, {})
    r = rsi_rig(opts=rsi_options(**opts))
    try:
        robot, ctl = r.robot, r.ctl
        start = robot.read_pose().base_from_flange
        at = moved_mm(ctl, 0, 2.0)
        if fault == "controller_stop":
            ctl.inject_when(at, "controller_stop")
        elif fault == "lost_link":
            ctl.inject_when(at, "drop", count=10**6)  # no frames from here on
        elif fault == "malformed":
            ctl.inject_when(at, "malformed", count=4)  # at the threshold, then good frames again
        elif fault == "late":
            ctl.inject_when(at, "lose_reply", count=4)  # the controller counts 4 late cycles
        elif fault == "die":
            threading.Thread(target=lambda: ctl.wait_for(at) and ctl.close(), daemon=True).start()
        with pytest.raises(RobcalError) as ei:
            robot.move_linear(rsi_offset(start, dx=40.0), speed_mm_s=50.0)
        stop_seen = any(h.stop for h in ctl.history)  # <Stop>1</Stop> accepted by the controller
        if stop_seen:
            assert ctl.state == "finished", ctl.state
        return robot, ei.value, stop_seen
    finally:
        r.close()


# ---- UR RTDE ---------------------------------------------------------------------------------------
def ur(fault: str) -> tuple[Any, BaseException, bool | None]:
    if not HAVE_UR_RTDE:
        pytest.skip("ur_rtde is not installed (the 'ur' extra)")
    env = SafetyEnvelope(box_min_mm=(-900.0, -700.0, 0.0), box_max_mm=(900.0, 700.0, 1000.0),
                         max_linear_speed_mm_s=300.0, max_joint_speed_rad_s=1.0)
    with MockUr("--version", "5.11") as m:
        robot = open_robot("ur-rtde", {"host": m.host, "stall_timeout_s": 0.3}, envelope=env)
        with pytest.raises(RobcalError) as ei, robot:
            start = robot.read_pose().base_from_flange
            if fault == "protective_stop":
                m.fault("protective_stop", after_move_s=0.2)
            elif fault == "program_stop":
                m.fault("program_stop", after_moves=1)
            elif fault == "stall":
                m.fault("stall", duration_s=1e6)
            elif fault == "disconnect":
                m.fault("disconnect", after_moves=1)
            robot.move_linear(Pose(start.rotation, start.translation_mm + np.array([0.0, 0.0, 150.0])),
                              speed_mm_s=100.0)
        st = m.state()
        if fault == "stall":
            m.control("clear", kind="stall")
        # the controller stopped on its own (safety bits / program), or the dashboard's stop arrived
        own = bool(st["safety_status_bits"] & (1 << 2)) or st["runtime_state"] != 2
        return robot, ei.value, own or "stop" in [c.lower() for c in st["dashboard"]]


# ---- CiA 402 ----------------------------------------------------------------------------------------
_channels = itertools.count()


def cia402(fault: str) -> tuple[Any, BaseException, bool | None]:
    cell = Cell.default(seed=0, robot="kr16_2")
    cell.clock.time_scale = 20.0
    channel = f"contract{next(_channels)}-{time.monotonic_ns()}"
    sign = [1, -1, 1, 1, -1, 1]
    mock = Cia402ArmMock(cell, axes_from({}, {"sign": sign}, 6, "t"),
                         {"interface": "virtual", "channel": channel}).start()
    robot = open_robot("cia402-can", {"interface": "virtual", "channel": channel, "model": "kr16_2",
                                      "counts_per_rev": [2.0**20] * 6, "heartbeat_ms": 20, "sign": sign},
                       envelope=SafetyEnvelope(max_joint_speed_rad_s=1.0))
    try:
        robot.connect()
        q0 = robot.read_joints().joints_rad
        if fault == "drive_fault":
            cell.faults.inject("robot", "drive_fault", joint=4, code=0x2310, when="moving")
        elif fault == "heartbeat_lost":
            cell.faults.inject("robot", "heartbeat_lost", joint=2, when="moving")
        elif fault == "bus_off":  # from the first moving cycle (a fixed time raced the SDO set-up)
            def when_moving() -> None:
                if wait_until(lambda: any(d.profile is not None for d in mock.drives), "a drive moving"):
                    cell.faults.inject("robot", "bus_off", at_s=cell.clock.now(), duration_s=1e9)
            threading.Thread(target=when_moving, daemon=True).start()
        speed, timeout_s = (0.02, 0.5) if fault == "move_timeout" else (0.5, 20.0)  # ~26 s at 20×
        with pytest.raises(RobcalError) as ei:
            robot.move_joints(q0 + np.radians([30.0, 0, 0, 30.0, 0, 30.0]), speed_rad_s=speed,
                              timeout_s=timeout_s)
        silent = {"drive_fault": 3, "heartbeat_lost": 1}.get(fault)  # the faulted drive's index
        reachable = [d for i, d in enumerate(mock.drives) if i != silent]
        if fault == "bus_off":
            halted: bool | None = None  # frames dropped by the mock's controller: nothing can arrive
        else:
            halted = bool(wait_until(lambda: all(d.controlword & 0x100 for d in reachable),
                                     "the halt on every reachable drive"))
        return robot, ei.value, halted
    finally:
        robot.close()
        mock.stop()


# ---- AgileX PiPER -----------------------------------------------------------------------------------
def piper(fault: str) -> tuple[Any, BaseException, bool | None]:
    """A joint move of the PiPER mock (2× clock, ~2 s of wall time) with the fault: the arm refuses
    the target (J6 beyond its limit: arm status 0x04), the move's frames lost on the bus, the
    bus silent both ways from the first moving cycle (frozen), the controller gone (dies), the
    arm's own collision stop. The mock's ``control_log`` is the evidence: the emergency stop
    arriving (or not), and close's motor disable after it."""
    cell = Cell.default(seed=0, robot="piper")
    cell.clock.time_scale = 2.0
    channel = f"contract-piper{next(_channels)}-{time.monotonic_ns()}"
    mock = PiperMock(cell, {"interface": "virtual", "channel": channel}).start()
    robot = open_robot("piper-can", {"interface": "virtual", "channel": channel})
    try:
        robot.connect()
        q0 = robot.read_joints().joints_rad
        step = np.radians([30.0, 20.0, -20.0, 30.0, 20.0, 30.0])
        if fault == "refused":
            step = np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 200.0])
        elif fault == "frames_lost":
            cell.faults.inject("robot", "can_drop", count=4)  # 0x151 and the three target frames
        elif fault == "collision":
            cell.faults.inject("robot", "piper_fault", status=0x07)  # on the first moving cycle
        elif fault in ("frozen", "dies"):
            def when_moving() -> None:
                if wait_until(lambda: mock._plan is not None, "the PiPER mock moving"):
                    if fault == "frozen":
                        cell.faults.inject("robot", "bus_off", at_s=cell.clock.now(), duration_s=1e9)
                    else:
                        mock.stop()
            threading.Thread(target=when_moving, daemon=True).start()
        with pytest.raises(RobcalError) as ei:
            robot.move_joints(q0 + step, speed_rad_s=0.2, timeout_s=30.0)
        during = [name for name, _moving in mock.control_log[2:]]  # after connect's resume + enable
        robot.close()
        after = [name for name, _moving in mock.control_log[2:]]
        if fault not in ("frozen", "dies"):  # the safe close: the stop again, the motors disabled
            assert after[-2:] == ["estop", "disable"], mock.control_log
        return robot, ei.value, "estop" in during
    finally:
        robot.close()
        mock.stop()


CASES = [
    # the device answers with an error / reports its own fault; the link drops once, resets on
    # every request, freezes, the device process dies
    Case("modbus", "exception", DeviceFailureError, STOP_CONFIRMED, lambda: modbus("exception")),
    Case("modbus", "drop", MoveInterruptedError, STOP_CONFIRMED, lambda: modbus("drop")),
    Case("modbus", "reset", MoveInterruptedError, STOP_SENT, lambda: modbus("reset")),
    Case("modbus", "freeze", MoveInterruptedError, STOP_SENT, lambda: modbus("freeze")),
    Case("modbus", "die", MoveInterruptedError, STOP_NOT_SENT, lambda: modbus("die")),
    Case("modbus", "fault", RobotFaultError, STOP_CONFIRMED, lambda: modbus("fault")),
    # RSI: no request/reply, a reply is the only way to send: Stop needs the controller's frames
    Case("kuka-rsi", "controller_stop", RobotFaultError, STOP_NOT_SENT, lambda: rsi("controller_stop")),
    Case("kuka-rsi", "lost_link", RobotFaultError, STOP_NOT_SENT, lambda: rsi("lost_link")),
    Case("kuka-rsi", "die", RobotFaultError, STOP_NOT_SENT, lambda: rsi("die")),
    Case("kuka-rsi", "malformed", ProtocolError, STOP_CONFIRMED, lambda: rsi("malformed")),
    Case("kuka-rsi", "late", RobotFaultError, STOP_CONFIRMED, lambda: rsi("late")),
    Case("ur-rtde", "protective_stop", ProtectiveStopError, STOP_CONFIRMED, lambda: ur("protective_stop")),
    Case("ur-rtde", "program_stop", ProgramStoppedError, STOP_CONFIRMED, lambda: ur("program_stop")),
    Case("ur-rtde", "stall", ConnectionLostError, STOP_CONFIRMED, lambda: ur("stall")),
    Case("ur-rtde", "disconnect", ConnectionLostError, STOP_CONFIRMED, lambda: ur("disconnect")),
    Case("cia402-can", "drive_fault", DriveFaultError, STOP_CONFIRMED, lambda: cia402("drive_fault")),
    Case("cia402-can", "heartbeat_lost", HeartbeatLostError, STOP_SENT, lambda: cia402("heartbeat_lost")),
    Case("cia402-can", "bus_off", HeartbeatLostError, STOP_SENT, lambda: cia402("bus_off")),
    Case("cia402-can", "move_timeout", DeviceTimeoutError, STOP_CONFIRMED, lambda: cia402("move_timeout")),
    # PiPER: CAN has no connection to reset; the controller answers no request (feedback only)
    Case("piper-can", "refused", PiperFaultError, STOP_CONFIRMED, lambda: piper("refused")),
    Case("piper-can", "frames_lost", DeviceTimeoutError, STOP_CONFIRMED, lambda: piper("frames_lost")),
    Case("piper-can", "frozen", ConnectionLostError, STOP_SENT, lambda: piper("frozen")),
    Case("piper-can", "dies", ConnectionLostError, STOP_SENT, lambda: piper("dies")),
    Case("piper-can", "collision", PiperFaultError, STOP_CONFIRMED, lambda: piper("collision")),
]


@pytest.mark.parametrize("case", CASES, ids=[f"{c.backend}-{c.fault}" for c in CASES])
def test_a_fault_during_a_move_stops_and_tells_the_truth(case: Case) -> None:
    robot, exc, arrived = case.run()
    assert isinstance(exc, case.error), f"{type(exc).__name__}: {exc}"
    msg = str(exc)
    # (2) exactly one of the three, the true one, at the end, and on the attribute
    assert [o for o in STOP_OUTCOMES if o in msg] == [case.outcome], msg
    assert msg.endswith(case.outcome), msg
    assert exc.stop_outcome == case.outcome  # type: ignore[attr-defined]
    # (1) commanded where the link allowed it: what the device saw agrees with the claim
    if arrived is not None:
        if case.outcome == STOP_NOT_SENT:
            assert not arrived, f"{case.backend}: the stop arrived, yet the error says it could not be sent"
        elif case.outcome == STOP_CONFIRMED:
            assert arrived, f"{case.backend}: 'confirmed', yet the device never saw the stop"
    # (3) resumable: the runner's guard makes a RunStopped of it that keeps the outcome
    stopped = resumable(robot, exc)
    assert "resumable" in str(stopped) and case.outcome in str(stopped)
