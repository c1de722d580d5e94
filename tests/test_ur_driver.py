"""The ur-rtde driver against the mock UR controller (its own process, real sockets, the real
ur_rtde 1.6.5 inside the driver's worker process)."""

from __future__ import annotations

import contextlib
import re
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
from ur_harness import HAVE_UR_RTDE, MockUr, needs_ur_rtde, run_client
from waiting import wait_until

from robcal.drivers.registry import open_robot
from robcal.drivers.robot import SafetyEnvelope
from robcal.errors import (
    ConfigError,
    ConnectionLostError,
    EmergencyStopError,
    ProgramStoppedError,
    ProtectiveStopError,
    RemoteControlError,
    RobotFaultError,
    SafetyError,
)
from robcal.geometry import Pose, rotation_angle_rad
from robcal.kinematics import nominal

pytestmark = pytest.mark.timeout(180)

UR5E = nominal("ur5e")
RUNTIME_STOPPED, RUNTIME_PLAYING = 1, 2  # runtime_state as RTDE gives it (the mock's side channel too)


def test_naming_ur_rtde_without_the_package_says_what_to_do(mocker) -> None:
    import robcal.drivers.ur_rtde.driver as drv

    mocker.patch.object(drv, "find_spec", return_value=None)
    with pytest.raises(ConfigError) as err:
        open_robot("ur-rtde", {"host": "127.0.0.1"})
    assert "pip install 'robcal[ur]'" in str(err.value) and "3.11 and 3.12" in str(err.value)


def test_options_are_checked() -> None:
    with pytest.raises(ConfigError, match="option 'host' is required"):
        open_robot("ur-rtde", {})
    with pytest.raises(ConfigError, match=r"\.hots: unknown option"):
        open_robot("ur-rtde", {"host": "127.0.0.2", "hots": 1})
    with pytest.raises(ConfigError, match="tcp must be 'zero' or 'compose'"):
        open_robot("ur-rtde", {"host": "127.0.0.2", "tcp": "keep"})


@pytest.mark.parametrize("host", ["127.0.0.2:30004", "[::1]:30004", "[::1]", "ur5e:30004",
                                  "tcp://127.0.0.2", "127.0.0.2 ", ""])
def test_host_with_a_port_or_url_is_refused_naming_the_key(tmp_path: Path, host: str) -> None:
    """The driver talks to the controller's fixed ports; ``host = "127.0.0.2:30004"`` used to pass
    a dry-run unchecked (issue 22 item 17). Refused with the file, the table and the key."""
    with pytest.raises(ConfigError) as err:
        open_robot("ur-rtde", {"host": host}, where=f"{tmp_path}/cell.toml: [robot.options]")
    msg = str(err.value)
    assert msg.startswith(f"{tmp_path}/cell.toml: [robot.options]: ") and "host" in msg
    if host:
        assert "without a port" in msg and repr(host) in msg


@pytest.mark.parametrize("host", ["127.0.0.2", "::1", "fe80::1%eth0", "ur5e", "ur-5e.cell3.plant.example"])
def test_host_names_and_addresses_are_accepted(host: str) -> None:
    from robcal.drivers.ur_rtde.driver import UrRtdeOptions

    assert UrRtdeOptions(host=host).host == host


@pytest.fixture(scope="module")
def mock() -> MockUr:
    if not HAVE_UR_RTDE:
        pytest.skip("ur_rtde is not installed (the 'ur' extra)")
    with MockUr("--version", "5.11") as m:
        yield m


def _program(mock: MockUr) -> tuple[str, int]:
    st = mock.state()
    return st["program_name"], st["runtime_state"]


def _sample_after(r, t_robot_s: float):
    """The next pose sample, if the controller's clock has reached ``t_robot_s`` in it."""
    s = r.read_pose()
    return s if s.t_robot_s is not None and s.t_robot_s >= t_robot_s else None


def robot(mock: MockUr, **opts):
    env = SafetyEnvelope(box_min_mm=(-900.0, -700.0, 0.0), box_max_mm=(900.0, 700.0, 1000.0),
                         max_linear_speed_mm_s=300.0, max_joint_speed_rad_s=1.0)
    return open_robot("ur-rtde", {"host": mock.host, **opts}, envelope=env)


@needs_ur_rtde
def test_reads_are_one_sample_in_mm_with_the_controller_clock(mock: MockUr) -> None:
    with robot(mock) as r:
        ident = r.identity
        assert ident["controller"].startswith("UR 5.11") and ident["serial"] == "20185500570"
        assert "TCP offset set to zero" in ident["tcp_mode"]
        p1, q1 = r.read_pose(), r.read_joints()
        assert p1.t_robot_s is not None
        # the controller's timestamp, advancing
        wait_until(lambda: (r.read_pose().t_robot_s or 0.0) > p1.t_robot_s, "a newer controller timestamp")
        joints = np.array(mock.state()["joints"])
        assert np.allclose(q1.joints_rad, joints, atol=1e-12)
        # mm and a rotation matrix: the nominal UR5e tool0 at these joints
        fk = UR5E.fk(joints)
        assert np.allclose(p1.base_from_flange.translation_mm, fk.translation_mm, atol=1e-6)
        assert rotation_angle_rad(p1.base_from_flange.rotation.T @ fk.rotation) < 1e-9


@needs_ur_rtde
def test_moves_reach_their_targets_and_settle(mock: MockUr) -> None:
    with robot(mock) as r:
        start = r.read_pose().base_from_flange
        target = Pose(start.rotation, start.translation_mm + np.array([40.0, -25.0, 30.0]))
        t0 = mock.state()["t"]
        r.move_linear(target, speed_mm_s=150.0)
        assert mock.state()["t"] - t0 > 0.3  # 57 mm at 150 mm/s on a trapezoid, on the robot's clock
        s = r.wait_settled(dwell_s=0.1, n_avg=5, timeout_s=10)
        assert np.linalg.norm(s.base_from_flange.translation_mm - target.translation_mm) < 1e-3
        assert s.pose_spread_mm < 1e-6 and 2 <= s.n_samples <= 5
        q = r.read_joints().joints_rad.copy()
        q[5] += 0.25
        r.move_joints(q, speed_rad_s=0.8)
        assert np.allclose(r.wait_settled(dwell_s=0.05, n_avg=2).joints_rad, q, atol=1e-9)
        assert not r.status().moving


@needs_ur_rtde
def test_envelope_and_speed_are_checked_before_anything_is_sent(mock: MockUr) -> None:
    with robot(mock) as r:
        before = len(mock.state()["commands"])
        start = r.read_pose().base_from_flange
        with pytest.raises(SafetyError, match="leaves the safety box"):
            r.move_linear(Pose(start.rotation, start.translation_mm + np.array([0, 0, 800.0])), speed_mm_s=50)
        with pytest.raises(SafetyError, match="linear speed"):
            r.move_linear(Pose(start.rotation, start.translation_mm + np.array([0, 0, 10.0])), speed_mm_s=400)
        with pytest.raises(SafetyError, match="joint speed"):
            r.move_joints(r.read_joints().joints_rad, speed_rad_s=2.0)
        assert len(mock.state()["commands"]) == before  # no command reached the controller


@needs_ur_rtde
def test_tcp_offset_is_zeroed_for_the_session_and_restored(mock: MockUr) -> None:
    user_tcp = [0.0, 0.01, 0.12, 0.0, 0.0, 0.3]
    assert run_client(f"c = rtde_control.RTDEControlInterface(H)\nc.setTcp({user_tcp})\nc.stopScript()\n",
                      mock.host) == {}
    # a program of the user's runs: refused unless replacing it is allowed
    with socket.create_connection((mock.host, 30003), timeout=5) as s:
        s.sendall(b"def palletizing():\n  textmsg(\"working\")\nend\n")
    wait_until(lambda: _program(mock) == ("palletizing", RUNTIME_PLAYING), "the user's program running")
    with pytest.raises(ProgramStoppedError, match="a program is running"):
        robot(mock).connect()
    r = robot(mock, replace_running_program=True)
    with r:
        assert r.identity["tcp_user_m_rotvec"] == "[0, 0.01, 0.12, 0, 0, 0.3]"
        assert mock.state()["tcp_offset"] == [0.0] * 6
        flange = UR5E.fk(np.array(mock.state()["joints"]))
        assert np.allclose(r.read_pose().base_from_flange.translation_mm, flange.translation_mm, atol=1e-6)
    assert mock.state()["tcp_offset"] == pytest.approx(user_tcp)
    # "compose": the TCP stays as the user set it, the flange is computed
    with robot(mock, tcp="compose") as r:
        assert mock.state()["tcp_offset"] == pytest.approx(user_tcp)
        assert "computed" in r.identity["tcp_mode"]
        flange = UR5E.fk(np.array(mock.state()["joints"]))
        got = r.read_pose().base_from_flange
        assert np.allclose(got.translation_mm, flange.translation_mm, atol=1e-6)
        assert rotation_angle_rad(got.rotation.T @ flange.rotation) < 1e-9
        start = got
        target = Pose(start.rotation, start.translation_mm + np.array([0.0, 20.0, 0.0]))
        r.move_linear(target, speed_mm_s=100.0)
        settled = r.wait_settled(dwell_s=0.05, n_avg=2).base_from_flange
        assert np.linalg.norm(settled.translation_mm - target.translation_mm) < 1e-3
    assert run_client("c = rtde_control.RTDEControlInterface(H)\nc.setTcp([0.0]*6)\nc.stopScript()\n",
                      mock.host) == {}


@needs_ur_rtde
def test_stop_from_another_thread_ends_the_move(mock: MockUr) -> None:
    with robot(mock) as r:
        start = r.read_pose().base_from_flange
        target = Pose(start.rotation, start.translation_mm + np.array([0.0, 0.0, 200.0]))

        def stop_once_moving() -> None:  # an event (the arm 5 mm on its way), not a time
            wait_until(lambda: UR5E.fk(np.array(mock.state()["joints"])).translation_mm[2]
                       > start.translation_mm[2] + 5.0, "the arm on its way")
            r.stop()

        stopper = threading.Thread(target=stop_once_moving)
        stopper.start()
        try:
            with pytest.raises(RobotFaultError, match="stopped before reaching its target"):
                r.move_linear(target, speed_mm_s=50.0)
        finally:
            stopper.join()
        # the arm comes to rest (the same pose 0.1 s later on the controller's clock; on a loaded
        # machine the read may still fall in the stop's deceleration) part way to the target
        def at_rest():
            here = r.read_pose()
            assert here.t_robot_s is not None
            later = wait_until(lambda: _sample_after(r, here.t_robot_s + 0.1), "a sample 0.1 s later")
            same = np.allclose(later.base_from_flange.translation_mm, here.base_from_flange.translation_mm,
                               atol=1e-6)
            return later if same else None

        p = wait_until(at_rest, "the arm at rest after the stop").base_from_flange.translation_mm
        assert 5.0 < p[2] - start.translation_mm[2] < 199.0  # stopped part way


@needs_ur_rtde
def test_protective_stop_is_typed_and_never_unlocked_by_the_driver(mock: MockUr) -> None:
    with robot(mock) as r:
        start = r.read_pose().base_from_flange
        mock.fault("protective_stop", after_move_s=0.2)
        with pytest.raises(ProtectiveStopError, match="unlock it on the pendant"):
            r.move_linear(Pose(start.rotation, start.translation_mm + np.array([0.0, 0.0, 150.0])),
                          speed_mm_s=100)
        st = r.status()
        assert st.protective_stop and not st.ok
    with pytest.raises(ProtectiveStopError, match="protective stop"):
        robot(mock).connect()
    assert "unlock protective stop" not in mock.state()["dashboard"]
    # the operator unlocks on the pendant; then the session starts again
    assert "releasing" in run_client("d = dashboard_client.DashboardClient(H); d.connect()\n"
                                     "d.unlockProtectiveStop(); out['s'] = d.safetystatus() + ' releasing'\n",
                                     mock.host)["s"]
    with robot(mock) as r:
        assert r.status().ok


@needs_ur_rtde
def test_stalled_stream_is_detected_after_its_timeout(mock: MockUr) -> None:
    try:
        with robot(mock, stall_timeout_s=0.6) as r:
            r.read_pose()
            mock.fault("stall", duration_s=1e6)  # until cleared below
            with pytest.raises(ConnectionLostError, match="stalled") as err:
                wait_until(lambda: r.read_pose() is None, "the stall noticed")  # read_pose raises it
            # the driver's own figure: the timestamp stood still for at least stall_timeout_s
            # (how soon after that it noticed is bench/ur_rtde.py's to print)
            m = re.search(r"stayed at [0-9.]+ s for ([0-9.]+) s", str(err.value))
            assert m is not None and float(m.group(1)) >= 0.6, err.value
            with pytest.raises(ConnectionLostError):  # the driver stays faulted until reconnected
                r.read_joints()
    finally:
        assert mock.control("clear", kind="stall")["ok"]
    wait_until(lambda: not mock.state()["stalled"], "the stream flowing again")


@needs_ur_rtde
def test_dropped_connection_is_a_lost_connection(mock: MockUr) -> None:
    with robot(mock) as r:
        r.read_pose()
        mock.fault("disconnect")
        with pytest.raises(ConnectionLostError):
            wait_until(lambda: r.read_pose() is None, "the dropped connection noticed")  # read_pose raises it


@needs_ur_rtde
def test_remote_control_off_and_refused_upload_give_clear_errors() -> None:
    with MockUr("--version", "5.11", "--local-control") as m:
        with pytest.raises(RemoteControlError, match="local control: switch the pendant to remote"):
            open_robot("ur-rtde", {"host": m.host}).connect()
    with MockUr("--version", "5.11") as m:
        m.fault("refuse_script")
        # typed as the refused upload, not as the connect timeout (ConnectionLostError) expiring
        with pytest.raises(ProgramStoppedError, match="did not run ur_rtde's control script") as err:
            open_robot("ur-rtde", {"host": m.host}).connect()
        assert "Traceback" not in str(err.value)


def _free_loopback() -> str:
    for n in range(200, 250):
        host = f"127.0.0.{n}"
        with contextlib.suppress(OSError), socket.create_connection((host, 30004), timeout=0.2):
            continue
        return host
    raise AssertionError("no free loopback address")


@needs_ur_rtde
def test_no_controller_fails_fast_with_a_clear_message() -> None:
    host = _free_loopback()
    r = open_robot("ur-rtde", {"host": host})
    # fast: refused by the TCP pre-check, before any worker process or handshake
    with pytest.raises(ConnectionLostError, match=f"no UR controller at {host}: its RTDE port 30004 "
                                                  r"is not reachable \(Connection refused"):
        r.connect()
    assert r._link is None


@needs_ur_rtde
def test_a_silent_controller_costs_a_bounded_wait_and_freezes_nothing() -> None:
    """Ports that accept but never answer: ur_rtde's constructor would block forever holding the
    GIL; in the driver's worker process it blocks only the worker, which is killed."""
    host = _free_loopback()
    listeners = []
    for port in (30004, 29999, 30003):
        s = socket.socket()
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
        s.listen(4)
        listeners.append(s)
    stop = threading.Event()

    def dashboard() -> None:  # a dashboard that answers, so the wait is in the RTDE handshake
        listeners[1].settimeout(0.1)
        replies = {"PolyscopeVersion": "URSoftware 5.11.1.108318 (Mar 22 2021)", "get serial number":
                   "20185500570", "get robot model": "UR5", "is in remote control": "true",
                   "robotmode": "Robotmode: RUNNING"}
        def serve(conn: socket.socket) -> None:
            with contextlib.suppress(OSError), conn:
                conn.sendall(b"Connected: Universal Robots Dashboard Server\n")
                for line in conn.makefile("r"):
                    conn.sendall(replies.get(line.strip(), "?").encode() + b"\n")

        while not stop.is_set():
            try:
                conn, _ = listeners[1].accept()
            except (TimeoutError, OSError):
                continue
            threading.Thread(target=serve, args=(conn,), daemon=True).start()

    threading.Thread(target=dashboard, daemon=True).start()
    held: list[socket.socket] = []  # the worker's RTDE connection, never answered
    in_connect = threading.Event()
    ran_while_blocked = threading.Event()

    def rtde() -> None:
        listeners[0].settimeout(0.1)
        accepted = 0
        while not stop.is_set():
            try:
                conn, _ = listeners[0].accept()
            except (TimeoutError, OSError):
                continue
            accepted += 1
            if accepted == 1:  # the driver's TCP pre-check
                conn.close()
                continue
            held.append(conn)
            # Python ran in this process while the RTDE handshake blocks: had ur_rtde's
            # constructor run here, holding the GIL, this thread could not (an event, not a gap)
            if in_connect.is_set():
                ran_while_blocked.set()

    t = threading.Thread(target=rtde)
    t.start()
    try:
        in_connect.set()
        with pytest.raises(ConnectionLostError,
                           match="did not complete the RTDE handshake and control-script start within 5 s"):
            open_robot("ur-rtde", {"host": host, "connect_timeout_s": 5.0}).connect()
        in_connect.clear()
        assert ran_while_blocked.is_set()
        # the blocked worker was ended: its RTDE connection closes (whatever it sent first)
        assert held
        held[0].settimeout(30.0)
        while held[0].recv(4096):
            pass
    finally:
        stop.set()
        t.join()
        for s in listeners + held:
            s.close()


@needs_ur_rtde
def test_program_stopped_and_emergency_stop_are_typed() -> None:
    with MockUr("--version", "5.11") as m:
        r = open_robot("ur-rtde", {"host": m.host})
        with r:
            start = r.read_pose().base_from_flange
            m.fault("program_stop")  # the operator stops the program on the pendant
            wait_until(lambda: m.state()["runtime_state"] == RUNTIME_STOPPED, "the program stopped")
            with pytest.raises(ProgramStoppedError, match=r"control program on \S+ is STOPPED"):
                r.move_linear(Pose(start.rotation, start.translation_mm + np.array([0.0, 0.0, 20.0])),
                              speed_mm_s=50)
        with open_robot("ur-rtde", {"host": m.host}) as r:  # a new session uploads the script again
            m.fault("emergency_stop")
            wait_until(lambda: r.status().emergency_stop, "the emergency stop seen")
            assert not r.status().ok
            with pytest.raises(EmergencyStopError, match="emergency stop"):
                r.move_linear(Pose(start.rotation, start.translation_mm + np.array([0.0, 0.0, 20.0])),
                              speed_mm_s=50)
        with pytest.raises(EmergencyStopError, match="release it, power on and release the brakes"):
            open_robot("ur-rtde", {"host": m.host}).connect()
        assert not {"power on", "brake release"} & set(m.state()["dashboard"])
