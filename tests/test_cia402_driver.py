"""The cia402-can driver, unchanged, against the six-drive mock on python-can's virtual bus:
the connect sequence, moves, typed faults that halt every joint, dropped frames, limits."""

from __future__ import annotations

import itertools
import math
import os
import time

import numpy as np
import pytest
from waiting import wait_until

from robcal.drivers.cia402_can.driver import Cia402Robot, DriveFaultError, HeartbeatLostError
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import ConfigError, SafetyError
from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.can.cia402_arm import Cia402ArmMock, axes_from

_channels = itertools.count()
CPR = [2.0**20] * 6


def options(channel: str, **extra) -> dict:
    return {"interface": "virtual", "channel": channel, "model": "kr16_2", "counts_per_rev": CPR,
            "heartbeat_ms": 20, **extra}


@pytest.fixture
def rig():
    cell = Cell.default(seed=0, robot="kr16_2")
    cell.clock.time_scale = 20.0
    channel = f"drv{next(_channels)}-{time.monotonic_ns()}"
    mock = Cia402ArmMock(cell, axes_from({}, {"sign": [1, -1, 1, 1, -1, 1]}, 6, "t"),
                         {"interface": "virtual", "channel": channel}).start()
    robots: list[Cia402Robot] = []

    def make(**extra) -> Cia402Robot:
        r = open_robot("cia402-can", options(channel, sign=[1, -1, 1, 1, -1, 1], **extra),
                       envelope=SafetyEnvelope(max_joint_speed_rad_s=1.0))
        robots.append(r)
        return r
    try:
        yield cell, mock, make
    finally:
        for r in robots:
            r.close()
        mock.stop()


def test_pose_and_joints_come_from_one_sync(rig) -> None:
    """``robcal robot read`` took the pose and the joints of a CAN arm from two SYNCs (issue 22
    item 17): a moving arm gave a pose that was not the FK of the joints printed beside it."""
    _, _, make = rig
    r = make()
    r.connect()
    before = r.link_stats()["syncs"]
    pose, joints = r.read_pose_and_joints()
    assert r.link_stats()["syncs"] == before + 1
    assert pose.t_monotonic_s == joints.t_monotonic_s
    np.testing.assert_array_equal(pose.base_from_flange.matrix, r.kin.fk(joints.joints_rad).matrix)


def test_robot_read_takes_pose_and_joints_from_one_reading(monkeypatch, capsys) -> None:
    import json

    import robcal.drivers.registry as registry
    from robcal.cli import main
    from robcal.drivers.robot import JointSample, PoseSample
    from robcal.geometry import Pose

    class OneSync:
        """A robot whose separate reads would come from different SYNCs."""
        capabilities = open_robot("cia402-can", options("unused")).capabilities

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            return None

        def read_pose(self):
            raise AssertionError("a second SYNC for the pose")

        def read_joints(self):
            raise AssertionError("a second SYNC for the joints")

        def read_pose_and_joints(self):
            return (PoseSample(Pose.identity(), t_monotonic_s=1.0),
                    JointSample(np.radians([1.0, 2, 3, 4, 5, 6]), t_monotonic_s=1.0))

        def status(self):
            from robcal.drivers.robot import RobotStatus
            return RobotStatus(enabled=True, moving=False)

    monkeypatch.setattr(registry, "open_robot", lambda *a, **k: OneSync())
    assert main(["robot", "read", "--driver", "cia402-can", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["joints_deg"] == [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]


def test_connect_walks_the_state_machine_and_reads_the_cell_joints(rig) -> None:
    cell, mock, make = rig
    mock.drives[2].fault(0x2310)        # a drive still in Fault from before: reset on connect
    r = make()
    ident = r.connect()
    assert ident["node_ids"] == "1,2,3,4,5,6"
    assert all(d.state == "operation_enabled" and d.mode == 1 for d in mock.drives)
    assert [d.raw(0x1017) for d in mock.drives] == [20] * 6
    js = r.read_joints().joints_rad
    np.testing.assert_allclose(js, cell.robot.joints_rad, atol=1e-5)
    assert r.capabilities.pose_from_fk == "kr16_2" and r.capabilities.joint_space_paths
    np.testing.assert_allclose(r.read_pose().base_from_flange.translation_mm,
                               cell.robot.flange_nominal().translation_mm, atol=0.02)


def test_joint_and_cartesian_moves_arrive_together(rig) -> None:
    cell, _, make = rig
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    q1 = q0 + np.radians([10.0, -5.0, 4.0, 20.0, 15.0, -30.0])
    r.move_joints(q1, speed_rad_s=0.8)
    np.testing.assert_allclose(cell.robot.joints_rad, q1, atol=2e-5)
    np.testing.assert_allclose(r.read_joints().joints_rad, q1, atol=2e-5)
    start = r.read_pose().base_from_flange
    target = Pose(start.rotation, start.translation_mm + np.array([40.0, -25.0, 30.0]))
    r.move_linear(target, speed_mm_s=200.0)
    got = cell.robot.flange_nominal()
    np.testing.assert_allclose(got.translation_mm, target.translation_mm, atol=0.02)
    s = r.wait_settled(dwell_s=0.02, n_avg=2)
    np.testing.assert_allclose(s.base_from_flange.translation_mm, target.translation_mm, atol=0.02)
    assert r.link_stats()["moves"] == 2


def test_a_drive_fault_mid_move_halts_every_joint(rig) -> None:
    cell, mock, make = rig
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    cell.faults.inject("robot", "drive_fault", joint=4, code=0x2310, when="moving")
    with pytest.raises(DriveFaultError) as ei:
        r.move_joints(q0 + np.radians([30.0] * 6), speed_rad_s=0.5)
    assert ei.value.joint == 4 and ei.value.node_id == 4 and ei.value.code == 0x2310
    assert "over-current" in str(ei.value) and "every joint halted" in str(ei.value)
    # the driver halts the others (controlword bit 8) as it reports the fault: wait for the frames
    wait_until(lambda: all(d.controlword & 0x100 for i, d in enumerate(mock.drives) if i != 3)
               and not any(d.moving for d in mock.drives), "every drive halted and at rest")
    assert r.status().error
    with pytest.raises(DriveFaultError):    # stored: every later call says it again
        r.read_joints()
    r.close()
    r2 = make()
    r2.connect()                           # a new session resets the fault and carries on
    assert mock.drives[3].state == "operation_enabled"
    r2.move_joints(q0, speed_rad_s=0.8)
    np.testing.assert_allclose(cell.robot.joints_rad, q0, atol=2e-5)


def test_a_lost_heartbeat_is_a_typed_fault_that_halts_the_others(rig) -> None:
    cell, mock, make = rig
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    cell.faults.inject("robot", "heartbeat_lost", joint=2, when="moving")
    with pytest.raises(HeartbeatLostError) as ei:
        r.move_joints(q0 + np.radians([40.0, 0, 0, 40.0, 0, 40.0]), speed_rad_s=0.3, timeout_s=20.0)
    # whichever notices first: the heartbeat watchdog or the SYNC the drive no longer answers
    assert ei.value.node_id == 2
    assert "no heartbeat" in str(ei.value) or "no TPDO after SYNC" in str(ei.value)
    # halted by the driver (controlword bit 8), not merely at the end of the move
    wait_until(lambda: all(d.controlword & 0x100 for i, d in enumerate(mock.drives) if i != 1)
               and not any(d.moving for d in mock.drives), "every other drive halted and at rest")


def test_bus_off_is_a_lost_heartbeat_of_every_drive(rig) -> None:
    cell, mock, make = rig
    r = make()
    r.connect()
    # bus-off until the test ends (not a window the driver must notice in before it closes)
    cell.faults.inject("robot", "bus_off", at_s=cell.clock.now(), duration_s=1e9)
    with pytest.raises(HeartbeatLostError, match=r"no heartbeat from drive|no TPDO after SYNC"):
        wait_until(lambda: r.read_joints() is None, "a lost heartbeat")  # read_joints raises it
    assert mock.dropped_frames > 0


def test_dropped_frames_are_ridden_out(rig) -> None:
    cell, mock, make = rig
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    cell.faults.inject("robot", "can_drop", at_s=0.0, duration_s=1e6, rate=0.05)
    for k in range(3):
        q = q0 + np.radians([5.0 * (k + 1)] * 6)
        r.move_joints(q, speed_rad_s=1.0)
        np.testing.assert_allclose(cell.robot.joints_rad, q, atol=2e-5)
    assert mock.dropped_frames > 0


def test_limits_are_refused_before_anything_is_sent(rig) -> None:
    _, mock, make = rig
    r = make(joint_limits_deg=[[-170, 170], [-185, 35], [-120, 156], [-185, 185], [-60, 60], [-350, 350]])
    r.connect()
    q0 = r.read_joints().joints_rad
    moves = r.link_stats()["moves"]
    with pytest.raises(SafetyError, match=r"joint A5 .* outside its limits \[-60.0°, 60.0°\]"):
        r.move_joints(q0 + np.radians([0, 0, 0, 0, 70.0, 0]), speed_rad_s=0.5)
    assert r.link_stats()["moves"] == moves
    # the limits went to the drive as its software position limits (counts; A5's sign is -1)
    sixty = round(math.radians(60.0) * 2**20 / (2 * math.pi))
    assert (mock.drives[4].raw(0x607D, 1), mock.drives[4].raw(0x607D, 2)) == (-sixty, sixty)


@pytest.mark.parametrize("extra, message", [
    ({"bogus": 1}, r"\.bogus: unknown option"),
    ({"counts_per_rev": [1.0] * 5}, "counts_per_rev"),
    ({"sign": [1, 1, 1, 1, 1, 2]}, "'sign' must hold 1 or -1"),
    ({"node_ids": [1, 1, 2, 3, 4, 5]}, "node_ids"),
    ({"model": "nope"}, "unknown robot model 'nope'"),
    ({"eds": "/nonexistent/drive.eds"}, "option 'eds': no such file '/nonexistent/drive.eds'"),
])
def test_bad_options_are_one_line_errors(extra: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message) as ei:
        open_robot("cia402-can", {**options("unused"), **extra}, where="[robot.options]")
    msg = str(ei.value)
    assert msg.startswith("[robot.options]") and msg.count("[robot.options]") == 1
    assert "Error:" not in msg  # no bare ValueError: / FileNotFoundError: prefix


@pytest.mark.parametrize("driver, line, message", [
    ("cia402-can", "node_ids = [1, 2, 3]",
     r"^{file}:\d+: \[mock.cia402_can\]\.node_ids: expected a list of 6 integers in \[1, 127\]"),
    ("cia402-can", "sign = [1, 1, 1, 1, 1, 3]",
     r"^{file}:\d+: \[mock.cia402_can\]\.sign: expected a list of 6 integers in \[-1, 1\]"),
    ("cia402-can", "sign = [1, 1, 1, 1, 1, 0]", r"^{file}: \[mock.cia402_can\]: sign must hold 1 or -1"),
    ("cia402-can", "flicker_counts = \"x\"",
     r"^{file}:\d+: \[mock.cia402_can\]\.flicker_counts: expected an integer"),
    ("piper-can", "feedback_ms = \"fast\"",
     r"^{file}:\d+: \[mock.piper_can\]\.feedback_ms: expected a finite number"),
])
def test_bad_mock_tables_name_the_table_once(tmp_path, driver: str, line: str, message: str) -> None:
    """The CAN mocks' errors used to repeat their table name (``[mock.cia402_can]:
    [mock.cia402_can]: …``) or surface Python's own text (``could not convert …``)."""
    import re
    import tomllib

    from robcal.mocks.serve import MockRequest, mock_factory, table_name
    from robcal.tomlcheck import remember_source

    name = table_name(driver)
    file = str(tmp_path / "cell.toml")
    remember_source(file, f"[mock.{name}]\n{line}\n")
    table = tomllib.loads(line)
    request = MockRequest(driver=driver, where=f"[mock.{name}]", file=file,
                          driver_options=options("unused") if driver == "cia402-can" else {})
    with pytest.raises(ConfigError) as ei:
        mock_factory("robot", driver)(Cell.default(robot="kr16_2" if driver == "cia402-can" else "piper"),
                                      table, request).close()
    msg = str(ei.value)
    assert re.match(message.format(file=re.escape(file)), msg), msg
    assert msg.count(f"[mock.{name}]") == 1


def test_dh_model_matches_the_named_model() -> None:
    """UR5e standard DH (Universal Robots' published table) gives the same FK as robcal's ur5e."""
    from robcal.kinematics import nominal

    dh = {"dh_a_mm": [0, -425.0, -392.2, 0, 0, 0], "dh_alpha_deg": [90, 0, 0, 90, -90, 0],
          "dh_d_mm": [162.5, 0, 0, 133.3, 99.7, 99.6], "dh_theta_deg": [0] * 6,
          "joint_limits_deg": [[-360, 360]] * 6, "max_joint_speed_deg_s": 180.0}
    r = open_robot("cia402-can", {**options("unused"), "model": "", **dh})
    q = np.radians([10.0, -80.0, 70.0, -60.0, 45.0, 30.0])
    np.testing.assert_allclose(r.kin.fk(q).translation_mm, nominal("ur5e").fk(q).translation_mm, atol=1e-6)


@pytest.mark.skipif(not os.path.exists("/sys/class/net/vcan0"), reason="no vcan0 (SocketCAN) device")
def test_socketcan_vcan0() -> None:  # pragma: no cover - opt-in, needs a vcan device
    cell = Cell.default(seed=0, robot="kr16_2")
    cell.clock.time_scale = 20.0
    with Cia402ArmMock(cell, axes_from({}, {}, 6, "t"), {"interface": "socketcan", "channel": "vcan0"}):
        r = open_robot("cia402-can", {**options("vcan0"), "interface": "socketcan"})
        with r:
            q0 = r.read_joints().joints_rad
            r.move_joints(q0 + 0.1, speed_rad_s=0.5)
            np.testing.assert_allclose(cell.robot.joints_rad, q0 + 0.1, atol=2e-5)


def test_driver_frames_on_the_wire(rig) -> None:
    """What the driver puts on the bus, byte for byte per CiA 301: NMT start of node 1 is
    ``01 01`` on 0x000; a read is a SYNC (0x080, no data); a set-point is RPDO1 on 0x201 with
    the controlword little-endian then the target (i32 LE): ``2F 00`` + target, then the
    bit-4 edge ``3F 00`` + target; a halt sets bit 8 (``2F 01``)."""
    import can

    _, mock, make = rig
    channel = mock.bus_kwargs["channel"]
    with can.Bus(interface="virtual", channel=channel) as sniff:
        r = make()
        r.connect()
        r.read_joints()
        q0 = r.read_joints().joints_rad
        q1 = q0.copy()
        q1[0] += 10000 * 2 * math.pi / 2**20   # joint 1 by exactly 10 000 counts
        r.move_joints(q1, speed_rad_s=0.5)
        r.stop()
        frames = []
        for _ in range(100_000):  # drain what was sent (heartbeats keep coming: no blocking wait)
            m = sniff.recv(0.0)
            if m is None:
                break
            frames.append((m.arbitration_id, bytes(m.data)))
    assert (0x000, bytes.fromhex("0101")) in frames
    assert (0x080, b"") in frames
    target = (10000).to_bytes(4, "little", signed=True)
    rpdo = [d for cid, d in frames if cid == 0x201]
    i = rpdo.index(bytes.fromhex("2F00") + target)
    assert rpdo[i + 1] == bytes.fromhex("3F00") + target
    assert rpdo[-1] == bytes.fromhex("2F01") + target
    # the SDO set-up wrote profile-position mode: 2F 60 60 00 01 on 0x601, acknowledged on 0x581
    assert (0x601, bytes.fromhex("2F60600001000000")) in frames
    assert (0x581, bytes.fromhex("6060600000000000")) in frames
