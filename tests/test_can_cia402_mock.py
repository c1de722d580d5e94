"""The CiA 402 drive mock against canopen's own client (not the robcal driver) on python-can's
virtual bus: the SDO frames byte for byte as CiA 301 gives them, the state machine, the
profile-position handshake, the trapezoid on the cell's clock, EMCY and heartbeat."""

from __future__ import annotations

import itertools
import math
import time

import can
import canopen
import pytest
from waiting import wait_until

from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.can.cia402_arm import Axis, Cia402ArmMock, Trapezoid, axes_from, eds_path

_channels = itertools.count()


@pytest.fixture
def arm():
    cell = Cell.default(seed=0, robot="kr16_2")
    cell.clock.time_scale = 10.0
    channel = f"mock{next(_channels)}-{time.monotonic_ns()}"
    mock = Cia402ArmMock(cell, axes_from({}, {}, 6, "t"), {"interface": "virtual", "channel": channel})
    mock.start()
    net = canopen.Network()
    net.NOTIFIER_CYCLE = 0.05  # disconnect within 50 ms (canopen's default cycle is 1 s)
    net.connect(interface="virtual", channel=channel)
    try:
        yield cell, mock, net, channel
    finally:
        net.disconnect()
        mock.stop()



def test_eds_is_shipped_and_has_the_profile_position_objects() -> None:
    od = canopen.import_od(str(eds_path()), 5)
    for index in (0x6040, 0x6041, 0x6060, 0x6061, 0x6064, 0x607A, 0x6081, 0x6083, 0x6084, 0x1017):
        assert index in od, hex(index)
    assert not od[0x6041].writable and od[0x6040].writable
    assert od[0x1800][1].default == 0x185 and od[0x1400][1].default == 0x205  # $NODEID+...


def test_sdo_frames_byte_for_byte(arm) -> None:
    """CiA 301 expedited SDO: writing 0x607A = 10000 to node 5 is ``23 7A 60 00 10 27 00 00`` on
    0x605, acknowledged ``60 7A 60 00 00 00 00 00`` on 0x585; a write to the read-only
    statusword aborts ``80 41 60 00`` with abort code 0x06010002."""
    _, _, _, channel = arm
    with can.Bus(interface="virtual", channel=channel) as raw:
        raw.send(can.Message(arbitration_id=0x605, is_extended_id=False,
                             data=bytes.fromhex("237A600010270000")))
        reply = raw.recv(1.0)
        assert reply is not None and reply.arbitration_id == 0x585
        assert bytes(reply.data) == bytes.fromhex("607A600000000000")
        raw.send(can.Message(arbitration_id=0x605, is_extended_id=False,
                             data=bytes.fromhex("2B41600005000000")))
        reply = raw.recv(1.0)
        assert reply is not None and reply.arbitration_id == 0x585
        assert bytes(reply.data) == bytes.fromhex("8041600002000106")


def enable(node: canopen.RemoteNode) -> list[int]:
    words = [node.sdo[0x6041].raw]
    node.sdo[0x6060].raw = 1
    for cw in (0x06, 0x07, 0x0F):
        node.sdo[0x6040].raw = cw
        words.append(node.sdo[0x6041].raw)
    return words


def test_state_machine_walks_to_operation_enabled_and_back_from_fault(arm) -> None:
    _, mock, net, _ = arm
    node = net.add_node(2, str(eds_path()))
    words = enable(node)
    assert [w & 0x6F for w in words] == [0x40, 0x21, 0x23, 0x27]
    mock.drives[1].fault(0x2310)
    assert node.sdo[0x6041].raw & 0x4F == 0x08 and node.sdo[0x603F].raw == 0x2310
    node.sdo[0x6040].raw = 0x0F  # no reset edge: stays in Fault
    assert node.sdo[0x6041].raw & 0x4F == 0x08
    node.sdo[0x6040].raw = 0x8F
    assert node.sdo[0x6041].raw & 0x4F == 0x40 and node.sdo[0x603F].raw == 0


def test_profile_position_handshake_and_trapezoid(arm) -> None:
    cell, _, net, _ = arm
    node = net.add_node(1, str(eds_path()))
    enable(node)
    node.sdo[0x6081].raw = 100_000      # counts/s (simulated)
    node.sdo[0x6083].raw = 200_000
    node.sdo[0x6084].raw = 200_000
    node.sdo[0x607A].raw = 75_000
    # the cell's clock all but stopped: it moves when the test advances it, so what the drive
    # reports is read at a known simulated time however slowly this machine answers
    cell.clock.time_scale = 1e-9
    t0 = cell.clock.now()
    node.sdo[0x6040].raw = 0x1F           # new set-point
    sw = node.sdo[0x6041].raw
    assert sw & 0x1000 and not sw & 0x0400   # acknowledged, not reached
    node.sdo[0x6040].raw = 0x0F
    assert not node.sdo[0x6041].raw & 0x1000
    # halfway in time the trapezoid is halfway in distance (symmetric profile)
    profile = Trapezoid(0.0, 75_000.0, 0.0, 100_000.0, 200_000.0, 200_000.0)
    assert profile.duration == pytest.approx(0.5 + 0.25 + 0.5)   # 0.5 s ramps, 0.25 s cruise
    assert profile.at(0.25)[0] == pytest.approx(6250.0) and profile.at(0.625) == (37_500.0, 100_000.0)
    cell.clock.advance(0.625)
    wait_until(lambda: node.sdo[0x6064].raw == 37_500)  # the mock's next tick, exactly halfway
    assert not node.sdo[0x6041].raw & 0x0400
    cell.clock.advance(0.625 + 0.01)
    wait_until(lambda: node.sdo[0x6041].raw & 0x0400)
    assert node.sdo[0x6064].raw == 75_000
    assert cell.robot.joints_rad[0] == pytest.approx(75_000 * 2 * math.pi / 2**20)
    assert cell.clock.now() - t0 >= profile.duration - 0.05


def test_target_outside_the_software_limits_faults_with_emcy(arm) -> None:
    _, mock, net, _ = arm
    node = net.add_node(1, str(eds_path()))
    got: list[int] = []
    node.emcy.add_callback(lambda e: got.append(e.code))
    enable(node)
    node.sdo[0x607D][2].raw = 1000
    node.sdo[0x607A].raw = 5000
    node.sdo[0x6040].raw = 0x1F
    assert node.sdo[0x6041].raw & 0x4F == 0x08
    wait_until(lambda: got == [0x8612])
    assert mock.drives[0].position == 0.0


def test_heartbeat_at_the_written_period_and_silence_when_lost(arm) -> None:
    cell, mock, net, _ = arm
    node = net.add_node(4, str(eds_path()))
    live = net.add_node(5, str(eds_path()))  # a drive that keeps beating: the silence's yardstick
    beats: list[int] = []
    live_beats: list[int] = []
    node.nmt.add_heartbeat_callback(beats.append)
    live.nmt.add_heartbeat_callback(live_beats.append)
    node.sdo[0x1017].raw = 20
    live.sdo[0x1017].raw = 20
    # produced at the written period (the mock's producer; a period measured here would measure
    # this machine's load) and received
    assert mock.drives[3].heartbeat_period_s == pytest.approx(0.020)
    wait_until(lambda: len(beats) >= 6)
    cell.faults.inject("robot", "heartbeat_lost", joint=4)
    wait_until(lambda: mock.drives[3].dead and mock.drives[3].heartbeat_silent)
    # frames reach this network in the order sent: once the live drive has beaten again, every
    # beat the lost drive sent is in; then ten more live beats, and none from the lost one
    k = len(live_beats)
    wait_until(lambda: len(live_beats) > k)
    n, k = len(beats), len(live_beats)
    wait_until(lambda: len(live_beats) >= k + 10)
    assert len(beats) == n
    with pytest.raises(canopen.SdoCommunicationError):
        node.sdo.RESPONSE_TIMEOUT = 0.1
        node.sdo[0x6041].raw  # noqa: B018 - the read is the test


def test_sync_pdo_after_nmt_start_and_dropped_frames(arm) -> None:
    cell, mock, net, _ = arm
    node = net.add_node(3, str(eds_path()))
    node.tpdo.read()
    node.tpdo[1].trans_type = 1
    node.tpdo[1].enabled = True
    node.tpdo.save()
    node.nmt.state = "OPERATIONAL"
    got: list[tuple[int, int]] = []
    node.tpdo[1].add_callback(lambda m: got.append((m.map[0].raw, m.map[1].raw)))
    net.sync.transmit()          # after the NMT start on the same bus: the mock sees them in order
    wait_until(lambda: len(got) == 1)
    assert got[0][0] & 0x4F == 0x40   # switch on disabled, from the mapped statusword
    cell.faults.inject("robot", "can_drop", count=1)
    net.sync.transmit()          # lost on the way into the mock
    wait_until(lambda: mock.dropped_frames == 1)
    node.sdo[0x6041].raw  # noqa: B018 - a round trip: whatever the mock sent before its reply is in
    assert len(got) == 1
    net.sync.transmit()
    wait_until(lambda: len(got) == 2)


def test_axis_scaling_sign_and_zero() -> None:
    a = Axis(1, 4096.0, -1, 100)
    assert a.to_rad(100) == 0.0
    assert a.to_rad(100 + 1024) == pytest.approx(-math.pi / 2)
    assert a.to_counts(-math.pi / 2) == pytest.approx(1124)


def test_one_rpdo_with_a_new_target_and_the_set_point_edge_takes_that_target(arm) -> None:
    """The objects of one PDO arrive together (CiA 301): controlword 0x3F (bit 4 rising) and a
    new target 0x607A in the same RPDO1 take that target, not the one before (found by the
    standard-written peer, tests/peers/cia402_peer.py)."""
    import struct

    _, mock, net, channel = arm
    node = net.add_node(1, str(eds_path()))
    enable(node)
    node.nmt.state = "OPERATIONAL"
    node.sdo[0x6041].raw  # noqa: B018 - a round trip: the NMT start is in before the RPDOs
    with can.Bus(interface="virtual", channel=channel) as raw:
        for cw, target in ((0x2F, 0), (0x3F, 40_000)):
            raw.send(can.Message(arbitration_id=0x201, is_extended_id=False,
                                 data=struct.pack("<Hi", cw, target)))
    wait_until(lambda: node.sdo[0x6041].raw & 0x1000)        # acknowledged
    wait_until(lambda: node.sdo[0x6064].raw == 40_000 and node.sdo[0x6041].raw & 0x0400)
    assert mock.drives[0].raw(0x607A) == 40_000


def test_quick_stop_ends_in_switch_on_disabled(arm) -> None:
    """CiA 402: quick stop (0x0B) from Operation enabled → Quick stop active, and with the quick
    stop option code 0x605A = 2 (the default) → Switch on disabled once stopped (transition 12);
    enable operation does not return from it (transition 16 is for codes 5-8 only)."""
    _, _, net, _ = arm
    node = net.add_node(2, str(eds_path()))
    enable(node)
    node.sdo[0x6040].raw = 0x0B
    wait_until(lambda: node.sdo[0x6041].raw & 0x4F == 0x40)
    node.sdo[0x6040].raw = 0x0F
    assert node.sdo[0x6041].raw & 0x4F == 0x40
