"""The modbus driver against the Modbus mock over real sockets (loopback)."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from robcal.drivers.modbus.driver import (
    DeviceBusyError,
    DeviceFailureError,
    IllegalAddressError,
    IllegalFunctionError,
    IllegalValueError,
    ModbusRobot,
    MoveInterruptedError,
    parse_url,
)
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import ConfigError, DeviceTimeoutError, ProtocolError, RobotFaultError
from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.modbus_server import ModbusRobotMock


@pytest.fixture
def cell() -> Cell:
    return Cell.default(seed=5, time_scale=20.0)


def robot_for(mock: ModbusRobotMock, profile: str, **opts: object) -> ModbusRobot:
    return open_robot("modbus", {"url": mock.url, "profile": profile, "reconnect_s": 5.0, **opts})


def offset(pose: Pose, dx: float, dy: float, dz: float) -> Pose:
    return Pose(pose.rotation, pose.translation_mm + np.array([dx, dy, dz]))


@pytest.mark.parametrize("profile", ["robcal-mailbox", "igus-rebel"])
def test_move_and_read_against_the_mock(cell: Cell, profile: str) -> None:
    with ModbusRobotMock(cell, profile) as mock, robot_for(mock, profile) as robot:
        start = robot.read_pose().base_from_flange
        assert np.allclose(start.translation_mm, cell.robot.flange_nominal().translation_mm,
                           atol=robot.capabilities.pose_resolution_mm)
        target = offset(start, -60.0, 35.0, -45.0)
        robot.move_linear(target, speed_mm_s=250.0)
        truth = cell.robot.flange_nominal()
        assert np.allclose(truth.translation_mm, target.translation_mm, atol=1e-6)
        got = robot.read_pose().base_from_flange
        half_step = robot.capabilities.pose_resolution_mm / 2 + 1e-9
        assert np.abs(got.translation_mm - truth.translation_mm).max() <= half_step
        q = robot.read_joints().joints_rad
        assert np.allclose(q, cell.robot.joints_rad, atol=robot.capabilities.joint_resolution_rad)
        assert mock.moves[-1]["speed_mm_s"] == pytest.approx(250.0)
        settled = robot.wait_settled(dwell_s=0.05, n_avg=3)
        assert settled.pose_spread_mm <= robot.capabilities.pose_resolution_mm


def test_identity_and_capabilities(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        ident = robot.identity
        assert ident["profile"] == "robcal-mailbox" and ident["map_version"] == "1"
        assert len(ident["profile_sha256"]) == 64
        caps = robot.capabilities
        assert caps.cartesian_moves and caps.native_rotation == "kuka_abc_deg"
        assert caps.pose_resolution_mm == pytest.approx(0.001)
        assert caps.angle_resolution_rad == pytest.approx(math.radians(1e-4))
        # q/√12 and (2/3)^½·L·q_θ/√12, worked by hand for L = 100 mm
        expect = math.sqrt(0.001**2 / 12 + 2 / 3 * (100 * 1.7453292519943296e-06) ** 2 / 12)
        assert caps.quantisation_sigma_mm(100.0) == pytest.approx(expect, rel=1e-12)
        assert caps.calibration_refusal == ""


def test_ur_modbus_reads_but_is_refused_for_calibration_and_cannot_move(cell: Cell) -> None:
    with ModbusRobotMock(cell, "ur-modbus") as mock, robot_for(mock, "ur-modbus") as robot:
        pose = robot.read_pose().base_from_flange
        assert np.allclose(pose.translation_mm, cell.robot.flange_nominal().translation_mm, atol=0.05 + 1e-9)
        assert "too coarse for calibration" in robot.capabilities.calibration_refusal
        assert not robot.capabilities.cartesian_moves
        with pytest.raises(NotImplementedError):
            robot.move_linear(offset(pose, 1, 0, 0), speed_mm_s=10.0)


@pytest.mark.parametrize(("code", "cls"), [(1, IllegalFunctionError), (2, IllegalAddressError),
                                           (3, IllegalValueError), (4, DeviceFailureError)])
def test_exceptions_are_typed_and_name_register_and_profile(cell: Cell, code: int, cls: type) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        cell.faults.inject("robot", "modbus_exception", code=code)
        with pytest.raises(cls) as ei:
            robot.read_pose()
        msg = str(ei.value)
        assert f"exception {code:02d}" in msg and "x, y, z, a, b, c (holding registers 152-163)" in msg
        assert "profile robcal-mailbox" in msg and ei.value.code == code
        if code == 4:
            assert isinstance(ei.value, RobotFaultError)


def test_busy_is_retried_then_typed(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox", busy_rate=0.4) as mock, \
            robot_for(mock, "robcal-mailbox") as robot:
        start = robot.read_pose().base_from_flange
        robot.move_linear(offset(start, 20, 20, 20), speed_mm_s=200.0)
        assert robot.link_stats()["busy_retries"] > 0
        assert np.allclose(cell.robot.flange_nominal().translation_mm, start.translation_mm + 20, atol=1e-6)
    with ModbusRobotMock(cell, "robcal-mailbox", busy_rate=1.0) as mock:
        robot = ModbusRobot.from_options({"url": mock.url, "busy_retry_s": 0.2})
        with pytest.raises(DeviceBusyError, match="exception 06"):
            robot.connect()


def test_drop_while_idle_reconnects(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        robot.read_pose()
        assert mock.drop_connections() == 1
        robot.read_pose()  # the next read notices, reconnects and is repeated
        assert robot.link_stats()["reconnects"] == 1


def test_drop_mid_move_is_never_repeated_nor_taken_as_done(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        start = robot.read_pose().base_from_flange
        target = offset(start, -150.0, 0.0, 0.0)
        # a move of 150 mm at 5 mm/s in real time (45 s with the mock's margin) cannot end on its
        # own while the driver reconnects, however loaded the machine: the stop is the driver's
        cell.clock.time_scale = 1.0
        cell.faults.inject("robot", "modbus_drop", when="moving")
        with pytest.raises(MoveInterruptedError, match="not repeated"):
            robot.move_linear(target, speed_mm_s=5.0)
        assert mock.stats["moves"] == 1 and mock.stats["drops"] == 1
        assert mock.stats["stopped"] == 1  # the driver stopped the move in progress after reconnecting
        assert not mock._moving
        here = cell.robot.flange_nominal().translation_mm
        assert np.linalg.norm(here - target.translation_mm) > 1.0  # short of the target
        robot.read_pose()  # the link works again


def test_unreachable_target_is_a_fault_with_the_profile_texts(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        start = robot.read_pose().base_from_flange
        robot.envelope = SafetyEnvelope(box_min_mm=(-9000, -9000, -9000), box_max_mm=(9000, 9000, 9000),
                                        max_step_mm=9000)
        with pytest.raises(RobotFaultError, match="rejected") as ei:
            robot.move_linear(offset(start, 4000.0, 0, 0), speed_mm_s=100.0)
        assert "target not reachable" in str(ei.value)
        assert mock.stats["rejected"] == 1


def test_igus_kinematics_error(cell: Cell) -> None:
    with ModbusRobotMock(cell, "igus-rebel") as mock, robot_for(mock, "igus-rebel") as robot:
        start = robot.read_pose().base_from_flange
        cell.faults.inject("robot", "kinematics_error", code=23)
        with pytest.raises(RobotFaultError, match="error 23 \\(wrist singularity"):
            robot.move_linear(offset(start, 10, 0, 0), speed_mm_s=100.0)
        assert mock.stats["rejected"] == 1


def test_robot_program_not_running_is_a_timeout_not_a_stale_answer(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, \
            robot_for(mock, "robcal-mailbox", ack_timeout_s=0.3) as robot:
        start = robot.read_pose().base_from_flange
        robot.move_linear(offset(start, 5, 0, 0), speed_mm_s=100.0)  # done_seq now 1
        cell.faults.inject("robot", "program_stopped", duration_s=1e6, at_s=cell.clock.now())
        with pytest.raises(DeviceTimeoutError, match="did not acknowledge command 2"):
            robot.move_linear(offset(start, 10, 0, 0), speed_mm_s=100.0)
        assert mock.stats["moves"] == 1


def test_stop_from_another_thread_ends_the_move(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        start = robot.read_pose().base_from_flange
        threading.Timer(0.1, robot.stop).start()
        with pytest.raises(RobotFaultError, match="stopped before the target"):
            robot.move_linear(offset(start, -200.0, 0, 0), speed_mm_s=10.0)
        assert not mock._moving


def test_bad_options_and_urls() -> None:
    assert parse_url("modbus://10.0.0.2:5020", 502, "w") == ("10.0.0.2", 5020)
    assert parse_url("10.0.0.2", 502, "w") == ("10.0.0.2", 502)
    assert parse_url("[::1]:1502", 502, "w") == ("::1", 1502)
    with pytest.raises(ConfigError, match="expected modbus://HOST:PORT"):
        parse_url("http://x:1", 502, "w")
    with pytest.raises(ConfigError, match="option 'url' is required"):
        ModbusRobot.from_options({"profile": "robcal-mailbox"})
    with pytest.raises(ConfigError, match=r"\.porfile: unknown option"):
        ModbusRobot.from_options({"url": "h:1", "porfile": "x"})
    with pytest.raises(ConfigError, match="unknown Modbus profile"):
        ModbusRobot.from_options({"url": "h:1", "profile": "nope"})


def test_write_verification_catches_a_register_that_does_not_hold(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock, robot_for(mock, "robcal-mailbox") as robot:
        original = mock._store

        def lossy(new: dict, values: list, address: int) -> None:  # a PLC that drops one register
            original({a: (0 if a == 145 else v) for a, v in new.items()}, values, address)

        mock._store = lossy  # type: ignore[method-assign]
        start = robot.read_pose().base_from_flange
        with pytest.raises(ProtocolError, match="holding registers 145 reads back 0"):
            robot.move_linear(offset(start, 5, 0, 0), speed_mm_s=50.0)
        assert mock.stats["moves"] == 0  # nothing triggered


def test_cli_robot_read_and_move(cell: Cell, capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from robcal.cli import main

    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        opts = ["--driver", "modbus", "--option", f"url={mock.url}", "--option", "profile=robcal-mailbox"]
        assert main(["robot", "read", *opts, "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        x, y, z, a, b, c = cell.robot.flange_nominal().to_kuka()
        assert out["pose"][:3] == pytest.approx([x, y, z], abs=0.0006)
        assert out["values"]["map_version"] == 1 and out["calibration_refusal"] == ""
        assert main(["robot", "move", *opts, "--pose", f"{x - 20},{y},{z},{a},{b},{c}", "--speed", "100",
                     "--json"]) == 0
        out = json.loads(capsys.readouterr().out)
        assert out["pose"][0] == pytest.approx(x - 20, abs=0.0006)
        assert out["link"]["moves"] == 1 and out["link"]["requests"] > 3


def test_heartbeat_keeps_a_move_alive_and_its_loss_stops_it(cell: Cell, tmp_path) -> None:
    from robcal.drivers.modbus.profile import profile_path

    text, _ = profile_path("robcal-mailbox")
    fast = tmp_path / "fast_hb.toml"
    fast.write_text(text.replace("period_s = 0.5\ntimeout_s = 2.0", "period_s = 0.05\ntimeout_s = 0.3"))
    with ModbusRobotMock(cell, str(fast)) as mock, robot_for(mock, str(fast)) as robot:
        start = robot.read_pose().base_from_flange
        # a 1.5 s move (wall) outlives the mock's 0.3 s watchdog only because the driver beats
        robot.move_linear(offset(start, -30.0, 0, 0), speed_mm_s=1.0)
        assert mock.result == 1
        robot._hb_stop.set()  # the driver's heartbeat stops (robcal gone, link half-open)
        robot._hb_thread.join(1.0)  # type: ignore[union-attr]
        with pytest.raises(RobotFaultError, match="heartbeat lost"):
            robot.move_linear(start, speed_mm_s=1.0)
        assert mock.error == 5
