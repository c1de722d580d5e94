"""The Modbus robot mock, checked with an independent client (pyModbusTCP) and its own codec
against the golden registers; it never sees the driver."""

from __future__ import annotations

import struct
import time
from pathlib import Path

import numpy as np
import pytest
from pyModbusTCP.client import ModbusClient
from waiting import DEADLINE_S

from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.modbus_server import ModbusRobotMock, _Val, pack, unpack

GOLDEN = Path(__file__).parent / "golden" / "modbus" / "registers.txt"


def s32(hi: int, lo: int) -> int:
    v = (hi << 16) | lo
    return v - (1 << 32) if v & (1 << 31) else v


def words32(v: int) -> tuple[int, int]:
    u = v & 0xFFFFFFFF
    return u >> 16, u & 0xFFFF


@pytest.fixture
def cell() -> Cell:
    return Cell.default(seed=3, time_scale=20.0)


def client(mock: ModbusRobotMock) -> ModbusClient:
    return ModbusClient(host="127.0.0.1", port=mock.port, unit_id=1, timeout=5.0, auto_open=True)


def wait_for(pred, timeout_s: float = DEADLINE_S) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < deadline, "condition not reached"
        time.sleep(0.01)


@pytest.mark.parametrize("line", [ln for ln in GOLDEN.read_text().splitlines()
                                  if ln.strip() and not ln.startswith("#")])
def test_mock_codec_golden(line: str) -> None:
    t, order, sign, scale, value, *regs = line.split()
    v = _Val("v", "holding", 0, t, order, sign, float(scale), "", 1, False)
    want = [int(r, 16) for r in regs]
    assert pack(v, float(value)) == want
    assert unpack(v, want) == pytest.approx(float(value), rel=1e-7)


def test_mailbox_map_read_by_an_independent_client(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        c = client(mock)
        regs = c.read_holding_registers(128, 64)
        assert regs is not None and len(regs) == 64
        assert regs[0] == 1  # map_version
        pose = cell.robot.flange_nominal()
        xyz_um = [s32(regs[152 - 128 + 2 * i], regs[153 - 128 + 2 * i]) for i in range(3)]
        assert np.allclose(np.array(xyz_um) / 1000.0, pose.translation_mm, atol=0.0006)
        q = [s32(regs[164 - 128 + 2 * i], regs[165 - 128 + 2 * i]) * 1e-4 for i in range(6)]
        assert np.allclose(np.radians(q), cell.robot.joints_rad, atol=1e-6)
        c.close()


def test_mailbox_move_with_sequence_number(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        c = client(mock)
        start = cell.robot.flange_nominal()
        x, y, z, a, b, cc = start.to_kuka()
        target = [x - 40.0, y + 25.0, z - 30.0]
        block = [1500]  # speed 150.0 mm/s in 0.1 mm/s
        for v in target:
            block += words32(round(v * 1000))
        for v in (a, b, cc):
            block += words32(round(v * 1e4))
        assert c.write_multiple_registers(139, block)
        assert c.read_holding_registers(139, len(block)) == block  # what we wrote stays there
        assert c.write_multiple_registers(130, [1, 41])
        wait_for(lambda: c.read_holding_registers(134, 1) == [41])
        ack, done, busy, inpos, result, err = c.read_holding_registers(133, 6)
        assert (ack, done, busy, inpos, result, err) == (41, 41, 0, 1, 1, 0)
        got = np.array([s32(*c.read_holding_registers(152 + 2 * i, 2)) for i in range(3)]) / 1000.0
        assert np.allclose(got, target, atol=0.0006)  # quantised to 1 µm
        assert np.allclose(cell.robot.flange_nominal().translation_mm, target, atol=1e-6)
        # the same number again is not a new command
        assert c.write_multiple_registers(130, [1, 41])  # answered after the mock's write hook ran
        assert mock.stats["moves"] == 1
        c.close()


def test_write_to_a_robot_side_register_is_illegal_address(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        c = client(mock)
        assert not c.write_single_register(135, 1)  # busy is the robot's
        assert c.last_except == 2
        assert c.read_holding_registers(300, 2) is None  # not in the map
        assert c.last_except == 2
        c.close()


def igus_target(c: ModbusClient, pose_mm_deg: list[float], speed_mm_s: float) -> None:
    block: list[int] = []
    for v in pose_mm_deg:
        hi, lo = words32(round(v * 100))
        block += [lo, hi]  # low word first
    assert c.write_multiple_registers(130, block)
    assert c.write_single_register(180, round(speed_mm_s * 10))


def test_igus_rising_edge_low_word_first_and_preemption(cell: Cell) -> None:
    with ModbusRobotMock(cell, "igus-rebel") as mock:
        c = client(mock)
        ir = c.read_input_registers(130, 12)
        xyz = np.array([s32(ir[2 * i + 1], ir[2 * i]) for i in range(3)]) / 100.0
        assert np.allclose(xyz, cell.robot.flange_nominal().translation_mm, atol=0.006)
        x, y, z, a, b, cc = cell.robot.flange_nominal().to_kuka()
        far = [x - 200.0, y, z - 100.0, a, b, cc]
        igus_target(c, far, 20.0)  # slow: still moving when the next target comes
        assert c.write_single_coil(50, False) and c.write_single_coil(50, True)
        wait_for(lambda: c.read_discrete_inputs(40, 1) == [True])
        near = [x - 20.0, y + 10.0, z, a, b, cc]
        igus_target(c, near, 200.0)
        assert c.write_single_coil(50, False) and c.write_single_coil(50, True)
        wait_for(lambda: c.read_discrete_inputs(40, 1) == [False])
        assert mock.stats["preempted"] == 1 and mock.stats["moves"] == 2
        ir = c.read_input_registers(130, 6)
        got = np.array([s32(ir[2 * i + 1], ir[2 * i]) for i in range(3)]) / 100.0
        assert np.allclose(got, near[:3], atol=0.006)
        assert c.read_input_registers(95, 1) == [0]
        c.close()


def test_igus_unreachable_target_reports_a_kinematics_error(cell: Cell) -> None:
    with ModbusRobotMock(cell, "igus-rebel") as mock:
        c = client(mock)
        x, y, z, a, b, cc = cell.robot.flange_nominal().to_kuka()
        igus_target(c, [x + 5000.0, y, z, a, b, cc], 100.0)
        q_before = cell.robot.joints_rad
        assert c.write_single_coil(50, False) and c.write_single_coil(50, True)
        wait_for(lambda: c.read_input_registers(95, 1) == [22])  # "target out of range"
        assert np.array_equal(cell.robot.joints_rad, q_before)
        assert mock.stats["rejected"] == 1
        c.close()


def test_injected_exception_and_dropped_connection(cell: Cell) -> None:
    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        c = client(mock)
        cell.faults.inject("robot", "modbus_exception", code=6)
        assert c.read_holding_registers(128, 1) is None and c.last_except == 6
        assert c.read_holding_registers(128, 1) == [1]
        cell.faults.inject("robot", "modbus_drop")
        assert c.read_holding_registers(128, 1) in (None, [])
        wait_for(lambda: not c.is_open or c.read_holding_registers(128, 1) is None)
        c.close()
        assert c.read_holding_registers(128, 1) == [1]  # a new connection is served
        assert mock.stats["drops"] == 1
        c.close()


def test_ur_modbus_pose_quantised_to_the_map(cell: Cell) -> None:
    cell.robot.move_to(Pose.from_kuka(1100.123, 55.555, 1200.04, 170.0, 40.0, 175.0))
    with ModbusRobotMock(cell, "ur-modbus") as mock:
        c = client(mock)
        regs = c.read_holding_registers(400, 6)
        raw = [r - 65536 if r & 0x8000 else r for r in regs]
        pose = cell.robot.flange_nominal()
        assert np.allclose(np.array(raw[:3]) * 0.1, pose.translation_mm, atol=0.05 + 1e-9)
        rv = pose.to_ur()[3:]
        assert np.allclose(np.array(raw[3:]) * 1e-3, rv, atol=0.0005 + 1e-9)
        assert not c.write_single_register(400, 0) and c.last_except == 2  # read-only map
        c.close()


def mailbox_target(c: ModbusClient, pose_mm_deg: list[float], speed_mm_s: float) -> None:
    block = [round(speed_mm_s * 10)]
    for i, v in enumerate(pose_mm_deg):
        block += words32(round(v * (1000 if i < 3 else 1e4)))
    assert c.write_multiple_registers(139, block)


def test_mailbox_unknown_command_is_error_6(cell: Cell) -> None:
    """docs/modbus.md: error_code 6 = unknown command (as robcal_mailbox.script writes)."""
    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        c = client(mock)
        mailbox_target(c, list(cell.robot.flange_nominal().to_kuka()), 100.0)
        assert c.write_multiple_registers(130, [7, 12])  # command 7 does not exist
        wait_for(lambda: c.read_holding_registers(134, 1) == [12])
        assert c.read_holding_registers(137, 2) == [2, 6]  # rejected, unknown command
        assert mock.stats["moves"] == 0
        c.close()


def test_fc6_stop_write_is_answered_with_the_echo_of_the_request(cell: Cell) -> None:
    """Modbus Application Protocol 6.6: the normal response to FC6 is an echo of the request,
    even though the robot clears the stop register once it has acted on it."""
    import socket

    with ModbusRobotMock(cell, "robcal-mailbox") as mock, \
            socket.create_connection(("127.0.0.1", mock.port), timeout=5.0) as s:
        pdu = bytes([0x06, 0x00, 0x84, 0x00, 0x01])  # write 132 (stop) = 1
        s.sendall(bytes([0x00, 0x07, 0x00, 0x00, 0x00, len(pdu) + 1, 0x01]) + pdu)
        reply = b""
        while len(reply) < 7 + len(pdu):
            chunk = s.recv(64)
            assert chunk, "the mock closed the connection"
            reply += chunk
        assert reply == bytes([0x00, 0x07, 0x00, 0x00, 0x00, len(pdu) + 1, 0x01]) + pdu
        c = client(mock)
        assert c.read_holding_registers(132, 1) == [0]  # acted on: cleared
        c.close()


@pytest.mark.parametrize("device", ["mock", "peer"])
def test_mailbox_new_number_while_busy_waits_for_the_move_to_finish(cell: Cell, device: str) -> None:
    """docs/modbus.md (as robcal_mailbox.script does): a new number written while a move runs
    is taken after that move has finished (done_seq = its number); the move is not pre-empted.
    result and error are not cleared when a command is taken: they hold the previous command's
    until done_seq names the new one. 0 is a valid number like any other. The mock and the peer
    written from the document (tests/peers/modbus_mailbox_peer.py) agree."""
    from peers.modbus_mailbox_peer import MailboxPeer

    dev = (ModbusRobotMock(cell, "robcal-mailbox") if device == "mock"
           else MailboxPeer(time_scale=20.0))
    with dev:
        c = ModbusClient(host="127.0.0.1", port=dev.port, unit_id=1, timeout=5.0, auto_open=True)
        if device == "mock":
            x, y, z, a, b, cc = cell.robot.flange_nominal().to_kuka()
        else:
            x, y, z, a, b, cc = dev.pose
        beat = iter(range(1, 100))
        assert c.write_single_register(129, next(beat))
        assert c.write_multiple_registers(130, [9, 3])  # unknown command: result 2, error 6
        wait_for(lambda: c.read_holding_registers(134, 1) == [3])
        assert c.read_holding_registers(137, 2) == [2, 6]
        far = [x - 150.0, y, z - 80.0, a, b, cc]
        mailbox_target(c, far, 15.0)  # slow: still moving when the next number comes
        assert c.write_single_register(129, next(beat))
        assert c.write_multiple_registers(130, [1, 4])
        wait_for(lambda: c.read_holding_registers(133, 1) == [4])
        near = [x - 20.0, y + 10.0, z, a, b, cc]
        mailbox_target(c, near, 200.0)
        assert c.write_multiple_registers(130, [1, 0])  # 0: a new number too, written while busy
        busy_regs = c.read_holding_registers(133, 6)  # ack, done, busy, in_position, result, error
        assert busy_regs[:3] == [4, 3, 1]  # move 4 runs; 0 waits
        assert busy_regs[4:6] == [2, 6]  # the previous command's result and error, not cleared
        wait_for(lambda: c.read_holding_registers(134, 1) == [0])
        assert c.read_holding_registers(137, 2) == [1, 0]  # 0 reached its target
        got = np.array([s32(*c.read_holding_registers(152 + 2 * i, 2)) for i in range(3)]) / 1000.0
        assert np.allclose(got, near[:3], atol=0.0006)
        if device == "mock":
            assert mock_moves(dev) == [4, 0] and dev.stats["preempted"] == 0
        c.close()


def mock_moves(mock: ModbusRobotMock) -> list[int]:
    return [m["seq"] for m in mock.moves]


@pytest.mark.parametrize(("order", "want"), [("high_first", [0x4142, 0x4300]),
                                             ("low_first", [0x4241, 0x0043])])
def test_mock_string_byte_order(order: str, want: list[int]) -> None:
    v = _Val("t", "input", 0, "string", "ABCD", "twos_complement", 1.0, "text", 2, False, order)
    assert pack(v, "ABC") == want
    assert unpack(v, want) == "ABC"


def test_igus_error_text_is_low_byte_first(cell: Cell) -> None:
    with ModbusRobotMock(cell, "igus-rebel") as mock:
        c = client(mock)
        x, y, z, a, b, cc = cell.robot.flange_nominal().to_kuka()
        igus_target(c, [x + 5000.0, y, z, a, b, cc], 100.0)
        assert c.write_single_coil(50, False) and c.write_single_coil(50, True)
        wait_for(lambda: c.read_input_registers(95, 1) == [22])
        regs = c.read_input_registers(400, 32)
        text = b"".join(struct.pack("<H", r) for r in regs).rstrip(b"\0").decode()
        assert text == mock.error_text and len(text) > 3
        c.close()
