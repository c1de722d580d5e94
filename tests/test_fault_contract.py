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
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope
from robcal.drivers.stop_outcome import STOP_CONFIRMED, STOP_NOT_SENT, STOP_OUTCOMES, STOP_SENT
from robcal.errors import (
    ConnectionLostError,
    ProgramStoppedError,
    ProtectiveStopError,
    ProtocolError,
    RobcalError,
    RobotFaultError,
)
from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.can.cia402_arm import Cia402ArmMock, axes_from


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
        elif fault == "bus_off":
            cell.faults.inject("robot", "bus_off", at_s=cell.clock.now() + 0.5, duration_s=1e9)
        with pytest.raises(RobcalError) as ei:
            robot.move_joints(q0 + np.radians([30.0, 0, 0, 30.0, 0, 30.0]), speed_rad_s=0.5, timeout_s=20.0)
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
