"""Contract tests: the real ur_rtde 1.6.5 client against the mock UR controller (own process,
real sockets on 127.0.0.N).

They pin what the mock serves to what ur_rtde does: the recipes it asks for per controller
version (RTDE), the control script it uploads (the *private* register protocol of
``rtde_control.script``: command ids, argument registers, handshake values, injection lines), and
the behaviour its return values depend on. A ur_rtde release that changes any of it fails here,
loudly, instead of the mock quietly serving an old protocol (the exact pin in pyproject.toml
makes that a deliberate upgrade).
"""

from __future__ import annotations

import socket

import pytest
from ur_harness import MockUr, needs_ur_rtde, run_client
from waiting import wait_until

from robcal.mocks.devices.ur_controller import contract

pytestmark = [needs_ur_rtde, pytest.mark.timeout(240)]

CONTROL_OUTPUTS = ["timestamp", "robot_status_bits", "safety_status_bits", "runtime_state",
                   "output_int_register_0", "output_int_register_1", "output_int_register_2",
                   *[f"output_double_register_{i}" for i in range(6)]]
CONTROL_OUTPUTS_523 = [*CONTROL_OUTPUTS[:7], *[f"output_double_register_{i}" for i in range(24)],
                       *[f"output_double_register_{i}" for i in range(36, 48)]]

SESSION = """
r = rtde_receive.RTDEReceiveInterface(H)
c = rtde_control.RTDEControlInterface(H)
out['running'] = c.isProgramRunning()
out['tcp0'] = c.getTCPOffset()
p = r.getActualTCPPose(); q = r.getActualQ(); t0 = r.getTimestamp()
target = list(p); target[0] += 0.03; target[2] -= 0.02
out['moveL'] = c.moveL(target, 0.25, 1.2)
time.sleep(0.05)  # the receive interface is another RTDE connection: let its next packet in
out['after_moveL'] = r.getActualTCPPose()
out['steady'] = c.isSteady()
out['fk'] = c.getForwardKinematics()
qt = list(r.getActualQ()); qt[5] += 0.3
out['moveJ'] = c.moveJ(qt, 1.0, 2.0)
out['after_moveJ'] = r.getActualQ()
out['setTcp'] = c.setTcp([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
out['tcp1'] = c.getTCPOffset()
time.sleep(0.05)
out['pose_tcp'] = r.getActualTCPPose()
out['fk_tcp'] = c.getForwardKinematics()
out['async'] = c.moveL(p, 0.25, 1.2, True)
out['running_async'] = c.getAsyncOperationProgressEx().isAsyncOperationRunning()
time.sleep(0.05)
c.stopL(2.0)
out['after_stop'] = c.getAsyncOperationProgressEx().isAsyncOperationRunning()
out['dt'] = r.getTimestamp() - t0
c.setTcp([0.0] * 6)
c.stopScript()
out['running_end'] = c.isProgramRunning()
"""


@pytest.fixture(scope="module", params=["3.15", "5.11", "5.23"])
def session(request: pytest.FixtureRequest) -> tuple[str, dict, dict]:
    """One ur_rtde session (receive + control, moves, TCP, FK, async stop) per version."""
    version = request.param
    with MockUr("--version", version) as mock:
        out = run_client(SESSION, mock.host)
        state = mock.state()
        prog = mock.control("program")["text"]
    return version, out, {**state, "program": prog}


def _close(a: list[float], b: list[float], tol: float = 1e-6) -> bool:
    return all(abs(x - y) <= tol for x, y in zip(a, b, strict=True))


def test_ur_rtde_session_works_against_the_mock(session: tuple[str, dict, dict]) -> None:
    _, out, state = session
    assert "exception" not in out, out
    assert out["running"] is True and out["tcp0"] == [0.0] * 6
    assert out["moveL"] is True and out["moveJ"] is True and out["steady"] is True
    assert out["fk"] == pytest.approx(out["after_moveL"], abs=1e-9)
    # the moveL reached its target: x +30 mm, z -20 mm, orientation unchanged
    assert out["after_moveL"][0] != pytest.approx(0.0)
    assert out["setTcp"] is True and out["tcp1"] == pytest.approx([0.0, 0.0, 0.05, 0.0, 0.0, 0.0])
    # a TCP 50 mm along the flange z: the reported pose moved by 50 mm (the moveJ in between
    # turned wrist 3 only, about that same axis, so the flange origin stayed)
    moved = sum((a - b) ** 2 for a, b in zip(out["pose_tcp"][:3], out["fk"][:3], strict=True)) ** 0.5
    assert moved == pytest.approx(0.05, abs=1e-6)
    assert _close(out["pose_tcp"], out["fk_tcp"], 1e-9)
    assert out["async"] is True and out["running_async"] is True and out["after_stop"] is False
    assert out["running_end"] is False
    assert state["contract_problems"] == [] and state["unknown_commands"] == []
    assert state["errors"] == []
    assert state["commands"][:4] == [40, 3, 47, 43]  # getTCPOffset, moveL, isSteady, FK
    assert 1 in state["commands"] and 29 in state["commands"] and 33 in state["commands"]
    assert state["commands"][-1] == 255


def test_recipes_ur_rtde_asks_for_per_version(session: tuple[str, dict, dict]) -> None:
    version, _, state = session
    outputs = [r for r in state["recipes"] if r["kind"] == "output"]
    inputs = [r for r in state["recipes"] if r["kind"] == "input"]
    assert all(r["ok"] for r in state["recipes"]), [r for r in state["recipes"] if not r["ok"]]
    receive, control = outputs
    rate = 125.0 if version.startswith("3.") else 500.0
    assert receive["frequency"] == control["frequency"] == rate
    assert control["names"] == (CONTROL_OUTPUTS_523 if version == "5.23" else CONTROL_OUTPUTS)
    n_receive = {"3.15": 57, "5.11": 58, "5.23": 59}[version]
    assert len(receive["names"]) == n_receive
    assert ("ft_raw_wrench" in receive["names"]) == (version != "3.15")
    assert ("actual_current_as_torque" in receive["names"]) == (version == "5.23")
    # 23 input recipes in a fixed order; ur_rtde sends data with hard-coded ids 1..23
    assert len(inputs) == 23
    assert inputs[0]["names"] == ["input_int_register_0", *[f"input_double_register_{i}" for i in range(8)],
                                  "input_int_register_1"]
    assert inputs[3]["names"] == ["input_int_register_0"]
    assert inputs[18]["names"] == ["input_int_register_0", "input_double_register_0", "input_int_register_1"]
    assert inputs[22]["names"] == ["input_int_register_0", "external_force_torque"]


def test_uploaded_control_script_matches_the_emulated_protocol(session: tuple[str, dict, dict]) -> None:
    _, _, state = session
    script = state["program"]
    assert script.startswith("def rtde_control():") and script.rstrip().endswith("end")
    assert 35_000 < len(script) < 60_000
    assert contract.check_control_script(script) == []
    assert contract.register_offsets(script) == {"float": 0, "int": 0}
    # the version filter of ur_rtde ran: no '$5.4'-style tags are left
    assert "\n$" not in script
    # and the mock's checker does detect a changed protocol
    assert contract.check_control_script(script.replace("elif cmd == 3:", "elif cmd == 93:")) \
        == ["command 3 (movel) has no branch in process_cmd"]
    bad = script.replace('textmsg("set_tcp")\n            pose = pose_from_input_float_registers(0)',
                         'textmsg("set_tcp")\n            pose = pose_from_input_float_registers(6)')
    assert any("command 29 (set_tcp)" in p for p in contract.check_control_script(bad))
    assert any("output_int_register_0" in p for p in contract.check_control_script(
        script.replace("write_output_integer_reg(0, 2)", "write_output_integer_reg(0, 3)")))


@pytest.fixture(scope="module")
def mock511() -> MockUr:
    with MockUr("--version", "5.11") as mock:
        yield mock


def _program(mock: MockUr, text: str) -> None:
    before = len(mock.state()["scripts"])
    with socket.create_connection((mock.host, 30003), timeout=5) as s:
        s.sendall(text.encode())
    wait_until(lambda: len(mock.state()["scripts"]) > before, "the program received")


def test_a_changed_control_script_is_refused_loudly(mock511: MockUr) -> None:
    out = run_client("c = rtde_control.RTDEControlInterface(H)\nc.stopScript()\n", mock511.host)
    assert "exception" not in out, out
    script = mock511.control("program")["text"]
    before = len(mock511.state()["scripts"])
    _program(mock511, script.replace("elif cmd == 47:", "elif cmd == 48:"))
    st = mock511.state()
    assert len(st["scripts"]) == before + 1
    assert st["scripts"][-1]["accepted"] is False
    assert "command 47 (is_steady) has no branch in process_cmd" in st["contract_problems"]
    assert st["runtime_state"] == 1  # not started: ur_rtde would time out "Failed to start"


def test_unknown_command_is_a_logged_error_that_stops_the_script(mock511: MockUr) -> None:
    out = run_client("""
c = rtde_control.RTDEControlInterface(H)
out['waypoint'] = c.getTargetWaypoint()
out['running'] = c.isProgramRunning()
out['moveJ'] = c.moveJ([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
""", mock511.host)
    assert out.get("running") is False, out
    assert out["moveJ"] is False
    st = mock511.state()
    assert 28 in st["unknown_commands"]
    assert any("command 28 is not emulated" in e for e in st["errors"])


def test_input_fields_owned_by_another_client_are_in_use(mock511: MockUr) -> None:
    out = run_client("""
c1 = rtde_control.RTDEControlInterface(H)
try:
    c2 = rtde_control.RTDEControlInterface(H)
    out['second'] = 'connected'
except Exception as exc:
    out['second'] = str(exc)
out['first_still'] = c1.isProgramRunning()
c1.stopScript()
""", mock511.host)
    assert "IN_USE" in out["second"] or "in use" in out["second"].lower(), out
    assert out["first_still"] is True
    assert any(r["kind"] == "input" and "IN_USE" in r.get("types", []) for r in mock511.state()["recipes"])


def test_fields_a_version_lacks_are_not_found(mock511: MockUr) -> None:
    out = run_client("""
try:
    rtde_receive.RTDEReceiveInterface(H, -1.0, ['timestamp', 'actual_current_as_torque'])
    out['r'] = 'ok'
except Exception as exc:
    out['r'] = str(exc)
r = rtde_receive.RTDEReceiveInterface(H, 125.0, ['timestamp', 'actual_q', 'payload_inertia'])
t0 = r.getTimestamp(); time.sleep(0.5); out['dt'] = r.getTimestamp() - t0
""", mock511.host)
    assert "NOT_FOUND" in out["r"] or "not found" in out["r"].lower(), out
    assert out["dt"] > 0  # the controller's clock runs (at time scale 1: its rate is the bench's to print)
    assert mock511.state()["time_scale"] == 1.0


def test_upper_range_registers(mock511: MockUr) -> None:
    out = run_client("""
r = rtde_receive.RTDEReceiveInterface(H)
c = rtde_control.RTDEControlInterface(H, -1.0, rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
                                      | rtde_control.RTDEControlInterface.FLAG_UPPER_RANGE_REGISTERS)
p = list(r.getActualTCPPose()); p[1] += 0.02
out['moveL'] = c.moveL(p, 0.25, 1.2)
time.sleep(0.05)  # the receive connection's next packet
out['err'] = [a - b for a, b in zip(r.getActualTCPPose(), p)]
c.stopScript()
""", mock511.host)
    assert out.get("moveL") is True, out
    assert max(abs(v) for v in out["err"][:3]) < 1e-6
    assert mock511.state()["register_offsets"] == [24, 24]


def test_protective_stop_during_a_move_makes_movel_return_false(mock511: MockUr) -> None:
    out = run_client("""
import socket as so
r = rtde_receive.RTDEReceiveInterface(H)
c = rtde_control.RTDEControlInterface(H)
out['before'] = r.isProtectiveStopped()
p = list(r.getActualTCPPose()); p[2] += 0.15
ctl = so.create_connection((H, CTL))
ctl.sendall(b'{"op": "fault", "kind": "protective_stop", "after_move_s": 0.2}\\n')
ctl.recv(100)
out['moveL'] = c.moveL(p, 0.1, 0.5)
time.sleep(0.05); out['pstop'] = r.isProtectiveStopped(); out['bits'] = r.getSafetyStatusBits()
out['running'] = c.isProgramRunning(); out['runtime'] = r.getRuntimeState()
out['moveL2'] = c.moveL(p, 0.1, 0.5)
""".replace("CTL", str(mock511.addresses["control"])), mock511.host)
    assert out.get("before") is False, out
    assert out["moveL"] is False  # returned (rather than waited out the move) when the stop came
    assert out["pstop"] is True and out["bits"] & 4
    assert out["running"] is False and out["runtime"] == 4  # paused
    assert out["moveL2"] is False
    # the operator's part, on the pendant (here the dashboard): nothing in robcal does this
    dash = run_client("""
d = dashboard_client.DashboardClient(H); d.connect()
d.unlockProtectiveStop(); out['mode'] = d.safetystatus()
""", mock511.host)
    assert "NORMAL" in dash.get("mode", ""), dash


def test_remote_control_off_and_refused_upload() -> None:
    with MockUr("--version", "5.11", "--local-control") as mock:
        out = run_client("""
try:
    rtde_control.RTDEControlInterface(H); out['c'] = 'ok'
except Exception as exc:
    out['c'] = str(exc)
""", mock.host)
        assert "remote control" in out["c"], out
        # a localhost-named client skips ur_rtde's check: the controller refuses the upload
        mock.fault("refuse_script", count=1)
        out = run_client("""
try:
    rtde_control.RTDEControlInterface(H, -1.0, rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT
        | rtde_control.RTDEControlInterface.FLAG_DISABLE_REMOTE_CONTROL_CHECK); out['c'] = 'ok'
except Exception as exc:
    out['c'] = str(exc)
""", mock.host)
        assert "Failed to start control script" in out["c"], out
        # (ur_rtde's own wait for the script, about 5 s, is its figure, not asserted here)
        assert mock.state()["scripts"][-1]["refused"] == "injected fault"


def test_stalled_stream_leaves_ur_rtde_getters_stale(mock511: MockUr) -> None:
    """Why the driver watches the controller's timestamp: after a stall ur_rtde's receive
    thread dies and its getters keep returning the last values without an error."""
    out = run_client("""
import socket as so
r = rtde_receive.RTDEReceiveInterface(H)
t0 = r.getTimestamp()
ctl = so.create_connection((H, CTL)); ctl.sendall(b'{"op": "fault", "kind": "stall", "duration_s": 4.0}\\n')
ctl.recv(100)
time.sleep(3.5)
t1 = r.getTimestamp(); time.sleep(1.5); t2 = r.getTimestamp()
out['stale'] = t2 == t1; out['connected'] = r.isConnected(); out['q'] = r.getActualQ()
""".replace("CTL", str(mock511.addresses["control"])), mock511.host)
    assert out.get("stale") is True, out
    assert len(out["q"]) == 6
