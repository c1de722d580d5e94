"""The piper-can driver against the PiPER peer written from AgileX's piper_sdk (tests/peers/
piper_peer.py): robcal's frames are what piper_sdk's own encoder makes of the same values, moves
land on piper_sdk's joint state and forward kinematics, and what the peer found (issue 21): the
reset (0x150 0x02, piper_sdk's ResetPiper: the arm loses power) is only sent to a stopped arm,
the drivers' enable bits are read back at connect, a driver disabled mid-move is named."""

from __future__ import annotations

import itertools
import math
import threading
import time

import can
import numpy as np
import pytest
from waiting import wait_until

try:
    from peers.piper_peer import PiperPeer
    from piper_sdk.piper_msgs.msg_v2 import (
        ArmMsgJointCtrl,
        ArmMsgMotionCtrl_1,
        ArmMsgMotionCtrlCartesian,
        ArmMsgMotorEnableDisableConfig,
        ArmMsgType,
        PiperMessage,
    )
    from piper_sdk.protocol.protocol_v2 import C_PiperParserV2
except ImportError as exc:
    pytest.skip(f"piper_sdk is not importable ({exc}): the test extra pins piper-sdk==0.6.2",
                allow_module_level=True)

from robcal.drivers.piper_can.driver import (
    ESTOP,
    MOTORS_OFF,
    MOTORS_ON,
    RESUME,
    PiperFaultError,
    encode_joints,
    encode_pose,
)
from robcal.drivers.registry import open_robot
from robcal.drivers.stop_outcome import STOP_SENT
from robcal.errors import ConfigError
from robcal.geometry import Pose

_channels = itertools.count()
AWAY = [10_000, 40_000, -50_000, 20_000, 15_000, 30_000]  # 0.001°: a rotation about several axes


@pytest.fixture
def rig():
    made: list = []

    def make(robot_options: dict | None = None, **peer_kw):
        channel = f"piper-peer{next(_channels)}-{time.monotonic_ns()}"
        peer = PiperPeer({"interface": "virtual", "channel": channel}, time_scale=4.0, **peer_kw).start()
        made.append(peer)
        robot = open_robot("piper-can", {"interface": "virtual", "channel": channel, **(robot_options or {})})
        made.append(robot)
        return peer, robot
    try:
        yield make
    finally:
        for x in reversed(made):
            (x.close if hasattr(x, "close") else x.stop)()
        for x in made:
            if isinstance(x, PiperPeer):
                x.check()  # every feedback frame read back by piper_sdk's DecodeMessage


def sdk_frame(mtype, field: str, obj) -> bytes:
    """What piper_sdk's EncodeMessage puts on the bus for ``obj``."""
    msg = PiperMessage()
    msg.type_ = mtype
    setattr(msg, field, obj)
    out = can.Message()
    C_PiperParserV2().EncodeMessage(msg, out)
    return bytes(out.data)


def test_robcal_frames_are_piper_sdks_bytes() -> None:
    """Golden: robcal's control frames equal piper_sdk's EncodeMessage of the same values
    (EmergencyStop 0x01 / ResetPiper 0x02, EnableArm(7) / DisableArm(7), EndPoseCtrl, JointCtrl)."""
    T = ArmMsgType
    assert ESTOP == sdk_frame(T.PiperMsgMotionCtrl_1, "arm_motion_ctrl_1", ArmMsgMotionCtrl_1(0x01, 0, 0))
    assert RESUME == sdk_frame(T.PiperMsgMotionCtrl_1, "arm_motion_ctrl_1", ArmMsgMotionCtrl_1(0x02, 0, 0))
    assert MOTORS_ON == sdk_frame(T.PiperMsgMotorEnableDisableConfig, "arm_motor_enable",
                                  ArmMsgMotorEnableDisableConfig(7, 0x02))
    assert MOTORS_OFF == sdk_frame(T.PiperMsgMotorEnableDisableConfig, "arm_motor_enable",
                                   ArmMsgMotorEnableDisableConfig(7, 0x01))
    rot = np.array([[math.cos(0.3), -math.sin(0.3), 0], [math.sin(0.3), math.cos(0.3), 0], [0, 0, 1]])
    frames = encode_pose(Pose(rot, np.array([56.128, -12.5, 213.266])), "extrinsic_xyz")
    rz = round(math.degrees(0.3) * 1000)
    sdk = [sdk_frame(getattr(T, f"PiperMsgMotionCtrlCartesian_{k + 1}"), "arm_motion_ctrl_cartesian",
                     ArmMsgMotionCtrlCartesian(**kw)) for k, kw in enumerate(
                         ({"X_axis": 56128, "Y_axis": -12500}, {"Z_axis": 213266, "RX_axis": 0},
                          {"RY_axis": 0, "RZ_axis": rz}))]
    assert frames == sdk
    q = [-10_000, 85_500, -120_250, 1, -69_999, 119_000]
    sdk = [sdk_frame(getattr(T, f"PiperMsgJointCtrl_{p}"), "arm_joint_ctrl", ArmMsgJointCtrl(
        **{f"joint_{2 * k + 1}": q[2 * k], f"joint_{2 * k + 2}": q[2 * k + 1]}))
        for k, p in enumerate(("12", "34", "56"))]
    assert encode_joints(np.radians(np.array(q) / 1000.0)) == sdk


def test_the_peer_refuses_a_frame_piper_sdk_would_not_send(rig) -> None:
    """The peer's check can fail: 0x151 with move mode 0x09, 0x150 with a stray byte."""
    peer, _robot = rig()
    with can.Bus(interface="virtual", channel=peer.bus_kwargs["channel"]) as bus:
        for cid, data in ((0x151, [1, 9, 50, 0, 0, 0, 0, 0]), (0x150, [1, 0, 0, 7, 0, 0, 0, 0])):
            bus.send(can.Message(arbitration_id=cid, data=bytes(data), is_extended_id=False))
        wait_until(lambda: len(peer.events("rejected")) == 2, "both frames rejected")
    assert [e[1] for e in peer.events("rejected")] == [0x151, 0x150]
    assert not peer.events("estop")


def test_moves_land_on_piper_sdks_arm(rig) -> None:
    """Every frame robcal sends passes piper_sdk's encoder check; the joint move lands on the
    peer's joint state, the linear move on piper_sdk's FK; the Euler check agrees with it."""
    peer, robot = rig(joints_mdeg=AWAY)
    robot.connect()
    q = robot.read_joints().joints_rad
    np.testing.assert_allclose(np.degrees(q) * 1000.0, AWAY, atol=0.5)
    robot.move_joints(q + np.radians([5, 4, -3, 6, -4, 8]), speed_rad_s=0.5)
    np.testing.assert_allclose(peer.q, np.add(AWAY, [5000, 4000, -3000, 6000, -4000, 8000]), atol=1.0)
    p = robot.read_pose().base_from_flange
    target = Pose(p.rotation, p.translation_mm + np.array([12.0, -6.0, 4.0]))
    robot.move_linear(target, speed_mm_s=40.0)
    np.testing.assert_allclose(peer.pose()[:3], target.translation_mm, atol=0.002)
    assert not peer.events("rejected"), peer.events("rejected")
    assert [e[1] for e in peer.events("target")] == ["joints", "pose"]


def test_a_wrong_euler_convention_is_caught_against_piper_sdks_fk(rig) -> None:
    _peer, robot = rig({"euler": "intrinsic_xyz"}, joints_mdeg=AWAY)
    with pytest.raises(ConfigError, match="with euler = 'extrinsic_xyz' it agrees"):
        robot.connect()


def test_connect_never_resets_an_arm_that_may_hold_a_pose(rig) -> None:
    """piper_sdk's ResetPiper (0x150 0x02): "the robot will immediately lose power and fall
    down". An arm left enabled (a previous session closed normally) gets only the enable; the
    driver used to reset on every connect, which the peer logged as the arm falling."""
    peer, robot = rig(joints_mdeg=AWAY, enabled=True)
    robot.connect()
    robot.close()
    assert not peer.events("reset") and not peer.events("fell"), peer.log
    assert [e[0] for e in peer.log if e[0] in ("reset", "enable")] == ["enable"]


def test_connect_resets_a_stopped_arm_then_enables_it(rig) -> None:
    peer, robot = rig(enabled=True)
    peer.press_estop()
    robot.connect()
    assert [e[0] for e in peer.log if e[0] in ("reset", "enable")][:2] == ["reset", "enable"]
    assert not peer.events("fell") and not robot.status().error and all(peer.enabled)


def test_a_driver_that_does_not_enable_is_named_at_connect(rig) -> None:
    """piper_sdk's EnablePiper reads the enable bits back (0x261-0x266); so does connect."""
    peer, robot = rig()
    peer.refuse_enable = {4}
    with pytest.raises(PiperFaultError, match=r"joint\(s\) 4 did not report enabled"):
        robot.connect()
    assert len(peer.events("enable")) > 1  # sent again while waiting, as EnablePiper does


def test_a_driver_disabled_mid_move_is_named_and_the_arm_stopped(rig) -> None:
    peer, robot = rig()
    robot.connect()
    q = robot.read_joints().joints_rad
    watch = [False]

    def disable_when_moving() -> bool:
        if peer.moving and not watch[0]:
            watch[0] = True
            peer.disable([4])
        return watch[0]
    t = threading.Thread(target=wait_until, args=(disable_when_moving, "the move"), daemon=True)
    t.start()
    with pytest.raises(PiperFaultError, match=r"joint 4: disabled; stopped, confirmed$"):
        robot.move_joints(q + np.radians([20, 10, -10, 20, 10, 20]), speed_rad_s=0.3)
    wait_until(lambda: not t.is_alive(), "the watcher's end")
    assert peer.events("estop")


def test_the_peer_shares_no_code_with_robcal() -> None:
    """Its imports: piper_sdk, python-can, numpy, scipy, the standard library; nothing of robcal."""
    import ast
    import pathlib

    import peers.piper_peer as module

    tree = ast.parse(pathlib.Path(module.__file__).read_text(encoding="utf-8"))
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    allowed = {"__future__", "math", "threading", "time", "typing", "can", "numpy", "piper_sdk", "scipy"}
    assert names <= allowed, names
    assert "piper_sdk" in names


def test_an_arm_that_sinks_after_the_stop_is_not_called_stopped(rig) -> None:
    """piper_sdk's demo says the emergency-stopped arm may "descend slowly": the peer's J2 sinks
    at 2°/s after it; the driver's read-back sees the joints move and says the stop was sent,
    not that it held."""
    peer, robot = rig(estop_sink_deg_s=2.0)
    robot.connect()
    q = robot.read_joints().joints_rad
    watch = threading.Thread(target=wait_until, args=(lambda: peer.moving and (peer.joint_fault(3) or True),
                                                      "the move"), daemon=True)
    watch.start()
    with pytest.raises(PiperFaultError, match="collision") as ei:
        robot.move_joints(q + np.radians([20, 10, -10, 20, 10, 20]), speed_rad_s=0.3)
    wait_until(lambda: not watch.is_alive(), "the watcher's end")
    assert str(ei.value).endswith(STOP_SENT) and ei.value.stop_outcome == STOP_SENT
    assert peer.events("estop")  # it arrived; the arm just did not hold


def test_a_refused_target_names_the_joint_from_piper_sdks_error_bits(rig) -> None:
    """0x2A1's error code, bit 8 + j: joint j + 1 beyond its angle limit (piper_sdk's ErrStatus)."""
    peer, robot = rig()
    robot.connect()
    q = robot.read_joints().joints_rad
    limit = r"target angle beyond a limit \(joint 6 beyond its angle limit\)"
    with pytest.raises(PiperFaultError, match=limit):
        robot.move_joints(q + np.radians([0, 0, 0, 0, 0, 200.0]), speed_rad_s=0.3)
    assert peer.err_code == 1 << 13 and peer.events("estop")
