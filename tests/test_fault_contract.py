"""Issue 21: one stop contract over every back-end (docs/robots.md, "Faults during a move").

For each back-end × fault class a move is interrupted, against robcal's mock and, where one
exists, against a peer written from the protocol's public document that shares no code with
robcal or its mocks (Modbus: tests/peers/modbus_mailbox_peer.py from docs/modbus.md; KUKA RSI:
tests/peers/rsi_peer.py from KUKA's RSI description, a process of its own; CiA 402:
tests/peers/cia402_peer.py from CiA 301/402; AgileX PiPER: tests/peers/piper_peer.py, whose
codec, units, joint limits and kinematics are AgileX's own piper_sdk; UR is driven by the real
ur_rtde client against the mock, tests/test_ur_driver.py). The test checks: (1) the stop / halt
was commanded where the link allowed it: the device's own log shows it arriving (the peer's
log, or the mock's), or the error says it could not be sent; (2) the error ends with exactly
one of the three outcomes of :mod:`robcal.drivers.stop_outcome`, the true one, also on
``exc.stop_outcome``; (3) it is a RobcalError, which the runner's guard turns into a resumable
``RunStopped``. Faults fire on the devices' events (a point of the motion, "when moving"),
never after a guessed delay.
"""

from __future__ import annotations

import itertools
import tempfile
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
from peers.cia402_peer import Cia402Peer
from rsi_peer_rig import PeerRig
from test_modbus_faults import FAST as MODBUS_FAST
from test_modbus_faults import make as modbus_target
from test_modbus_faults import offset as modbus_offset
from test_modbus_faults import resumable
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
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.can.cia402_arm import Cia402ArmMock, axes_from
from robcal.mocks.devices.can.piper_controller import PiperMock

Run = Callable[[str, str], tuple[Any, BaseException, bool | None]]


class Case:
    """One fault on one back-end against one device (``target``: "mock" or "peer"): ``run``
    returns (robot, the error, the evidence that the stop arrived: True / False as the device's
    own log shows it, None where nothing could arrive and the device cannot tell)."""

    def __init__(self, backend: str, fault: str, error: type[BaseException], outcome: str, run: Run,
                 target: str = "mock") -> None:
        self.backend, self.fault, self.error, self.outcome = backend, fault, error, outcome
        self.target, self._run = target, run

    def run(self) -> tuple[Any, BaseException, bool | None]:
        return self._run(self.fault, self.target)

    @property
    def id(self) -> str:
        return f"{self.backend}-{self.fault}-{self.target}"


def when(cond: Callable[[], Any], action: Callable[[], Any]) -> threading.Event:
    """Run ``action`` on a thread of its own as soon as ``cond()`` holds (a point of the motion);
    setting the returned event gives up."""
    cancel = threading.Event()

    def watch() -> None:
        while not cancel.is_set():
            if cond():
                action()
                return
            cancel.wait(0.002)
    threading.Thread(target=watch, daemon=True).start()
    return cancel


def bus_off_now(cell: Cell) -> None:
    """The mock's bus silent both ways from now on."""
    cell.faults.inject("robot", "bus_off", at_s=cell.clock.now(), duration_s=1e9)


# ---- Modbus (the peer: tests/peers/modbus_mailbox_peer.py, pyModbusTCP) --------------------------
def modbus(fault: str, target: str) -> tuple[Any, BaseException, bool | None]:
    t = modbus_target(target)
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


# ---- KUKA RSI (the peer: tests/peers/rsi_peer.py, its own process and log) ----------------------------
#: the contract's fault → (the mock's injection, the peer's --fault); a fault fires once the
#: correction has moved 2 mm
RSI_FAULTS = {"controller_stop": ("controller_stop", "rsi_stop"), "lost_link": ("drop", "freeze"),
              "die": (None, "die"), "malformed": ("malformed", "malformed"), "late": ("lose_reply", "lose")}
RSI_COUNT = {"lost_link": 10**6, "malformed": 4, "late": 4}  # malformed: at the driver's threshold
RSI_OPTS = {"malformed": {"max_malformed_frames": 4}, "late": {"max_late_cycles": 3}}


def rsi(fault: str, target: str) -> tuple[Any, BaseException, bool | None]:
    opts = rsi_options(**RSI_OPTS.get(fault, {}))
    mock_kind, peer_kind = RSI_FAULTS[fault]
    count = RSI_COUNT.get(fault, 1)
    if target == "peer":
        with tempfile.TemporaryDirectory() as folder:
            p = PeerRig(folder, opts=opts, fault=peer_kind, after_mm=2.0, count=count)
            try:
                start = p.robot.read_pose().base_from_flange
                with pytest.raises(RobcalError) as ei:
                    p.robot.move_linear(rsi_offset(start, dx=40.0), speed_mm_s=50.0)
                p.robot.close()
                # the fault fired where it was armed (or, for "late", late replies of a loaded
                # machine reached max_late_cycles first: the same contract)
                assert p.events("fault") or (fault == "late" and p.events("late")), p.events()[-5:]
                arrived = p.stop_arrived()
                if fault == "die":
                    assert not p.alive and p.events()[-1]["event"] == "fault"  # killed: nothing after
                if arrived:  # RSI_MOVECORR ended by the Stop, nothing sent after it
                    assert not any(e["event"] == "late" and e["ipoc"] > p.events("stop")[0]["ipoc"]
                                   for e in p.events("late"))
                return p.robot, ei.value, arrived
            finally:
                p.close()
    r = rsi_rig(opts=opts)
    try:
        robot, ctl = r.robot, r.ctl
        start = robot.read_pose().base_from_flange
        at = moved_mm(ctl, 0, 2.0)
        if mock_kind is None:
            threading.Thread(target=lambda: ctl.wait_for(at) and ctl.close(), daemon=True).start()
        else:
            ctl.inject_when(at, mock_kind, count=count)
        with pytest.raises(RobcalError) as ei:
            robot.move_linear(rsi_offset(start, dx=40.0), speed_mm_s=50.0)
        stop_seen = any(h.stop for h in ctl.history)  # <Stop>1</Stop> accepted by the controller
        if stop_seen:
            assert ctl.state == "finished", ctl.state
        return robot, ei.value, stop_seen
    finally:
        r.close()


# ---- UR RTDE ---------------------------------------------------------------------------------------
def ur(fault: str, _target: str) -> tuple[Any, BaseException, bool | None]:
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


# ---- CiA 402 (the peer: tests/peers/cia402_peer.py, raw python-can frames) ---------------------------
_channels = itertools.count()
CPR = 2**20
PEER_START = [round(v / 360.0 * CPR) for v in (0.0, -90.0, 90.0, 0.0, 30.0, 0.0)]


def cia402(fault: str, target: str) -> tuple[Any, BaseException, bool | None]:
    channel = f"contract{next(_channels)}-{time.monotonic_ns()}"
    bus = {"interface": "virtual", "channel": channel}
    options: dict[str, Any] = {**bus, "model": "kr16_2", "counts_per_rev": [float(CPR)] * 6,
                               "heartbeat_ms": 20}
    if target == "peer":
        peer = Cia402Peer(bus, counts=PEER_START, time_scale=2.0).start()
        wait_until(lambda: all(d.state == "switch on disabled" for d in peer.drives), "the drives up")
        drives: list[Any] = peer.drives
        stop_device = peer.stop
        moving = lambda: any(d.vel for d in peer.drives)  # noqa: E731
        halted_ = lambda d: bool(peer.events("halt", d.node))  # noqa: E731 (the peer's own log)
    else:
        cell = Cell.default(seed=0, robot="kr16_2")
        cell.clock.time_scale = 20.0
        options["sign"] = sign = [1, -1, 1, 1, -1, 1]
        mock = Cia402ArmMock(cell, axes_from({}, {"sign": sign}, 6, "t"), bus).start()
        drives, stop_device = mock.drives, mock.stop
        moving = lambda: any(d.profile is not None for d in mock.drives)  # noqa: E731
        halted_ = lambda d: bool(d.controlword & 0x100)  # noqa: E731
    robot = open_robot("cia402-can", options, envelope=SafetyEnvelope(max_joint_speed_rad_s=1.0))
    watch = threading.Event()
    try:
        robot.connect()
        q0 = robot.read_joints().joints_rad
        if fault == "drive_fault":
            if target == "peer":
                peer.arm_fault(4, 0x2310, at_fraction=0.3)
            else:
                cell.faults.inject("robot", "drive_fault", joint=4, code=0x2310, when="moving")
        elif fault == "heartbeat_lost":  # drive 2 goes silent
            if target == "peer":
                watch = when(moving, lambda: peer.silence(2))
            else:
                cell.faults.inject("robot", "heartbeat_lost", joint=2, when="moving")
        elif fault == "bus_off":  # from the first moving cycle (a fixed time raced the SDO set-up)
            watch = when(moving, peer.bus_off if target == "peer" else lambda: bus_off_now(cell))
        elif fault == "die":
            watch = when(moving, stop_device)
        speed, timeout_s = (0.02, 0.5) if fault == "move_timeout" else (0.5, 20.0)  # ~26 s at 20×
        with pytest.raises(RobcalError) as ei:
            robot.move_joints(q0 + np.radians([30.0, 0, 0, 30.0, 0, 30.0]), speed_rad_s=speed,
                              timeout_s=timeout_s)
        silent = {"drive_fault": 4, "heartbeat_lost": 2}.get(fault)  # the faulted drive's node
        reachable = [d for i, d in enumerate(drives) if i + 1 != silent]
        if fault in ("bus_off", "die"):
            halted: bool | None = None  # no frame reaches a drive: nothing can arrive
        else:
            halted = bool(wait_until(lambda: all(halted_(d) for d in reachable),
                                     "the halt on every reachable drive"))
        return robot, ei.value, halted
    finally:
        watch.set()
        robot.close()
        stop_device()


# ---- AgileX PiPER -----------------------------------------------------------------------------------
def piper(fault: str, _target: str) -> tuple[Any, BaseException, bool | None]:
    """A joint move of the PiPER mock (2× clock, ~2 s of wall time) with the fault: the arm refuses
    the target (J6 beyond its limit: arm status 0x04), the move's frames lost on the bus, the
    bus silent both ways from the first moving cycle (frozen), the controller gone (dies), the
    arm's own collision stop, a move timeout. The mock's ``control_log`` is the evidence: the
    emergency stop arriving (or not), and close's motor disable after it."""
    cell = Cell.default(seed=0, robot="piper")
    cell.clock.time_scale = 2.0
    channel = f"contract-piper{next(_channels)}-{time.monotonic_ns()}"
    mock = PiperMock(cell, {"interface": "virtual", "channel": channel}).start()
    robot = open_robot("piper-can", {"interface": "virtual", "channel": channel})
    watch = threading.Event()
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
        elif fault == "frozen":
            watch = when(lambda: mock._plan is not None, lambda: bus_off_now(cell))
        elif fault == "dies":
            watch = when(lambda: mock._plan is not None, mock.stop)
        n0 = len(mock.control_log)  # after connect's enable
        with pytest.raises(RobcalError) as ei:  # the move takes ~2 s of wall time
            robot.move_joints(q0 + step, speed_rad_s=0.2, timeout_s=0.3 if fault == "move_timeout" else 30.0)
        during = [name for name, _moving in mock.control_log[n0:]]
        robot.close()
        if fault not in ("frozen", "dies"):  # the safe close: the stop again, the motors disabled
            # close sends its two frames and returns; the mock logs them as its bus thread reads them
            wait_until(lambda: [name for name, _m in mock.control_log[n0:]][-2:] == ["estop", "disable"],
                       f"close's stop and motor disable at the mock (log as the wait began: "
                       f"{mock.control_log})")
        if fault in ("frozen", "dies"):  # the mock's bus silent / the mock gone: nothing can arrive
            assert "estop" not in during
            return robot, ei.value, None
        return robot, ei.value, "estop" in during
    finally:
        watch.set()
        robot.close()
        mock.stop()


# ---- AgileX PiPER against the peer (tests/peers/piper_peer.py, AgileX's piper_sdk codec) --------------
try:
    from peers.piper_peer import PiperPeer
    PIPER_SDK = ""
except ImportError as _exc:  # the test extra pins piper-sdk==0.6.2
    PIPER_SDK = f"piper_sdk is not importable ({_exc}): pip install 'robcal[test]' (piper-sdk==0.6.2)"


def piper_peer(fault: str) -> tuple[Any, BaseException, bool | None]:
    """The same joint move as :func:`piper` against the piper_sdk peer (2× clock, ~1.2 s of wall
    time); the faults on the peer's motion (``peer.moving``): the target beyond piper_sdk's J6
    limit (arm status 0x04), the move's four frames lost, the peer silent (frozen) or gone
    (dies), a collision on J3, the arm's own emergency stop, J2's driver error (arm status 0x09),
    J4's driver disabled by the arm, a move timeout. The peer's ``log`` is the evidence: the
    emergency stop arriving after the fault, and close's motor disable after it."""
    if PIPER_SDK:
        pytest.skip(PIPER_SDK)
    channel = f"contract-piper-peer{next(_channels)}-{time.monotonic_ns()}"
    peer = PiperPeer({"interface": "virtual", "channel": channel}, time_scale=2.0).start()
    robot = open_robot("piper-can", {"interface": "virtual", "channel": channel})
    watch = threading.Event()
    moving = lambda: peer.moving  # noqa: E731
    try:
        robot.connect()
        q0 = robot.read_joints().joints_rad
        step = np.radians([30.0, 20.0, -20.0, 30.0, 20.0, 30.0])
        if fault == "refused":
            step = np.radians([0.0, 0.0, 0.0, 0.0, 0.0, 200.0])
        elif fault == "frames_lost":
            peer.drop_next = 4  # 0x151 and the three target frames
        else:
            action = {"frozen": peer.silence, "dies": peer.die,
                      "collision": lambda: peer.joint_fault(3, "collision"), "estop": peer.press_estop,
                      "driver_error": lambda: peer.joint_fault(2, "driver_error"),
                      "disabled": lambda: peer.disable([4])}.get(fault)
            if action is not None:
                watch = when(moving, action)
        n0 = len(peer.log)
        with pytest.raises(RobcalError) as ei:
            robot.move_joints(q0 + step, speed_rad_s=0.2, timeout_s=0.3 if fault == "move_timeout" else 30.0)
        during = [e[0] for e in peer.log[n0:]]
        robot.close()
        if fault not in ("frozen", "dies"):
            # close sends its two frames and returns; the peer logs them as its bus thread reads them
            wait_until(lambda: [e[0] for e in peer.log[n0:] if e[0] in ("estop", "disable")][-2:]
                       == ["estop", "disable"],
                       f"close's stop and motor disable at the peer (log as the wait began: {peer.log})")
        after = [e[0] for e in peer.log[n0:]]
        peer.check()
        assert not peer.events("rejected") and not peer.events("fell"), peer.log
        if fault in ("frozen", "dies"):  # the peer hears nothing: no stop can arrive
            assert "estop" not in after, peer.log
            return robot, ei.value, None
        return robot, ei.value, "estop" in during
    finally:
        watch.set()
        robot.close()
        peer.stop()


MOCK_AND_PEER = ("mock", "peer")
CASES = [
    # the device answers with an error / reports its own fault; the link drops once, resets on
    # every request, freezes, the device process dies
    *(Case("modbus", f, e, o, modbus, t) for f, e, o in (
        ("exception", DeviceFailureError, STOP_CONFIRMED),
        ("drop", MoveInterruptedError, STOP_CONFIRMED),
        ("reset", MoveInterruptedError, STOP_SENT),
        ("freeze", MoveInterruptedError, STOP_SENT),
        ("die", MoveInterruptedError, STOP_NOT_SENT),
        ("fault", RobotFaultError, STOP_CONFIRMED)) for t in MOCK_AND_PEER),
    # RSI: no request/reply, a reply is the only way to send: Stop needs the controller's frames
    *(Case("kuka-rsi", f, e, o, rsi, t) for f, e, o in (
        ("controller_stop", RobotFaultError, STOP_NOT_SENT),
        ("lost_link", RobotFaultError, STOP_NOT_SENT),
        ("die", RobotFaultError, STOP_NOT_SENT),
        ("malformed", ProtocolError, STOP_CONFIRMED),
        ("late", RobotFaultError, STOP_CONFIRMED)) for t in MOCK_AND_PEER),
    # UR: the real ur_rtde client against the mock is the independent side (no peer of our own)
    *(Case("ur-rtde", f, e, STOP_CONFIRMED, ur) for f, e in (
        ("protective_stop", ProtectiveStopError), ("program_stop", ProgramStoppedError),
        ("stall", ConnectionLostError), ("disconnect", ConnectionLostError))),
    *(Case("cia402-can", f, e, o, cia402, t) for f, e, o in (
        ("drive_fault", DriveFaultError, STOP_CONFIRMED),
        ("heartbeat_lost", HeartbeatLostError, STOP_SENT),
        ("bus_off", HeartbeatLostError, STOP_SENT),
        ("die", HeartbeatLostError, STOP_SENT),
        ("move_timeout", DeviceTimeoutError, STOP_CONFIRMED)) for t in MOCK_AND_PEER),
    # PiPER: CAN has no connection to reset; the controller answers no request (feedback only)
    *(Case("piper-can", f, e, o, piper) for f, e, o in (
        ("refused", PiperFaultError, STOP_CONFIRMED),
        ("frames_lost", DeviceTimeoutError, STOP_CONFIRMED),
        ("frozen", ConnectionLostError, STOP_SENT),
        ("dies", ConnectionLostError, STOP_SENT),
        ("collision", PiperFaultError, STOP_CONFIRMED),
        ("move_timeout", DeviceTimeoutError, STOP_CONFIRMED))),
    # PiPER against the peer: its own faults besides (the arm's e-stop, a driver error, a disable)
    *(Case("piper-can", f, e, o, lambda fault, _t: piper_peer(fault), "peer") for f, e, o in (
        ("refused", PiperFaultError, STOP_CONFIRMED),
        ("frames_lost", DeviceTimeoutError, STOP_CONFIRMED),
        ("frozen", ConnectionLostError, STOP_SENT),
        ("dies", ConnectionLostError, STOP_SENT),
        ("collision", PiperFaultError, STOP_CONFIRMED),
        ("estop", PiperFaultError, STOP_CONFIRMED),
        ("driver_error", PiperFaultError, STOP_CONFIRMED),
        ("disabled", PiperFaultError, STOP_CONFIRMED),
        ("move_timeout", DeviceTimeoutError, STOP_CONFIRMED))),
]


@pytest.mark.parametrize("case", CASES, ids=[c.id for c in CASES])
def test_a_fault_during_a_move_stops_and_tells_the_truth(case: Case) -> None:
    robot, exc, arrived = case.run()
    assert isinstance(exc, case.error), f"{type(exc).__name__}: {exc}"
    msg = str(exc)
    # (2) exactly one of the three, the true one, at the end, and on the attribute
    assert [o for o in STOP_OUTCOMES if o in msg] == [case.outcome], msg
    assert msg.endswith(case.outcome), msg
    assert exc.stop_outcome == case.outcome  # type: ignore[attr-defined]
    # (1) commanded where the link allowed it: what the device's own log shows agrees with the
    # claim (None: no device could hear it, the bus silent or the device gone)
    if arrived is not None:
        if case.outcome == STOP_NOT_SENT:
            assert not arrived, f"{case.backend}: the stop arrived, yet the error says it could not be sent"
        else:  # sent (confirmed or not) where the device could hear it: its log shows it arriving
            assert arrived, f"{case.backend}: {case.outcome!r}, yet the device never saw the stop"
    # (3) resumable: the runner's guard makes a RunStopped of it that keeps the outcome
    stopped = resumable(robot, exc)
    assert "resumable" in str(stopped) and case.outcome in str(stopped)
