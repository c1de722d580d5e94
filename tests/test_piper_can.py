"""The piper-can driver against the PiPER controller mock on python-can's virtual bus: frames
byte for byte as piper_sdk packs them, moves, the Euler convention check, faults."""

from __future__ import annotations

import itertools
import math
import struct
import time

import can
import numpy as np
import pytest
from waiting import wait_until

from robcal.drivers.piper_can.driver import PiperFaultError, decode_pose, encode_joints, encode_pose
from robcal.drivers.registry import open_robot
from robcal.errors import ConfigError, ConnectionLostError
from robcal.geometry import Pose
from robcal.kinematics import nominal
from robcal.mocks.can.piper_controller import PiperMock
from robcal.mocks.cell import Cell

_channels = itertools.count()


@pytest.fixture
def rig():
    cell = Cell.default(seed=0, robot="piper")
    cell.clock.time_scale = 10.0
    made: list = []

    def make(euler_mock: str = "extrinsic_xyz", **opts):
        channel = f"piper{next(_channels)}-{time.monotonic_ns()}"
        mock = PiperMock(cell, {"interface": "virtual", "channel": channel}, euler=euler_mock).start()
        made.append(mock)
        r = open_robot("piper-can", {"interface": "virtual", "channel": channel, **opts})
        made.append(r)
        return mock, r
    try:
        yield cell, make
    finally:
        for x in reversed(made):
            (x.close if hasattr(x, "close") else x.stop)()


def test_target_frames_byte_for_byte() -> None:
    """piper_sdk's EndPoseCtrl packs X, Y / Z, RX / RY, RZ as big-endian int32 in 0.001 mm and
    0.001°: X = 56.128 mm is 00 00 DB 40; RY = 85° is 00 01 4C 08; J2 = -10° is FF FF D8 F0."""
    r = np.eye(3)
    ry85 = np.array([[math.cos(math.radians(85)), 0, math.sin(math.radians(85))], [0, 1, 0],
                     [-math.sin(math.radians(85)), 0, math.cos(math.radians(85))]])
    frames = encode_pose(Pose(ry85, np.array([56.128, 0.0, 213.266])), "extrinsic_xyz")
    assert frames[0] == bytes.fromhex("0000DB4000000000")
    assert frames[1] == bytes.fromhex("0003411200000000")   # Z 213.266 mm = 0x34112, RX 0
    assert frames[2] == bytes.fromhex("00014C0800000000")   # RY 85°, RZ 0
    assert encode_joints(np.radians([0.0, -10.0, 0, 0, 0, 0]))[0] == bytes.fromhex("00000000FFFFD8F0")
    back = decode_pose(frames, "extrinsic_xyz")
    np.testing.assert_allclose(back.rotation, ry85, atol=1e-6)
    same = decode_pose(encode_pose(Pose(r, np.zeros(3)), "intrinsic_xyz"), "intrinsic_xyz")
    assert same.rotation[0, 0] == 1


def test_model_matches_piper_sdk_zero_pose() -> None:
    """piper_sdk's FK at zero joints (2° offset table): (56.128, 0, 213.266) mm, rpy (0, 85°, 0)."""
    p = nominal("piper").fk(np.zeros(6))
    np.testing.assert_allclose(p.translation_mm, [56.128, 0.0, 213.266], atol=1e-3)
    assert math.degrees(math.acos(p.rotation[2, 2])) == pytest.approx(85.0, abs=1e-6)


def test_moves_reach_their_targets(rig) -> None:
    cell, make = rig
    _, r = make()
    r.connect()
    p = r.read_pose().base_from_flange
    np.testing.assert_allclose(p.translation_mm, cell.robot.flange_nominal().translation_mm, atol=1e-3)
    target = Pose(p.rotation, p.translation_mm + np.array([15.0, -8.0, 6.0]))
    r.move_linear(target, speed_mm_s=60.0)
    np.testing.assert_allclose(cell.robot.flange_nominal().translation_mm, target.translation_mm, atol=0.005)
    q = r.read_joints().joints_rad
    r.move_joints(q + np.radians([5, 3, -3, 4, -4, 6]), speed_rad_s=0.5)
    np.testing.assert_allclose(cell.robot.joints_rad, q + np.radians([5, 3, -3, 4, -4, 6]), atol=1e-4)
    s = r.wait_settled(dwell_s=0.02, n_avg=2)
    assert s.n_samples >= 2


def test_wrong_euler_convention_is_refused_at_connect_and_names_the_right_one(rig) -> None:
    cell, make = rig
    _, r = make(euler_mock="intrinsic_xyz")
    # at home the flange is turned about one axis only: both conventions read the same angles
    r.connect()
    q = r.read_joints().joints_rad
    with pytest.raises(ConfigError, match=r"differs by .* with euler = 'intrinsic_xyz' it agrees"):
        r.move_joints(q + np.radians([10, 5, -5, 30, -10, 40]), speed_rad_s=0.5)
    r.close()
    _, r1 = make(euler_mock="intrinsic_xyz")     # now away from home: refused at connect
    with pytest.raises(ConfigError, match=r"set \[robot.options\].euler"):
        r1.connect()
    _, r2 = make(euler_mock="intrinsic_xyz", euler="intrinsic_xyz")
    r2.connect()
    np.testing.assert_allclose(r2.read_pose().base_from_flange.rotation, cell.robot.flange_nominal().rotation,
                               atol=1e-4)


def test_arm_fault_and_emergency_stop_are_typed(rig) -> None:
    cell, make = rig
    _, r = make()
    r.connect()
    q = r.read_joints().joints_rad
    cell.faults.inject("robot", "piper_fault", status=0x07)
    with pytest.raises(PiperFaultError, match="collision"):
        r.move_joints(q + np.radians([20.0] * 6), speed_rad_s=0.3)
    assert r.status().error
    r.close()
    _, r2 = make()
    r2.connect()          # a new session resumes (0x150 0x02)
    assert not r2.status().error
    r2.stop()             # the emergency stop frame
    wait_until(lambda: r2.status().emergency_stop, "the emergency stop reported")
    assert r2.status().error


def test_feedback_with_a_lost_frame_is_never_mixed(rig) -> None:
    """A triple with a frame missing is dropped, the next complete one is used."""
    cell, make = rig
    mock, r = make()
    r.connect()
    channel = mock.bus_kwargs["channel"]
    with can.Bus(interface="virtual", channel=channel) as bus:
        # a stranger's lone 0x2A2 (a torn triple) must not be combined with the next cycle's rest
        bus.send(can.Message(arbitration_id=0x2A2, data=struct.pack(">ii", 999_999, 999_999),
                             is_extended_id=False))
        for _ in range(20):
            p = r.read_pose().base_from_flange
            assert abs(p.translation_mm[0] - cell.robot.flange_nominal().translation_mm[0]) < 0.01


def test_silence_is_a_lost_connection(rig) -> None:
    cell, make = rig
    _, r = make()
    r.connect()
    cell.faults.inject("robot", "bus_off", at_s=cell.clock.now(), duration_s=1e9)  # till the end
    with pytest.raises(ConnectionLostError, match="no complete pose feedback"):
        wait_until(lambda: r.read_pose() is None, "the silence noticed")  # read_pose raises it


def test_mock_registry_serves_a_piper_on_a_host_local_bus() -> None:
    """`robcal mock serve` for a piper-can config: the factory puts the controller on a
    udp_multicast bus in the interface-local group and points the driver at it."""
    from robcal.mocks import serve

    with serve.start_all({"seed": 3, "robot": {"model": "piper"}}, tracker_driver="geocom",
                         robot_driver="piper-can", robot_options={"euler": "extrinsic_xyz"},
                         loopback=True) as ms:
        over = ms.driver_options["robot"]
        assert over["interface"] == "udp_multicast" and over["channel"].startswith("ff01:")
        r = open_robot("piper-can", dict(over))
        with r:
            np.testing.assert_allclose(r.read_joints().joints_rad, ms.cell.robot.joints_rad, atol=2e-5)


def test_robot_move_against_a_colliding_arm_exits_3_and_says_the_stop_held(rig, capsys) -> None:
    """A device fault in `robcal robot move` exits 3 (README's table), and the one-line error ends
    with the stop's outcome: the emergency stop read back from the feedback (issue 21)."""
    from robcal.cli import main

    cell, make = rig
    mock, _unused = make()  # the mock on a fresh channel; its driver is not connected
    cell.faults.inject("robot", "piper_fault", status=0x07)  # on the first moving cycle
    x, y, z, a, b, c = cell.robot.flange_nominal().to_kuka()
    rc = main(["robot", "move", "--driver", "piper-can", "--option", "interface=virtual",
               "--option", f"channel={mock.bus_kwargs['channel']}", "--pose", f"{x + 10},{y},{z},{a},{b},{c}",
               "--speed", "30"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "collision" in err and err.rstrip().endswith("stopped, confirmed") and "Traceback" not in err
    assert [name for name, _ in mock.control_log][-2:] == ["estop", "disable"], mock.control_log
