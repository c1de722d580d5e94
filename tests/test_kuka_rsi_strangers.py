"""Strangers and malformed frames on the RSI port (a LAN port: anyone on it can send).

The session is locked to the controller (the configured address, or the first peer that sends a
well-formed frame); datagrams from anyone else are dropped and counted and can never steer the
loop, make the controller's frames stale or end the session. A malformed frame of the
controller is dropped, counted and not answered; the session fails only after
``max_malformed_frames`` in a row, and then stops within the limits before sending Stop.
Faults are triggered on the controller's cycles (``ctl.wait_for``), never after a sleep.
"""

from __future__ import annotations

import os
import socket
import threading

import numpy as np
import pytest
from kuka_rsi_rig import ACCEL, DT, FAST, moved_mm, steps_and_accels
from kuka_rsi_rig import cell as _cell
from kuka_rsi_rig import offset as _offset
from kuka_rsi_rig import options as _options
from kuka_rsi_rig import rig as _rig

from robcal.drivers.kuka_rsi import KukaRsiRobot
from robcal.errors import ProtocolError
from robcal.mocks.devices.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

pytestmark = pytest.mark.timeout(60)

# well-formed frames of another "controller" with a far-future IPOC (written out here: the
# tests do not use the driver's codec)
_FUTURE = (b'<Rob Type="KUKA"><RIst X="1.0" Y="2.0" Z="3.0" A="0.0" B="0.0" C="0.0"/>'
           b'<AIPos A1="0" A2="0" A3="0" A4="0" A5="0" A6="0"/><Delay D="0"/>'
           b'<IPOC>999999999999</IPOC></Rob>')
_ENTITY = b'<!DOCTYPE Rob [<!ENTITY a "aaaaaaaaaa">]><Rob Type="KUKA"><X>&a;</X><IPOC>1</IPOC></Rob>'


class Stranger:
    """Another program on the RSI network: sends from its own port, counts any answer."""

    def __init__(self, to: tuple[str, int]):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.to = to
        self.sent = 0
        self.answers = 0

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.to)
        self.sent += 1
        try:
            while True:
                self.sock.recv(65536)
                self.answers += 1
        except BlockingIOError:
            pass

    def volley(self) -> None:
        """One of each: a far-future frame, random bytes, an entity declaration."""
        self.send(_FUTURE)
        self.send(os.urandom(64))
        self.send(_ENTITY)

    def close(self) -> None:
        self.sock.close()


def test_a_stranger_flood_never_steers_stalls_or_ends_the_session():
    r = _rig()
    stranger = Stranger(r.robot.address)
    try:
        robot, ctl = r.robot, r.ctl
        start = robot.read_pose().base_from_flange
        target = _offset(start, dx=60.0, dz=-20.0)
        errors: list[Exception] = []
        done = threading.Event()

        def move():
            try:
                robot.move_linear(target, speed_mm_s=150.0, timeout_s=20)
            except Exception as exc:
                errors.append(exc)
            done.set()

        t = threading.Thread(target=move)
        t.start()
        while not done.is_set():  # a volley every controller cycle, the whole move long
            stranger.volley()
            if not ctl.wait_cycles(1, timeout=5):
                break
        t.join(20)
        assert not errors, errors
        reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
        assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
        steps, _acc, _late = steps_and_accels(ctl)
        assert steps.max() <= 150.0 * DT * (1 + 1e-6) + 1e-5
        assert ctl.wait_cycles(5)
        s = robot.stats()
        assert stranger.sent >= 30 and s.strangers == stranger.sent
        assert s.malformed_frames == 0  # a stranger's garbage is a stranger's, not the controller's
        assert stranger.answers == 0
        assert ctl.state == "running" and robot.status().ok
        robot.move_linear(start, speed_mm_s=150.0, timeout_s=20)  # the session goes on
    finally:
        stranger.close()
        r.close()


def test_the_configured_controller_address_wins_over_an_earlier_stranger():
    cell = _cell()
    cfg = RsiControllerConfig(**FAST)
    probe = KukaRsiController(cell, ("127.0.0.1", 9), config=cfg)
    ctl_addr = probe.address  # the controller's own port, known before it sends
    robot = KukaRsiRobot(_options(controller=f"{ctl_addr[0]}:{ctl_addr[1]}"))
    stranger = Stranger(robot.bind())
    probe.send_to = robot.address
    errors: list[Exception] = []

    def connect():
        try:
            robot.connect()
        except Exception as exc:
            errors.append(exc)

    t = threading.Thread(target=connect)
    t.start()
    try:
        assert robot._ready.wait(20)
        for _ in range(20):  # the stranger is first; a first-peer lock would take it
            stranger.send(_FUTURE)
        probe.start()
        t.join(30)
        assert not errors, errors
        assert robot.identity["peer"] == f"{ctl_addr[0]}:{ctl_addr[1]}"
        assert probe.wait_cycles(5)
        assert robot.stats().strangers == 20 and stranger.answers == 0
        start = robot.read_pose().base_from_flange
        robot.move_linear(_offset(start, dy=5.0), speed_mm_s=100.0, timeout_s=20)
    finally:
        robot.close()
        probe.close()
        stranger.close()


@pytest.mark.parametrize("variant", [None, "attr", "entity", "missing_ipoc"])
def test_one_malformed_frame_is_dropped_counted_and_not_answered(variant):
    r = _rig()
    try:
        robot, ctl = r.robot, r.ctl
        start = robot.read_pose().base_from_flange
        target = _offset(start, dx=40.0)
        errors: list[Exception] = []
        t = threading.Thread(target=lambda: _move(robot, target, 100.0, errors))
        t.start()
        assert ctl.wait_for(moved_mm(ctl, 0, 5.0))
        if variant == "missing_ipoc":
            r.cell.faults.inject("robot", "missing_ipoc")
        else:
            r.cell.faults.inject("robot", "malformed", **({"variant": variant} if variant else {}))
        t.join(20)
        assert not errors, errors  # the move went on
        reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
        assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
        s = robot.stats()
        assert s.malformed_frames == 1
        assert ctl.late_total >= 1  # not answered: the controller counted that cycle late
        steps, _acc, _late = steps_and_accels(ctl)
        assert steps.max() <= 100.0 * DT * (1 + 1e-6) + 1e-5
        assert ctl.state == "running"
        assert robot.link_stats()["malformed_frames"] == 1
    finally:
        r.close()


def _move(robot, target, speed, errors):
    try:
        robot.move_linear(target, speed_mm_s=speed, timeout_s=20)
    except Exception as exc:
        errors.append(exc)


def test_malformed_frames_below_the_threshold_do_not_end_the_session():
    r = _rig(opts=_options(max_malformed_frames=4))
    try:
        robot, ctl = r.robot, r.ctl
        start = robot.read_pose().base_from_flange
        target = _offset(start, dy=40.0)
        errors: list[Exception] = []
        t = threading.Thread(target=lambda: _move(robot, target, 100.0, errors))
        t.start()
        assert ctl.wait_for(moved_mm(ctl, 1, 5.0))
        r.cell.faults.inject("robot", "malformed", count=3)  # three frames in a row
        t.join(20)
        assert not errors, errors
        assert robot.stats().malformed_frames == 3
        assert ctl.state == "running" and robot.status().ok
    finally:
        r.close()


def test_malformed_frames_at_the_threshold_stop_within_the_limits_then_send_stop():
    r = _rig(opts=_options(max_malformed_frames=4))
    try:
        robot, ctl = r.robot, r.ctl
        start = robot.read_pose().base_from_flange
        speed = 200.0
        errors: list[Exception] = []
        t = threading.Thread(target=lambda: _move(robot, _offset(start, dx=150.0), speed, errors))
        t.start()
        assert ctl.wait_for(moved_mm(ctl, 0, 30.0))  # at full speed
        r.cell.faults.inject("robot", "malformed", count=4)
        t.join(20)
        assert errors and isinstance(errors[0], ProtocolError)
        assert "4 malformed RSI frames in a row" in str(errors[0])
        assert ctl.wait_done(5.0) == "finished"  # Stop, after the arm came to rest
        assert "gear torque" not in ctl.error_text
        steps, acc, _late = steps_and_accels(ctl)
        assert steps.max() <= speed * DT * (1 + 1e-6) + 1e-5
        assert acc.max() <= ACCEL * 1.2
        rows, _ = ctl.commanded()
        assert np.abs(rows[-1, 0]) < 150.0 - 1.0  # it stopped short, at rest
        assert np.array_equal(rows[-2], rows[-1]) and np.abs(rows[-3] - rows[-1]).max() < 0.01
    finally:
        r.close()
