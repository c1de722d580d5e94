"""Issue 21 for the cia402-can back-end: the driver, unchanged, against six CiA 402 drives that
share no code with robcal or its mock (tests/peers/cia402_peer.py: raw python-can frames, written
from CiA 301 and CiA 402). Connect walks every drive to Operation enabled; a move lands on the
count; a drive fault mid-move halts the others and says what happened; close after it leaves the
healthy drives disabled and pre-operational, and the peer's own log shows the halt, the disable
and the NMT command arriving; the heartbeat consumer is configured where the drive has 0x1016,
a drive without it is a warning; the master's heartbeat stopping faults the drives on their own."""

from __future__ import annotations

import itertools
import logging
import math
import struct
import threading
import time

import can
import numpy as np
import pytest
from peers.cia402_peer import (
    ENABLED,
    FAULT,
    NMT_PRE_OPERATIONAL,
    READY,
    SWITCH_ON_DISABLED,
    SWITCHED_ON,
    Cia402Peer,
)
from waiting import wait_until

from robcal.drivers.cia402_can.driver import Cia402Robot, DriveFaultError
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope

_channels = itertools.count()
CPR = 2**20
COUNT_RAD = 2 * math.pi / CPR
START_DEG = [0.0, -90.0, 90.0, 0.0, 30.0, 0.0]
START = [round(v / 360.0 * CPR) for v in START_DEG]
SAFE = (SWITCH_ON_DISABLED, READY)


@pytest.fixture
def rig():
    channel = f"peer{next(_channels)}-{time.monotonic_ns()}"
    peers: list[Cia402Peer] = []
    robots: list[Cia402Robot] = []

    def peer(up: bool = True, **kw) -> Cia402Peer:
        p = Cia402Peer({"interface": "virtual", "channel": channel}, counts=START,
                       **{"time_scale": 4.0, **kw}).start()
        peers.append(p)
        if up:  # power-on: every drive's boot-up message out and its self-test done
            wait_until(lambda: all(d.state == SWITCH_ON_DISABLED for d in p.drives), "the drives up")
        return p

    def make(**extra) -> Cia402Robot:
        r = open_robot("cia402-can", {"interface": "virtual", "channel": channel, "model": "kr16_2",
                                      "counts_per_rev": [float(CPR)] * 6, "heartbeat_ms": 20, **extra},
                       envelope=SafetyEnvelope(max_joint_speed_rad_s=1.0))
        robots.append(r)
        return r
    try:
        yield peer, make
    finally:
        for r in robots:
            r.close()
        for p in peers:
            p.stop()


def walk(p: Cia402Peer, node: int) -> list[tuple[int, str, str]]:
    """The controlword writes of ``node`` that changed its state: (cw, from, to)."""
    return [(cw, a, b) for _, _, cw, a, b in p.events("controlword", node) if a != b]


def test_connect_walks_every_drive_to_operation_enabled(rig) -> None:
    peer, make = rig
    p = peer()
    p.fault(3, 0x2310)                          # a drive still in Fault from before
    wait_until(lambda: p.drive(3).state == FAULT, "drive 3 in Fault")
    r = make(master_node_id=100, consumer_heartbeat_ms=400)
    ident = r.connect()
    assert ident["heartbeat_consumer"] == "1,2,3,4,5,6"
    assert all(d.state == ENABLED and d.get(0x6061) == 1 for d in p.drives), [d.state for d in p.drives]
    assert [d.get(0x1017) for d in p.drives] == [20] * 6
    assert [d.get(0x1016, 1) for d in p.drives] == [(100 << 16) | 400] * 6
    # the PDOs as the driver mapped them: RPDO1 = 0x6040 + 0x607A on event, TPDO1 = 0x6041 +
    # 0x6064 on every SYNC, the others invalid
    d1 = p.drive(1)
    assert [d1.get(0x1600, s) for s in range(3)] == [2, 0x60400010, 0x607A0020]
    assert [d1.get(0x1A00, s) for s in range(3)] == [2, 0x60410010, 0x60640020]
    assert (d1.get(0x1400, 1) & 0x800007FF, d1.get(0x1400, 2)) == (0x201, 255)
    assert (d1.get(0x1800, 1) & 0x800007FF, d1.get(0x1800, 2)) == (0x181, 1)
    assert all(d1.get(c + k, 1) & (1 << 31) for c in (0x1400, 0x1800) for k in (1, 2, 3))
    # the log: NMT pre-operational, then start; the state machine walked step by step
    for d in p.drives:
        assert [e[2] for e in p.events("nmt", d.node)] == ["pre-operational", "start"]
        steps = [(0x06, SWITCH_ON_DISABLED, READY), (0x07, READY, SWITCHED_ON), (0x0F, SWITCHED_ON, ENABLED)]
        if d.node == 3:
            steps.insert(0, (0x80, FAULT, SWITCH_ON_DISABLED))   # fault reset (bit 7 edge)
        assert walk(p, d.node) == steps, walk(p, d.node)
    np.testing.assert_allclose(r.read_joints().joints_rad, np.radians(START_DEG), atol=COUNT_RAD)


def test_a_move_lands_on_the_count(rig) -> None:
    peer, make = rig
    p = peer()
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    q1 = q0 + np.radians([10.0, -5.0, 4.0, 20.0, 15.0, -30.0])
    r.move_joints(q1, speed_rad_s=0.8)
    want = [round(v / COUNT_RAD) for v in q1]
    assert [d.get(0x6064) for d in p.drives] == want            # on the count, every drive
    assert all(d.get(0x6041) & 0x0400 and not d.get(0x6041) & 0x1000 for d in p.drives)
    np.testing.assert_allclose(r.read_joints().joints_rad, q1, atol=COUNT_RAD)
    assert all(len([e for e in p.events("controlword", d.node) if e[2] & 0x10]) >= 1 for d in p.drives)


def _fault_mid_move(p: Cia402Peer, r: Cia402Robot) -> DriveFaultError:
    r.connect()
    q0 = r.read_joints().joints_rad
    p.arm_fault(4, 0x2310, at_fraction=0.3)
    with pytest.raises(DriveFaultError) as ei:
        r.move_joints(q0 + np.radians([20.0] * 6), speed_rad_s=0.8)
    return ei.value


def test_a_drive_fault_mid_move_halts_every_other_joint(rig) -> None:
    peer, make = rig
    p = peer()
    r = make()
    err = _fault_mid_move(p, r)
    assert (err.joint, err.node_id, err.code) == (4, 4, 0x2310)
    assert "A4 (node 4)" in str(err) and "over-current" in str(err) and "every joint halted" in str(err)
    others = [d for d in p.drives if d.node != 4]
    wait_until(lambda: all(p.events("halt", d.node) for d in others)
               and not any(d.vel for d in p.drives), "every other drive halted and at rest")
    assert all(d.state == ENABLED for d in others)              # halted, still enabled
    wait_until(lambda: p.drive(4).state == FAULT, "drive 4 through its fault reaction into Fault")
    assert p.drive(4).get(0x603F) == 0x2310
    moved = [d for d in others if d.get(0x6064) != START[d.node - 1]]
    assert moved and all(d.get(0x6064) != d.setpoint for d in moved)   # stopped short of the target
    with pytest.raises(DriveFaultError):
        r.read_joints()


def test_close_after_the_fault_leaves_the_healthy_drives_disabled_and_pre_operational(rig) -> None:
    peer, make = rig
    p = peer()
    r = make()
    _fault_mid_move(p, r)
    r.close()
    others = [d for d in p.drives if d.node != 4]
    assert all(d.state in SAFE for d in others), [d.state for d in p.drives]
    assert p.drive(4).state == FAULT                            # no reset on close
    wait_until(lambda: all(d.nmt == NMT_PRE_OPERATIONAL for d in p.drives), "every drive pre-operational")
    assert not any(d.vel for d in p.drives)
    # the peer's own log, per healthy drive: the halt, then the disable, then NMT pre-operational
    for d in others:
        with p._lock:
            log = [e for e in p.log if e[1] == d.node]
        i_halt = log.index(("halt", d.node))
        disable = [k for k, e in enumerate(log) if e[0] == "controlword" and e[3] == ENABLED
                   and e[4] in (SWITCHED_ON, READY, SWITCH_ON_DISABLED)]
        pre_op = [k for k, e in enumerate(log) if e[0] == "nmt" and e[2] == "pre-operational"]
        assert disable and pre_op and i_halt < disable[0] < pre_op[-1], log[-8:]
        assert log[-1][:2] == ("nmt", d.node) and log[-1][4] == "pre-operational"
        assert ("0x1016", d.node, 0) in log                     # consumer off before the master stops


def test_a_drive_without_0x1016_is_a_warning_not_a_failure(rig, caplog) -> None:
    peer, make = rig
    p = peer(consumer={1, 2, 3})
    r = make(consumer_heartbeat_ms=400)
    with caplog.at_level(logging.WARNING, logger="robcal.drivers.cia402_can.driver"):
        ident = r.connect()
    assert ident["heartbeat_consumer"] == "1,2,3"
    assert all(d.state == ENABLED for d in p.drives)
    warned = [rec.getMessage() for rec in caplog.records if "0x1016" in rec.getMessage()]
    assert len(warned) == 3 and all("0x06020000" in w for w in warned), warned
    assert [e[1] for e in p.events("0x1016") if e[2]] == [1, 2, 3]
    r.close()
    assert [e[1] for e in p.events("0x1016") if not e[2]] == [1, 2, 3]


def test_the_masters_heartbeat_stopping_faults_the_drives_on_their_own(rig) -> None:
    peer, make = rig
    p = peer(time_scale=1.0)
    r = make(master_node_id=100, consumer_heartbeat_ms=200)
    r.connect()
    q0 = r.read_joints().joints_rad
    errors: list[BaseException] = []

    def move() -> None:
        try:
            r.move_joints(q0 + np.radians([40.0] * 6), speed_rad_s=0.2, timeout_s=30.0)
        except BaseException as exc:
            errors.append(exc)
    t = threading.Thread(target=move)
    t.start()
    wait_until(lambda: all(d.vel for d in p.drives), "every drive moving")
    r._producer_stop()                            # the master dies (its heartbeat stops)
    wait_until(lambda: len(p.events("heartbeat_event")) == 6, "a heartbeat event on every drive")
    t.join(30.0)
    assert not t.is_alive()
    assert sorted(e[1:] for e in p.events("heartbeat_event")) == [(n, 100) for n in range(1, 7)]
    wait_until(lambda: all(d.state == FAULT for d in p.drives), "every drive in Fault")
    assert all(d.get(0x603F) == 0x8130 and not d.vel for d in p.drives)
    # CiA 301 0x1029:1 = 0: a communication error takes an operational node to pre-operational
    assert all(d.nmt == NMT_PRE_OPERATIONAL for d in p.drives)
    assert len(errors) == 1 and isinstance(errors[0], DriveFaultError) and errors[0].code == 0x8130, errors


# ---- the peer's SDO server on raw frames (what the driver's canopen does not exercise) -----------
def _sdo(bus: can.BusABC, node: int, req: bytes) -> bytes:
    bus.send(can.Message(arbitration_id=0x600 + node, data=req.ljust(8, b"\0"), is_extended_id=False))
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        m = bus.recv(1.0)
        if m is not None and m.arbitration_id == 0x580 + node:
            return bytes(m.data)
    raise AssertionError("no SDO answer")


def test_the_peers_sdo_server_segmented_and_aborts(rig) -> None:
    peer, _ = rig
    p = peer()
    with can.Bus(**p.bus_kwargs) as bus:
        # segmented upload of the device name (0x1008)
        first = _sdo(bus, 2, struct.pack("<BHB", 0x40, 0x1008, 0))
        assert first[0] == 0x41
        size, got, toggle = struct.unpack_from("<I", first, 4)[0], b"", 0
        while True:
            seg = _sdo(bus, 2, bytes([0x60 | toggle << 4]))
            assert seg[0] >> 5 == 0 and (seg[0] >> 4) & 1 == toggle
            got += seg[1:8 - ((seg[0] >> 1) & 7)]
            toggle ^= 1
            if seg[0] & 1:
                break
        assert len(got) == size and got.startswith(b"peer CiA 402 drive")
        # segmented download to the label (0x2000), read back expedited-or-segmented
        text = b"joint A2 of the test arm"
        assert _sdo(bus, 2, struct.pack("<BHBI", 0x21, 0x2000, 0, len(text)))[0] == 0x60
        toggle = 0
        for k in range(0, len(text), 7):
            chunk = text[k:k + 7]
            last = k + 7 >= len(text)
            ack = _sdo(bus, 2, bytes([toggle << 4 | (7 - len(chunk)) << 1 | int(last)]) + chunk)
            assert ack[0] == 0x20 | toggle << 4
            toggle ^= 1
        assert p.drive(2).od[(0x2000, 0)].value == text.decode()
        # a repeated toggle is an abort 0x05030000
        assert _sdo(bus, 2, struct.pack("<BHBI", 0x21, 0x2000, 0, 10))[0] == 0x60
        assert _sdo(bus, 2, bytes([0x00]) + b"abcdefg")[0] == 0x20
        bad = _sdo(bus, 2, bytes([0x01]) + b"hij")
        assert bad[0] == 0x80 and struct.unpack_from("<I", bad, 4)[0] == 0x05030000

        def abort_of(req: bytes) -> int:
            a = _sdo(bus, 2, req)
            assert a[0] == 0x80, a.hex()
            return struct.unpack_from("<I", a, 4)[0]
        assert abort_of(struct.pack("<BHB", 0x40, 0x5FFF, 0)) == 0x06020000       # no such object
        assert abort_of(struct.pack("<BHB", 0x40, 0x607D, 7)) == 0x06090011       # no such sub-index
        assert abort_of(struct.pack("<BHBH", 0x2B, 0x6041, 0, 0)) == 0x06010002   # read only
        assert abort_of(struct.pack("<BHBI", 0x23, 0x6040, 0, 0)) == 0x06070012   # 4 bytes into 2
        assert abort_of(struct.pack("<BHBb", 0x2F, 0x6060, 0, 3)) == 0x06090030   # a mode not offered
        # the mapping of a valid PDO is not changed (CiA 301): PDO invalid and sub 0 = 0 first
        assert abort_of(struct.pack("<BHBB", 0x2F, 0x1A00, 0, 0)) == 0x08000022


def test_a_fault_seen_only_in_the_statusword_is_a_drive_fault(rig) -> None:
    """A drive whose EMCY is off (0x1014 bit 31, CiA 301) and whose fault reaction takes a while
    (a slow quick stop ramp 0x6085): the driver sees Fault reaction active (x0xx 1111, CiA 402)
    in the statusword, not an EMCY, and reports the drive's fault (0x603F), not "an unknown
    state"."""
    peer, make = rig
    p = peer()
    d4 = p.drive(4)
    for key, value in (((0x1014, 0), 0x80000084), ((0x6085, 0), 20_000)):
        d4.od[key].value = d4.od[key].default = value
    r = make()
    err = _fault_mid_move(p, r)
    assert (err.joint, err.code) == (4, 0x2310) and "over-current" in str(err), err
    assert "fault reaction active" in str(err) or "in fault" in str(err)
    r.close()
    wait_until(lambda: d4.state == FAULT, "drive 4 in Fault after its fault reaction")
    assert all(d.state in SAFE for d in p.drives if d.node != 4)


def test_connect_waits_for_a_drive_still_in_its_self_test(rig) -> None:
    """CiA 402: Not ready to switch on → Switch on disabled is the drive's own transition (1); a
    shutdown sent before it is not a transition. The driver waits for it (state_timeout_s)."""
    peer, make = rig
    p = peer(up=False, self_test_s=0.5)
    r = make()
    r.connect()
    assert all(d.state == ENABLED for d in p.drives)
    assert all(walk(p, d.node)[0] == (0x06, SWITCH_ON_DISABLED, READY) for d in p.drives)
