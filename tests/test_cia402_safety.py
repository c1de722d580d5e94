"""Issue 21 for the cia402-can back-end: its fault paths leave the drives stopped and tell the
truth. close() after a fault leaves every drive it can reach halted, disabled and NMT
pre-operational; each drive consumes the master's heartbeat (0x1016) and faults on its own
when it stops; the settle tolerance of ``robcal robot move`` follows the declared resolution
(tests/test_settle_tolerance.py); a device fault exits 3."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest
from waiting import DEADLINE_S, wait_until

from robcal.cli import main
from robcal.drivers.cia402_can.driver import Cia402Robot, DriveFaultError, HeartbeatLostError
from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.can.cia402_arm import Cia402ArmMock, axes_from

_channels = itertools.count()
CPR = [2.0**20] * 6
SAFE = ("switch_on_disabled", "ready_to_switch_on")


def options(channel: str, **extra) -> dict:
    return {"interface": "virtual", "channel": channel, "model": "kr16_2", "counts_per_rev": CPR,
            "heartbeat_ms": 20, **extra}



@pytest.fixture
def rig():
    cell = Cell.default(seed=0, robot="kr16_2")
    cell.clock.time_scale = 20.0
    channel = f"safe{next(_channels)}-{time.monotonic_ns()}"
    mock = Cia402ArmMock(cell, axes_from({}, {}, 6, "t"),
                         {"interface": "virtual", "channel": channel}).start()
    robots: list[Cia402Robot] = []

    def make(**extra) -> Cia402Robot:
        r = open_robot("cia402-can", options(channel, **extra),
                       envelope=SafetyEnvelope(max_joint_speed_rad_s=1.0))
        robots.append(r)
        return r
    try:
        yield cell, mock, make, channel
    finally:
        for r in robots:
            r.close()
        mock.stop()


def test_close_after_a_drive_fault_leaves_every_drive_disabled_and_pre_operational(rig) -> None:
    cell, mock, make, _ = rig
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    cell.faults.inject("robot", "drive_fault", joint=4, code=0x2310, when="moving")
    with pytest.raises(DriveFaultError):
        r.move_joints(q0 + np.radians([30.0] * 6), speed_rad_s=0.5)
    r.close()                                    # does not raise over the fault
    healthy = [d for i, d in enumerate(mock.drives) if i != 3]
    assert all(d.state in SAFE for d in healthy), [d.state for d in mock.drives]
    assert mock.drives[3].state == "fault"       # a faulted drive keeps its fault (no reset on close)
    wait_until(lambda: all(d.node.nmt.state == "PRE-OPERATIONAL" for d in mock.drives),
               "every drive NMT pre-operational")
    assert not any(d.moving for d in mock.drives)


def test_close_after_a_lost_drive_makes_the_others_safe_and_records_the_unreachable_one(rig) -> None:
    cell, mock, make, _ = rig
    r = make()
    r.connect()
    q0 = r.read_joints().joints_rad
    cell.faults.inject("robot", "heartbeat_lost", joint=2, when="moving")
    with pytest.raises(HeartbeatLostError):
        r.move_joints(q0 + np.radians([40.0, 0, 0, 40.0, 0, 40.0]), speed_rad_s=0.3, timeout_s=20.0)
    r.close()
    others = [d for i, d in enumerate(mock.drives) if i != 1]
    assert all(d.state in SAFE for d in others), [d.state for d in mock.drives]
    wait_until(lambda: all(d.node.nmt.state == "PRE-OPERATIONAL" for d in others))
    assert any("A2 (node 2)" in line for line in r.close_report), r.close_report


def test_the_drives_consume_the_masters_heartbeat_and_fault_when_it_stops(rig) -> None:
    cell, mock, make, _ = rig
    r = make(master_node_id=100, consumer_heartbeat_ms=200)
    ident = r.connect()
    assert ident["heartbeat_consumer"] == "1,2,3,4,5,6"
    assert [d.raw(0x1016, 1) for d in mock.drives] == [(100 << 16) | 200] * 6
    q0 = r.read_joints().joints_rad
    cell.clock.time_scale = 1.0                   # real time: the move lasts seconds, the master dies in it
    errors: list[BaseException] = []

    def move() -> None:
        try:
            r.move_joints(q0 + np.radians([40.0] * 6), speed_rad_s=0.2, timeout_s=30.0)
        except BaseException as exc:
            errors.append(exc)
    t = threading.Thread(target=move)
    t.start()
    wait_until(lambda: all(d.moving for d in mock.drives))
    r._producer_stop()                            # the master dies (its heartbeat stops)
    assert all(d.consumer_timeout.wait(DEADLINE_S) for d in mock.drives)
    t.join(DEADLINE_S)
    assert not t.is_alive()
    assert all(d.state == "fault" and d.error_code == 0x8130 for d in mock.drives), \
        [(d.state, hex(d.error_code)) for d in mock.drives]
    assert not any(d.moving for d in mock.drives)
    assert len(errors) == 1 and isinstance(errors[0], DriveFaultError) and errors[0].code == 0x8130


def test_a_clean_close_turns_the_consumer_off_before_the_master_stops(rig) -> None:
    _, mock, make, _ = rig
    r = make(consumer_heartbeat_ms=200)
    r.connect()
    r.close()
    assert [d.raw(0x1016, 1) for d in mock.drives] == [0] * 6
    assert all(d.state in SAFE for d in mock.drives)


def _cli_options(channel: str) -> list[str]:
    out = []
    for k, v in options(channel).items():
        out += ["--option", f"{k}={v}" if not isinstance(v, list) else f"{k}={v!r}".replace(" ", "")]
    return out


def test_robot_move_against_a_faulting_drive_exits_3(rig, capsys) -> None:
    cell, _, _, channel = rig
    cell.faults.inject("robot", "drive_fault", joint=3, code=0x2310, when="moving")
    x, y, z, a, b, c = cell.robot.flange_nominal().to_kuka()
    rc = main(["robot", "move", "--driver", "cia402-can", *_cli_options(channel),
               "--pose", f"{x + 40},{y},{z},{a},{b},{c}", "--speed", "100"])
    err = capsys.readouterr().err
    assert rc == 3, err
    assert "over-current" in err and "Traceback" not in err


def test_bad_input_to_robot_move_still_exits_2(capsys) -> None:
    rc = main(["robot", "move", "--driver", "cia402-can", "--option", "bogus=1", "--pose", "1,2,3,0,0,0"])
    assert rc == 2 and "bogus" in capsys.readouterr().err
