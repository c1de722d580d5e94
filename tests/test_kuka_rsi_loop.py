"""KUKA RSI driver against the mock controller over loopback UDP (port 0 everywhere)."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from robcal.drivers.kuka_rsi import KukaRsiOptions, KukaRsiRobot
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import ProtocolError, RobotFaultError, SafetyError
from robcal.geometry import Pose
from robcal.mocks.cell import Cell
from robcal.mocks.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

pytestmark = pytest.mark.timeout(30)


START_DEG = (10.0, -80.0, 100.0, 5.0, 40.0, -10.0)  # away from the wrist singularity (A5 = 0)


def _cell():
    """The simulated cell (KR 16-2), its arm at a well-conditioned start pose."""
    cell = Cell.default(seed=0)
    cell.robot.set_joints(np.radians(START_DEG))
    return cell


# ---- fixtures -------------------------------------------------------------------------------
FAST = {"cycle_ms": 12, "time_scale": 3.0}  # robot time 3x wall: a frame every 4 ms, IPOC += 12


def _options(**kw):
    base = dict(host="127.0.0.1", port=0, connect_timeout_s=5.0, receive_timeout_s=0.3,
                accel_mm_s2=2000.0, jerk_mm_s3=20000.0, angular_speed_deg_s=30.0,
                angular_accel_deg_s2=300.0, angular_jerk_deg_s3=3000.0)
    base.update(kw)
    return KukaRsiOptions(**base)


class Rig:
    def __init__(self, cell, robot, ctl):
        self.cell, self.robot, self.ctl = cell, robot, ctl


def _rig(cell=None, *, opts=None, cfg=None, record=True, envelope=None):
    cell = cell or _cell()
    robot = KukaRsiRobot(opts or _options(), envelope=envelope)
    host, port = robot.bind()
    ctl = KukaRsiController(cell, (host, port), config=cfg or RsiControllerConfig(**FAST),
                            record=record)
    ctl.start()
    try:
        robot.connect()
    except BaseException:
        ctl.close()
        robot.close()
        raise
    return Rig(cell, robot, ctl)


@pytest.fixture
def rig():
    r = _rig()
    yield r
    r.robot.close()
    r.ctl.close()


def _offset(pose: Pose, dx=0.0, dy=0.0, dz=0.0, da=0.0, db=0.0, dc=0.0) -> Pose:
    x, y, z, a, b, c = pose.to_kuka()
    return Pose.from_kuka(x + dx, y + dy, z + dz, a + da, b + db, c + dc)


# ---- tests ------------------------------------------------------------------------------------
def test_connect_reports_start_pose_and_cycle(rig):
    ident = rig.robot.connect()
    assert ident["cycle_ms"] == "12" and ident["ipoc_step"] == "12"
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
    robot.move_linear(target, speed_mm_s=speed, timeout_s=10)
    reached = robot.wait_settled(timeout_s=5, dwell_s=0.05, n_avg=3, poll_s=0.01).base_from_flange
    assert np.abs(reached.translation_mm - target.translation_mm).max() < 2e-4 * 2
    assert np.allclose(reached.rotation, target.rotation, atol=1e-5)
    # the mock saw a smooth stream: no correction step above the speed limits
    recs = [h for h in rig.ctl.history if h.accepted and h.rkorr is not None]
    rk = np.array([h.rkorr for h in recs])
    dt = 0.012
    steps = np.linalg.norm(np.diff(rk[:, :3], axis=0), axis=1)
    assert steps.max() <= speed * dt * (1 + 1e-6) + 1e-5
    assert np.abs(np.diff(rk[:, 3:], axis=0)).max() <= 30.0 * dt * 1.01 + 1e-5
    assert np.abs(rk[-1, :3] - (target.translation_mm - start.translation_mm)).max() < 1e-5
    stats = robot.stats()
    assert stats.cycles > 10 and stats.latency_ms["p50"] < 4.0
    assert rig.ctl.state == "running"


def test_safety_error_before_anything_is_sent(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    n_before = len([h for h in rig.ctl.history if h.rkorr and any(h.rkorr)])
    robot.envelope = SafetyEnvelope(box_min_mm=(-5000, -5000, -5000), box_max_mm=(5000, 5000, 5000))
    with pytest.raises(SafetyError):
        robot.move_linear(_offset(start, dx=10000.0), speed_mm_s=100.0)
    with pytest.raises(SafetyError):  # beyond the RSI correction limit (500 mm)
        robot.move_linear(_offset(start, dx=600.0), speed_mm_s=100.0)
    with pytest.raises(SafetyError):  # too fast
        robot.move_linear(_offset(start, dx=1.0), speed_mm_s=1e6)
    time.sleep(0.05)
    assert len([h for h in rig.ctl.history if h.rkorr and any(h.rkorr)]) == n_before
    assert robot.correction() == (0.0,) * 6


def test_close_sends_stop_and_controller_finishes():
    r = _rig()
    try:
        start = r.robot.read_pose().base_from_flange
        r.robot.move_linear(_offset(start, dz=5.0), speed_mm_s=100.0)
        r.robot.close()
        assert r.ctl.wait_done(2.0) == "finished"
        assert any(h.stop for h in r.ctl.history)
    finally:
        r.robot.close()
        r.ctl.close()


def test_malformed_frame_is_a_protocol_error_and_the_robot_stops(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    rig.cell.faults.inject("robot", "malformed")
    with pytest.raises(ProtocolError):
        robot.move_linear(_offset(start, dx=30.0), speed_mm_s=50.0, timeout_s=10)
    assert rig.ctl.wait_done(3.0) == "finished"  # the driver ramped down and sent Stop
    q1 = rig.cell.robot.joints_rad
    time.sleep(0.05)
    assert np.array_equal(q1, rig.cell.robot.joints_rad)
    with pytest.raises(RobotFaultError):
        robot.move_linear(start, speed_mm_s=50.0)


def test_controller_stop_mid_move_is_a_robot_fault(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    timer = threading.Timer(0.1, lambda: rig.cell.faults.inject("robot", "controller_stop"))
    timer.start()
    try:
        with pytest.raises(RobotFaultError, match="stopped RSI"):
            robot.move_linear(_offset(start, dy=40.0), speed_mm_s=100.0, timeout_s=10)
    finally:
        timer.cancel()
    assert rig.ctl.state == "error"
    assert not robot.status().enabled


@pytest.mark.parametrize("kind", ["drop", "delay", "duplicate", "reorder"])
def test_isolated_network_faults_are_absorbed_and_counted(rig, kind):
    """One lost/late/duplicated/reordered frame: HOLDON holds the correction for that cycle, the
    move still lands, and the statistics show it."""
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    target = _offset(start, dx=15.0)
    timer = threading.Timer(0.05, lambda: rig.cell.faults.inject("robot", kind, count=2))
    timer.start()
    try:
        robot.move_linear(target, speed_mm_s=100.0, timeout_s=10)
    finally:
        timer.cancel()
    reached = robot.read_pose().base_from_flange
    assert np.abs(reached.translation_mm - target.translation_mm).max() < 5e-4
    s = robot.stats()
    if kind in ("drop", "delay", "reorder"):
        assert rig.ctl.late_total >= 1
        assert s.late_cycles >= 1 or s.missed_cycles >= 1
    else:
        assert s.stale_frames >= 1
    assert rig.ctl.state == "running"


def test_sustained_drops_trip_the_timeout_and_end_in_a_robot_fault():
    cfg = RsiControllerConfig(**FAST, timeout=10)
    r = _rig(cfg=cfg)
    try:
        start = r.robot.read_pose().base_from_flange
        timer = threading.Timer(0.05, lambda: r.cell.faults.inject("robot", "drop", count=50))
        timer.start()
        with pytest.raises(RobotFaultError):
            r.robot.move_linear(_offset(start, dx=40.0), speed_mm_s=100.0, timeout_s=10)
        timer.cancel()
        assert r.ctl.state == "error" and "late" in r.ctl.error_text
        q1 = r.cell.robot.joints_rad
        time.sleep(0.05)
        assert np.array_equal(q1, r.cell.robot.joints_rad)
    finally:
        r.robot.close()
        r.ctl.close()


def test_missing_ipoc_is_a_protocol_error(rig):
    start = rig.robot.read_pose().base_from_flange
    rig.cell.faults.inject("robot", "missing_ipoc")
    with pytest.raises(ProtocolError, match="IPOC"):
        rig.robot.move_linear(_offset(start, dx=10.0), speed_mm_s=50.0, timeout_s=10)
    assert rig.ctl.wait_done(3.0) == "finished"


def test_malformed_attribute_with_ipoc_is_a_protocol_error(rig):
    start = rig.robot.read_pose().base_from_flange
    rig.cell.faults.inject("robot", "malformed", variant="attr")
    with pytest.raises(ProtocolError):
        rig.robot.move_linear(_offset(start, dx=10.0), speed_mm_s=50.0, timeout_s=10)
    assert rig.ctl.wait_done(3.0) == "finished"


def test_wrong_sen_type_is_never_accepted_and_rsi_stops():
    cfg = RsiControllerConfig(**FAST, timeout=20, count_late_before_first_reply=True)
    cell = _cell()
    robot = KukaRsiRobot(_options(sen_type="Wrong"))
    ctl = KukaRsiController(cell, robot.bind(), config=cfg)
    ctl.start()
    try:
        with pytest.raises(RobotFaultError, match="stopped RSI"):
            robot.connect()  # may already see RSI stop when the machine is busy
            deadline = time.monotonic() + 5
            while time.monotonic() < deadline:
                robot.status()
                time.sleep(0.02)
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
        # (a late cycle of a busy machine has the same effect as the injected drop)
        timer = threading.Timer(0.1, lambda: r.cell.faults.inject("robot", "drop"))
        timer.start()
        with pytest.raises(RobotFaultError):
            r.robot.move_linear(_offset(start, dx=60.0), speed_mm_s=100.0, timeout_s=10)
        timer.cancel()
        assert r.ctl.wait_done(2.0) == "error"
        assert "gear torque" in r.ctl.error_text
    finally:
        r.robot.close()
        r.ctl.close()


def test_poscorr_clamps_and_poscorrmon_stops():
    cfg = RsiControllerConfig(**FAST, poscorr_limit_mm=5.0, poscorrmon_max_trans_mm=6.0)
    r = _rig(cfg=cfg, opts=_options(corr_limit_mm=10.0, arrive_tol_mm=0.01))
    try:
        start = r.robot.read_pose().base_from_flange
        # 5.5 mm: clamped at 5 mm, the driver times out waiting for arrival
        from robcal.errors import DeviceTimeoutError

        with pytest.raises(DeviceTimeoutError, match="clamped"):
            r.robot.move_linear(_offset(start, dx=5.5), speed_mm_s=100.0, timeout_s=1.0)
        got = r.robot.read_pose().base_from_flange.translation_mm - start.translation_mm
        assert abs(got[0] - 5.0) < 1e-3 and r.ctl.clamped > 0
        with pytest.raises(RobotFaultError):
            r.robot.move_linear(_offset(start, dx=8.0), speed_mm_s=100.0, timeout_s=5.0)
        assert r.ctl.state == "error" and "POSCORRMON" in r.ctl.error_text
    finally:
        r.robot.close()
        r.ctl.close()


def test_stop_mid_move_ramps_down_without_a_jump(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    errors = []

    def mover():
        try:
            robot.move_linear(_offset(start, dx=100.0), speed_mm_s=200.0, timeout_s=10)
        except RobotFaultError as exc:
            errors.append(exc)

    t = threading.Thread(target=mover)
    t.start()
    time.sleep(0.15)
    robot.stop()
    t.join(5)
    assert errors and "stopped before" in str(errors[0])
    x = robot.read_pose().base_from_flange.translation_mm[0] - start.translation_mm[0]
    assert 1.0 < x < 99.0
    rk = np.array([h.rkorr for h in rig.ctl.history if h.accepted and h.rkorr is not None])
    steps = np.linalg.norm(np.diff(rk[:, :3], axis=0), axis=1)
    assert steps.max() <= 200.0 * 0.012 * (1 + 1e-6) + 1e-5
    acc = np.abs(np.diff(rk[:, 0], 2)) / 0.012**2
    assert acc.max() < 2000.0 * 1.6  # the ramp peaks at 1.5 × accel
    assert rig.ctl.state == "running"
    # the robot can move again after a stop
    robot.move_linear(start, speed_mm_s=200.0, timeout_s=10)


def test_wait_settled_after_move(rig):
    robot = rig.robot
    start = robot.read_pose().base_from_flange
    target = _offset(start, dx=-5.0, dz=5.0)
    robot.move_linear(target, speed_mm_s=100.0, timeout_s=10)
    s = robot.wait_settled(timeout_s=5, dwell_s=0.1, n_avg=5, poll_s=0.01)
    assert np.abs(s.base_from_flange.translation_mm - target.translation_mm).max() < 5e-4
    assert s.pose_spread_mm < 1e-3


def test_joint_mode_moves_by_akorr():
    r = _rig(opts=_options(correction="joint"))
    try:
        q0 = r.robot.read_joints().joints_rad
        target = q0 + np.radians([5.0, -3.0, 2.0, 4.0, -2.0, 6.0])
        r.robot.move_joints(target, speed_rad_s=0.4, timeout_s=10)
        q = r.robot.wait_settled(timeout_s=5, dwell_s=0.05, n_avg=3, poll_s=0.01).joints_rad
        assert np.abs(np.degrees(q - target)).max() < 2e-4
        with pytest.raises(SafetyError):
            r.robot.move_joints(q0 + np.radians([100.0, 0, 0, 0, 0, 0]), speed_rad_s=0.4)
        assert not r.robot.capabilities.cartesian_moves
    finally:
        r.robot.close()
        r.ctl.close()


def test_rsi2_ipoc_plus_one_and_4ms_real_time():
    cfg = RsiControllerConfig(cycle_ms=4, time_scale=1.0, ipoc_step=1)
    r = _rig(cfg=cfg, opts=_options(cycle_ms=4.0))
    try:
        assert r.robot.connect()["ipoc_step"] == "1"
        start = r.robot.read_pose().base_from_flange
        r.robot.move_linear(_offset(start, dz=3.0), speed_mm_s=100.0, timeout_s=10)
        assert r.robot.stats().cycle_ms == 4.0
    finally:
        r.robot.close()
        r.ctl.close()


def test_from_options_rejects_unknown_keys_and_bad_types():
    from robcal.drivers.registry import open_robot
    from robcal.errors import ConfigError

    robot = open_robot("kuka-rsi", {"listen": "127.0.0.1:0", "sen_type": "KROSHU", "cycle_ms": 4})
    assert robot.options.port == 0 and robot.options.sen_type == "KROSHU"
    with pytest.raises(ConfigError, match=r"\[robot\].*'speed'"):
        open_robot("kuka-rsi", {"speed": 3})
    with pytest.raises(ConfigError, match="receive_timeout_s"):
        KukaRsiRobot.from_options({"receive_timeout_s": "x"}, where="[robot]")
    with pytest.raises(ConfigError, match="correction"):
        KukaRsiRobot.from_options({"correction": "both"})


# ---- command line -------------------------------------------------------------------------
def _free_udp_port() -> int:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_cli_robot_move_json(capsys):
    import json

    from robcal.cli import main

    cell = _cell()
    port = _free_udp_port()
    x, y, z, a, b, c = cell.robot.flange_nominal().to_kuka()
    ctl = KukaRsiController(cell, ("127.0.0.1", port), config=RsiControllerConfig(**FAST))
    ctl.start()
    try:
        rc = main(["robot", "move", "--driver", "kuka-rsi", "--listen", f"127.0.0.1:{port}",
                   "--pose", f"{x + 10},{y - 5},{z + 3},{a},{b},{c}", "--speed", "150",
                   "--connect-timeout", "5", "--option", "receive_timeout_s=0.3", "--json"])
    finally:
        ctl.close()
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out["pose"][0] - (x + 10)) < 2e-4 and abs(out["pose"][1] - (y - 5)) < 2e-4
    # in-process (mock and driver share the GIL) on a busy CI machine a late cycle can happen
    assert 0 <= out["late_cycles"] < 10 and set(out["latency_ms"]) >= {"p50", "p99", "p99.9", "max"}
    assert ctl.state == "finished"


def test_cli_robot_move_fault_exits_nonzero(capsys):
    from robcal.cli import main

    rc = main(["robot", "move", "--listen", f"127.0.0.1:{_free_udp_port()}", "--pose", "1,2,3,0,0,0",
               "--connect-timeout", "0.3"])
    assert rc != 0 and "no RSI frame" in capsys.readouterr().err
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
