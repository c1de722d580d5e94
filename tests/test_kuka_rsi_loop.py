"""KUKA RSI driver against the mock controller over loopback UDP (port 0 everywhere).

Faults are triggered at a point of the motion the controller has reached (``ctl.wait_for``),
not after a wall-clock delay; smoothness is judged on what the controller applied each cycle.
"""

from __future__ import annotations

import logging
import math
import re
import threading

import numpy as np
import pytest
from kuka_rsi_rig import ACCEL, DT, FAST, moved_mm, steps_and_accels
from kuka_rsi_rig import cell as _cell
from kuka_rsi_rig import offset as _offset
from kuka_rsi_rig import options as _options
from kuka_rsi_rig import rig as _rig

from robcal.drivers.kuka_rsi import KukaRsiRobot
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import DeviceTimeoutError, RobotFaultError, SafetyError
from robcal.mocks.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def rig():
    r = _rig()
    yield r
    r.close()


def _mover(robot, target, speed, errors, timeout_s=20):
    def run():
        try:
            robot.move_linear(target, speed_mm_s=speed, timeout_s=timeout_s)
        except Exception as exc:  # collected for the test to assert on
            errors.append(exc)
    t = threading.Thread(target=run)
    t.start()
    return t


# ---- tests ------------------------------------------------------------------------------------
def test_connect_reports_start_pose_and_cycle(rig):
    ident = rig.robot.connect()
    assert ident["cycle_ms"] == "12" and ident["ipoc_step"] == "12"
    assert ident["peer"] == "{}:{}".format(*rig.ctl.address)
    p = rig.robot.read_pose().base_from_flange
    truth = rig.cell.robot.flange_nominal()
    assert np.allclose(p.translation_mm, truth.translation_mm, atol=2e-4)
    q = rig.robot.read_joints().joints_rad
    assert np.allclose(q, rig.cell.robot.joints_rad, atol=math.radians(2e-4))
    st = rig.robot.status()
    assert st.enabled and not st.moving and not st.error


def test_move_linear_lands_within_resolution_and_respects_step_limits(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    target = _offset(start, 20.0, -10.0, 15.0, 2.0, -1.5, 1.0)
    speed = 200.0
    robot.move_linear(target, speed_mm_s=speed, timeout_s=20)
    reached = robot.wait_settled(timeout_s=5, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
    assert np.abs(reached.translation_mm - target.translation_mm).max() < 2e-4 * 2
    assert np.allclose(reached.rotation, target.rotation, atol=1e-5)
    # what the controller applied: no step above the speed limits, late cycles included
    rows, _ = rig.ctl.commanded()
    steps = np.linalg.norm(np.diff(rows[:, :3], axis=0), axis=1)
    assert steps.max() <= speed * DT * (1 + 1e-6) + 1e-5
    assert np.abs(np.diff(rows[:, 3:], axis=0)).max() <= 30.0 * DT * 1.01 + 1e-5
    assert np.abs(rows[-1, :3] - (target.translation_mm - start.translation_mm)).max() < 1e-5
    stats = robot.stats()
    assert stats.cycles > 10 and stats.strangers == 0 and stats.malformed_frames == 0
    assert rig.ctl.state == "running"


def test_the_loop_runs_in_its_own_process(rig):
    import os

    proc = rig.robot._proc
    assert proc is not None and proc.poll() is None and proc.pid != os.getpid()


def test_safety_error_before_anything_is_sent(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    robot.envelope = SafetyEnvelope(box_min_mm=(-5000, -5000, -5000), box_max_mm=(5000, 5000, 5000))
    with pytest.raises(SafetyError):
        robot.move_linear(_offset(start, dx=10000.0), speed_mm_s=100.0)
    with pytest.raises(SafetyError):  # beyond the RSI correction limit (500 mm)
        robot.move_linear(_offset(start, dx=600.0), speed_mm_s=100.0)
    with pytest.raises(SafetyError):  # too fast
        robot.move_linear(_offset(start, dx=1.0), speed_mm_s=1e6)
    assert rig.ctl.wait_cycles(10)
    assert all(not any(h.rkorr) for h in rig.ctl.history if h.rkorr is not None)
    assert robot.correction() == (0.0,) * 6


def test_close_sends_stop_and_controller_finishes():
    r = _rig()
    try:
        start = r.robot.read_pose().base_from_flange
        r.robot.move_linear(_offset(start, dz=5.0), speed_mm_s=100.0)
        r.robot.close()
        assert r.ctl.wait_done(5.0) == "finished"
        assert any(h.stop for h in r.ctl.history)
    finally:
        r.close()


def test_controller_stop_mid_move_is_a_robot_fault(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    errors: list[Exception] = []
    t = _mover(robot, _offset(start, dy=40.0), 100.0, errors)
    assert rig.ctl.wait_for(moved_mm(rig.ctl, 1, 5.0))
    rig.cell.faults.inject("robot", "controller_stop")
    t.join(20)
    assert errors and isinstance(errors[0], RobotFaultError) and "stopped RSI" in str(errors[0])
    assert rig.ctl.state == "error"
    assert not robot.status().enabled


@pytest.mark.parametrize("kind", ["drop", "delay", "duplicate", "reorder", "lose_reply"])
def test_isolated_network_faults_are_absorbed_and_counted(rig, kind):
    """Lost/late/duplicated/reordered frames and lost replies mid-move: the controller holds
    the correction for that cycle, the rest of the move is re-planned from there (never a
    step above speed × cycle), the move lands, and the statistics show it."""
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    target = _offset(start, dx=40.0)
    errors: list[Exception] = []
    t = _mover(robot, target, 100.0, errors)
    assert rig.ctl.wait_for(moved_mm(rig.ctl, 0, 5.0))
    rig.cell.faults.inject("robot", kind, count=2)
    t.join(20)
    assert not errors, errors
    reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
    assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
    steps, _acc, late = steps_and_accels(rig.ctl)
    assert steps.max() <= 100.0 * DT * (1 + 1e-6) + 1e-5
    s = robot.stats()
    if kind in ("drop", "delay", "reorder", "lose_reply"):
        assert rig.ctl.late_total >= 1 and late >= 1
        assert s.late_cycles >= 1 or s.missed_cycles >= 1
    else:
        assert s.stale_frames >= 1
    assert rig.ctl.state == "running"


def test_a_late_reply_is_replanned_from_the_held_sample_not_a_double_step():
    """The driver's reply to a cycle is lost (the controller counts it late and holds the last
    correction): the next reply continues from the held sample. Before, the driver sent the
    next planned sample, a step of twice speed × cycle, which real drives answer with 'Command
    gear torque'. Here at 400 mm/s, as in the dry-run, several times in one move."""
    rig = _rig(envelope=SafetyEnvelope(max_linear_speed_mm_s=500.0))
    try:
        robot = rig.robot
        start = robot.read_pose().base_from_flange
        target = _offset(start, dx=200.0)
        speed = 400.0
        errors: list[Exception] = []
        t = _mover(robot, target, speed, errors)
        for mm in (20.0, 60.0, 100.0, 140.0):
            assert rig.ctl.wait_for(moved_mm(rig.ctl, 0, mm)), errors
            rig.cell.faults.inject("robot", "lose_reply")
        t.join(20)
        assert not errors, errors
        steps, acc, late = steps_and_accels(rig.ctl)
        assert late >= 4
        assert steps.max() <= speed * DT * (1 + 1e-6) + 1e-5  # never a catch-up step
        assert acc.max() <= ACCEL * 1.05  # and within the acceleration limit outside the holds
        assert robot.stats().held_cycles >= 4
        assert rig.ctl.state == "running" and "gear torque" not in rig.ctl.error_text
        reached = robot.wait_settled(timeout_s=10, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
        assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
    finally:
        rig.close()


def test_sustained_drops_trip_the_timeout_and_end_in_a_robot_fault():
    cfg = RsiControllerConfig(**FAST, timeout=10)
    r = _rig(cfg=cfg)
    try:
        start = r.robot.read_pose().base_from_flange
        errors: list[Exception] = []
        t = _mover(r.robot, _offset(start, dx=40.0), 100.0, errors)
        assert r.ctl.wait_for(moved_mm(r.ctl, 0, 2.0))
        r.cell.faults.inject("robot", "drop", count=50)
        t.join(20)
        assert errors and isinstance(errors[0], RobotFaultError)
        assert r.ctl.state == "error" and "late" in r.ctl.error_text
        q1 = r.cell.robot.joints_rad
        assert r.ctl.wait_done(1.0) == "error"
        assert np.array_equal(q1, r.cell.robot.joints_rad)
    finally:
        r.close()


def test_wrong_sen_type_is_never_accepted_and_rsi_stops():
    cfg = RsiControllerConfig(**FAST, timeout=20, count_late_before_first_reply=True)
    cell = _cell()
    robot = KukaRsiRobot(_options(sen_type="Wrong"))
    ctl = KukaRsiController(cell, robot.bind(), config=cfg)
    errors: list[Exception] = []

    def connect():
        try:
            robot.connect()
        except Exception as exc:
            errors.append(exc)

    t = threading.Thread(target=connect)
    t.start()
    try:
        assert robot._ready.wait(20)  # the loop process answers from now on
        ctl.start()
        t.join(30)
        if not errors:  # connected before RSI stopped: the next call reports it
            assert ctl.wait_done(10.0) == "error"
            assert robot._over.wait(10.0)
            with pytest.raises(RobotFaultError, match="stopped RSI"):
                robot.status()
        else:
            assert isinstance(errors[0], RobotFaultError) and "stopped RSI" in str(errors[0])
        assert ctl.state == "error" and "late" in ctl.error_text
        assert ctl.wrong_sen_type >= 10 and ctl.replies_accepted == 0  # late = wrong type + unanswered
    finally:
        robot.close()
        ctl.close()


def test_holdon_zero_turns_a_lost_packet_into_a_jump_and_a_gear_torque_fault():
    """With HOLDON=0 an absolute correction falls back to 0 for a lost packet: the mock's servo
    cannot follow and raises the gear-torque fault; the driver reports a stopped robot."""
    cfg = RsiControllerConfig(**FAST, holdon_rkorr=False)
    r = _rig(cfg=cfg)
    try:
        start = r.robot.read_pose().base_from_flange
        errors: list[Exception] = []
        t = _mover(r.robot, _offset(start, dx=60.0), 100.0, errors)
        assert r.ctl.wait_for(moved_mm(r.ctl, 0, 10.0))
        r.cell.faults.inject("robot", "drop")
        t.join(20)
        assert errors and isinstance(errors[0], RobotFaultError)
        assert r.ctl.wait_done(2.0) == "error"
        assert "gear torque" in r.ctl.error_text
    finally:
        r.close()


def test_poscorr_clamps_and_poscorrmon_stops():
    cfg = RsiControllerConfig(**FAST, poscorr_limit_mm=5.0, poscorrmon_max_trans_mm=6.0)
    r = _rig(cfg=cfg, opts=_options(corr_limit_mm=10.0, arrive_tol_mm=0.01))
    try:
        start = r.robot.read_pose().base_from_flange
        # 5.5 mm: clamped at 5 mm, the driver times out waiting for arrival
        with pytest.raises(DeviceTimeoutError, match="clamped"):
            r.robot.move_linear(_offset(start, dx=5.5), speed_mm_s=100.0, timeout_s=1.5)
        got = r.robot.read_pose().base_from_flange.translation_mm - start.translation_mm
        assert abs(got[0] - 5.0) < 1e-3 and r.ctl.clamped > 0
        with pytest.raises(RobotFaultError):
            r.robot.move_linear(_offset(start, dx=8.0), speed_mm_s=100.0, timeout_s=5.0)
        assert r.ctl.state == "error" and "POSCORRMON" in r.ctl.error_text
    finally:
        r.close()


def test_stop_mid_move_ramps_down_within_the_limits(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    errors: list[Exception] = []
    t = _mover(robot, _offset(start, dx=100.0), 200.0, errors)
    assert rig.ctl.wait_for(moved_mm(rig.ctl, 0, 30.0))
    robot.stop()
    t.join(20)
    assert errors and "stopped before" in str(errors[0])
    x = robot.read_pose().base_from_flange.translation_mm[0] - start.translation_mm[0]
    assert 30.0 < x < 99.0
    steps, acc, _late = steps_and_accels(rig.ctl)
    assert steps.max() <= 200.0 * DT * (1 + 1e-6) + 1e-5
    assert acc.max() <= ACCEL * 1.2  # jerk-limited stop from the held state, within the limit
    assert rig.ctl.state == "running"
    # the robot can move again after a stop
    robot.move_linear(start, speed_mm_s=200.0, timeout_s=20)


def test_wait_settled_after_move(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    target = _offset(start, dx=-5.0, dz=5.0)
    robot.move_linear(target, speed_mm_s=100.0, timeout_s=20)
    s = robot.wait_settled(timeout_s=5, dwell_s=0.1, n_avg=5, poll_s=0.01)
    assert np.abs(s.base_from_flange.translation_mm - target.translation_mm).max() < 5e-4
    assert s.pose_spread_mm < 1e-3


def test_joint_mode_moves_by_akorr():
    r = _rig(opts=_options(correction="joint"))
    try:
        q0 = r.robot.read_joints().joints_rad
        target = q0 + np.radians([5.0, -3.0, 2.0, 4.0, -2.0, 6.0])
        r.robot.move_joints(target, speed_rad_s=0.4, timeout_s=20)
        q = r.robot.wait_settled(timeout_s=5, dwell_s=0.05, n_avg=3, poll_s=0.01).joints_rad
        assert np.abs(np.degrees(q - target)).max() < 2e-4
        with pytest.raises(SafetyError):
            r.robot.move_joints(q0 + np.radians([100.0, 0, 0, 0, 0, 0]), speed_rad_s=0.4)
        assert not r.robot.capabilities.cartesian_moves
    finally:
        r.close()


def test_rsi2_ipoc_plus_one_and_4ms_real_time():
    cfg = RsiControllerConfig(cycle_ms=4, time_scale=1.0, ipoc_step=1)
    r = _rig(cfg=cfg, opts=_options(cycle_ms=4.0))
    try:
        assert r.robot.connect()["ipoc_step"] == "1"
        start = r.robot.read_pose().base_from_flange
        r.robot.move_linear(_offset(start, dz=3.0), speed_mm_s=100.0, timeout_s=20)
        assert r.robot.stats().cycle_ms == 4.0
    finally:
        r.close()


def test_from_options_rejects_unknown_keys_and_bad_types():
    from robcal.drivers.registry import open_robot
    from robcal.errors import ConfigError

    robot = open_robot("kuka-rsi", {"listen": "127.0.0.1:0", "sen_type": "KROSHU", "cycle_ms": 4,
                                    "controller": "192.168.10.1", "max_malformed_frames": 3})
    assert robot.options.port == 0 and robot.options.sen_type == "KROSHU"
    assert robot.options.controller_address == ("192.168.10.1", None)
    with pytest.raises(ConfigError, match=r"\[robot\]\.speed: unknown option"):
        open_robot("kuka-rsi", {"speed": 3})
    with pytest.raises(ConfigError, match="receive_timeout_s"):
        KukaRsiRobot.from_options({"receive_timeout_s": "x"}, where="[robot]")
    with pytest.raises(ConfigError, match="correction"):
        KukaRsiRobot.from_options({"correction": "both"})
    with pytest.raises(ConfigError, match="controller"):
        KukaRsiRobot.from_options({"controller": "robot.local:x"})
    with pytest.raises(ConfigError, match="max_malformed_frames"):
        KukaRsiRobot.from_options({"max_malformed_frames": 0})


# ---- command line -------------------------------------------------------------------------
class _Listening(logging.Handler):
    """Catches the driver's "waiting for the controller's frames on UDP HOST:PORT" line: the
    port it bound (port 0 in the command), so the mock can be pointed there; no port probing."""

    def __init__(self) -> None:
        super().__init__()
        self.address: tuple[str, int] | None = None
        self.seen = threading.Event()

    def emit(self, record: logging.LogRecord) -> None:
        m = re.search(r"frames on UDP ([\d.]+):(\d+)", record.getMessage())
        if m and not self.seen.is_set():
            self.address = (m.group(1), int(m.group(2)))
            self.seen.set()


def test_cli_robot_move_json(capsys):
    import json

    from robcal.cli import main

    cell = _cell()
    x, y, z, a, b, c = cell.robot.flange_nominal().to_kuka()
    catcher = _Listening()
    logger = logging.getLogger("robcal.drivers.kuka_rsi.driver")
    logger.addHandler(catcher)
    old_level = logger.level
    logger.setLevel(logging.INFO)
    result: dict[str, int] = {}
    t = threading.Thread(target=lambda: result.setdefault("rc", main(
        ["robot", "move", "--driver", "kuka-rsi", "--listen", "127.0.0.1:0",
         "--pose", f"{x + 10},{y - 5},{z + 3},{a},{b},{c}", "--speed", "150",
         "--connect-timeout", "20", "--option", "receive_timeout_s=0.5", "--json"])))
    t.start()
    ctl = None
    try:
        assert catcher.seen.wait(20)
        assert catcher.address is not None
        ctl = KukaRsiController(cell, catcher.address, config=RsiControllerConfig(**FAST))
        ctl.start()
        t.join(60)
    finally:
        logger.removeHandler(catcher)
        logger.setLevel(old_level)
        if ctl is not None:
            ctl.close()
    assert result.get("rc") == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert abs(out["pose"][0] - (x + 10)) < 2e-4 and abs(out["pose"][1] - (y - 5)) < 2e-4
    assert ctl is not None and ctl.state == "finished"
    # the driver counts the growth of the controller's <Delay D>: never more than the controller
    # itself counted late
    assert isinstance(out["late_cycles"], int) and 0 <= out["late_cycles"] <= ctl.late_total
    lat = out["latency_ms"]
    assert list(lat) == ["p50", "p90", "p99", "p99.9", "max"]  # as documented (RsiStats)
    assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["p99.9"] <= lat["max"], lat


def test_cli_robot_move_fault_exits_nonzero(capsys):
    from robcal.cli import main

    rc = main(["robot", "move", "--listen", "127.0.0.1:0", "--pose", "1,2,3,0,0,0",
               "--connect-timeout", "0.3"])
    assert rc == 3 and "no RSI frame" in capsys.readouterr().err  # a device fault (README)
    rc = main(["robot", "move", "--pose", "1,2,3", "--connect-timeout", "0.3"])
    assert rc == 2 and "--pose" in capsys.readouterr().err


def test_cli_mock_kuka_rsi_runs_against_the_driver(monkeypatch, capsys):
    import json

    from robcal.cli import main
    from robcal.commands import mock_robot

    cell = _cell()
    monkeypatch.setattr(mock_robot, "load_cell", lambda path: cell)
    robot = KukaRsiRobot(_options())
    host, port = robot.bind()
    result = {}
    t = threading.Thread(target=lambda: result.setdefault("rc", main(
        ["mock", "kuka-rsi", "--send-to", f"{host}:{port}", "--cycle-ms", "12", "--time-scale", "3",
         "--duration", "10", "--json"])))
    t.start()
    try:
        with robot:
            start = robot.read_pose().base_from_flange
            robot.move_linear(_offset(start, dz=-4.0), speed_mm_s=100.0, timeout_s=10)
    finally:
        robot.close()
        t.join(10)
    assert result["rc"] == 0
    last = capsys.readouterr().out.strip().splitlines()[-1]
    assert json.loads(last)["state"] == "finished"
