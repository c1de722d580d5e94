"""Issue 21: every fault during a Modbus move leaves the robot stopped and the error tells the
truth, against robcal's mock and against a peer written from docs/modbus.md alone
(tests/peers/modbus_mailbox_peer.py, pyModbusTCP's server, no robcal code).

For each fault class × target: (1) the stop was commanded where the link allowed it (the
device's log shows it arriving), (2) confirmed by reading the state back where possible, (3)
the error says which of "stopped, confirmed" / "stop sent, not confirmed" / "could not send the
stop" holds, (4) the error is a RobcalError, which the runner turns into a resumable RunStopped.
Tests wait on the devices' logs and clocks, never on sleeps; timeouts are short (0.2 s).
"""

from __future__ import annotations

import time
import types
from typing import Any

import numpy as np
import pytest
from peers.modbus_mailbox_peer import MailboxPeer
from waiting import wait_until

from robcal.drivers.modbus.driver import (
    STOP_CONFIRMED,
    STOP_NOT_SENT,
    STOP_OUTCOMES,
    STOP_SENT,
    DeviceFailureError,
    ModbusRobot,
    MoveInterruptedError,
)
from robcal.drivers.modbus.profile import profile_path
from robcal.drivers.registry import open_robot
from robcal.errors import RobcalError, RobotFaultError
from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.modbus_server import ModbusRobotMock
from robcal.procedure.run.runner import Runner, RunStopped

FAST = {"timeout_s": 0.2, "reconnect_s": 0.3, "stop_confirm_s": 1.0, "ack_timeout_s": 1.0}


class MockTarget:
    """robcal's own Modbus mock (pymodbus server on the simulated cell, 20× clock)."""

    def __init__(self, profile: str = "robcal-mailbox") -> None:
        self.cell = Cell.default(seed=5, time_scale=20.0)
        self.dev = ModbusRobotMock(self.cell, profile).start()
        self.url = self.dev.url

    def arm(self, kind: str) -> None:
        f = self.cell.faults
        many = 10**6  # "from then on"
        {"exception": lambda: f.inject("robot", "modbus_exception", code=4, when="moving"),
         "drop": lambda: f.inject("robot", "modbus_drop", when="moving"),
         "reset": lambda: f.inject("robot", "modbus_reset", count=many, when="moving"),
         "freeze": lambda: f.inject("robot", "modbus_freeze", count=many, when="moving", s=5.0),
         "die": lambda: f.inject("robot", "modbus_die", when="moving"),
         "fault": lambda: f.inject("robot", "robot_fault", code=3, at=0.3)}[kind]()

    def received(self, what: str) -> list[Any]:
        return [v for k, v in list(self.dev.received) if k == what]

    def hb_age_s(self) -> float:
        return time.monotonic() - self.dev._heartbeat_wall

    def close(self) -> None:
        self.dev.thaw()
        self.dev.stop()


class PeerTarget:
    """The peer written from docs/modbus.md (wall clock, the arm 20× faster than the speed)."""

    def __init__(self, hb_timeout_s: float = 2.0) -> None:
        self.dev = MailboxPeer(time_scale=20.0, hb_timeout_s=hb_timeout_s).start()
        self.url = self.dev.url

    def arm(self, kind: str) -> None:
        self.dev.arm(kind)

    def received(self, what: str) -> list[Any]:
        return self.dev.received(what)

    def hb_age_s(self) -> float:
        return self.dev.hb_age_s()

    def close(self) -> None:
        self.dev.stop()


def make(target: str, **kw: Any) -> MockTarget | PeerTarget:
    return MockTarget(**kw) if target == "mock" else PeerTarget(**kw)


def offset(pose: Pose, dx: float) -> Pose:
    return Pose(pose.rotation, pose.translation_mm + np.array([dx, 0.0, 0.0]))


#: fault class → (the error, what the error must say about the stop)
FAULTS = {
    "exception": (DeviceFailureError, STOP_CONFIRMED),  # exception 04 on a poll during the move
    "drop": (MoveInterruptedError, STOP_CONFIRMED),     # the link drops once
    "reset": (MoveInterruptedError, STOP_SENT),         # every request served, then reset
    "freeze": (MoveInterruptedError, STOP_SENT),        # requests served, no replies
    "die": (MoveInterruptedError, STOP_NOT_SENT),       # the device process dies
    "fault": (RobotFaultError, STOP_CONFIRMED),         # the robot reports its own fault
}


def resumable(robot: ModbusRobot, exc: BaseException) -> RunStopped:
    """What the runner's guard (procedure/run/runner.py) makes of the error raised in a move."""
    stub = types.SimpleNamespace(robot=robot, _interrupts=0, resume_hint="robcal run --resume R",
                                 emit=lambda rec: None)
    stub._safe_stop = lambda: Runner._safe_stop(stub)  # type: ignore[arg-type]

    def fail() -> None:
        raise exc

    with pytest.raises(RunStopped) as ei:
        Runner._guard(stub, 7, "move", fail)  # type: ignore[arg-type]
    return ei.value


@pytest.mark.parametrize("fault", list(FAULTS))
@pytest.mark.parametrize("target", ["mock", "peer"])
def test_a_fault_during_a_move_commands_the_stop_and_says_what_holds(target: str, fault: str) -> None:
    cls, outcome = FAULTS[fault]
    t = make(target)
    try:
        robot = open_robot("modbus", {"url": t.url, "profile": "robcal-mailbox", **FAST})
        at_fault: list[Any] = []
        with pytest.raises(cls) as ei:
            with robot:
                start = robot.read_pose().base_from_flange
                t.arm(fault)
                try:
                    robot.move_linear(offset(start, -60.0), speed_mm_s=20.0)
                finally:
                    at_fault.extend(t.received("stop"))
        msg = str(ei.value)
        # (3) exactly one of the three, and the right one; never the old claim
        assert [o for o in STOP_OUTCOMES if o in msg] == [outcome], msg
        assert ei.value.stop_outcome == outcome  # type: ignore[attr-defined]
        assert "reconnected and stopped" not in msg
        assert t.received("trigger") == [1]  # one move, never re-issued
        # (1) the stop arrived where the link allowed it; (2) confirmed where it says so
        if outcome == STOP_NOT_SENT:
            assert at_fault == []
        else:
            assert at_fault == [1], t.received("stop")
        if outcome == STOP_CONFIRMED:
            assert len(t.received("stop")) == 2  # and close wrote it once more
        # (4) resumable: a RobcalError, which the runner turns into RunStopped
        assert isinstance(ei.value, RobcalError)
        stopped = resumable(robot, ei.value)
        assert "resumable" in str(stopped) and outcome in str(stopped)
    finally:
        t.close()


@pytest.mark.parametrize("target", ["mock", "peer"])
def test_the_stop_really_stops_the_arm_on_both(target: str) -> None:
    """'stopped, confirmed' is the device's own word: busy read back 0, short of the target."""
    t = make(target)
    try:
        with open_robot("modbus", {"url": t.url, "profile": "robcal-mailbox", **FAST}) as robot:
            start = robot.read_pose().base_from_flange
            t.arm("exception")
            with pytest.raises(DeviceFailureError):
                robot.move_linear(offset(start, -60.0), speed_mm_s=20.0)
            assert not robot.status().moving
            here = robot.read_pose().base_from_flange.translation_mm
            assert np.linalg.norm(here - offset(start, -60.0).translation_mm) > 1.0
            robot.move_linear(offset(start, -60.0), speed_mm_s=20.0)  # the link works: re-issued
    finally:
        t.close()


def fast_heartbeat(tmp_path: Any) -> str:
    text, _ = profile_path("robcal-mailbox")
    f = tmp_path / "fast_hb.toml"
    f.write_text(text.replace("period_s = 0.5\ntimeout_s = 2.0", "period_s = 0.05\ntimeout_s = 0.3"))
    return str(f)


def wait_for(cond: Any, what: str) -> None:
    wait_until(cond, what, poll_s=0.005)


@pytest.mark.parametrize("target", ["mock", "peer"])
def test_first_move_after_connecting_on_a_watchdog_counting_from_its_start(target: str,
                                                                           tmp_path: Any) -> None:
    """The robot program's watchdog has long expired before robcal connects (it counts from the
    program's start, docs/modbus.md): the heartbeat written on connect and before the trigger
    keeps the first move alive; without those writes the same move stops with error 5."""
    profile = fast_heartbeat(tmp_path)
    t = MockTarget(profile) if target == "mock" else PeerTarget(hb_timeout_s=0.3)
    try:
        wait_for(lambda: t.hb_age_s() > 0.35, "the watchdog's age passes its timeout")
        with open_robot("modbus", {"url": t.url, "profile": profile, **FAST}) as robot:
            start = robot.read_pose().base_from_flange
            robot.move_linear(offset(start, -20.0), speed_mm_s=20.0)
            beats = t.received("heartbeat")
            assert len(beats) >= 2 and len(set(beats)) == len(beats)  # each one a change
            # the same with the writes before the trigger and the thread switched off
            robot._hb_stop.set()
            robot._hb_thread.join(1.0)  # type: ignore[union-attr]
            robot._beat = lambda: None  # type: ignore[method-assign]
            wait_for(lambda: t.hb_age_s() > 0.35, "the heartbeat stands still")
            with pytest.raises(RobotFaultError, match="heartbeat lost") as ei:
                robot.move_linear(start, speed_mm_s=20.0)
            assert STOP_CONFIRMED in str(ei.value)
    finally:
        t.close()


@pytest.mark.parametrize("target", ["mock", "peer"])
def test_close_writes_the_stop_and_reads_it_back(target: str) -> None:
    t = make(target)
    try:
        robot = open_robot("modbus", {"url": t.url, "profile": "robcal-mailbox", **FAST})
        with robot:
            robot.read_pose()
        assert t.received("stop") == [1]
        assert robot._client is None
    finally:
        t.close()
