"""The UR mock's dashboard (port 29999) on the shared line server (mocks/devices/_serving.py), byte for
byte as a dashboard client sees it: the welcome line, one reply line per command line (CR LF or
LF), ``quit``, an endless line closing the connection, the ``disconnect`` fault dropping it. Raw
sockets on the mock's own 127.0.0.N, bounded timeouts."""

from __future__ import annotations

import itertools
import socket

import pytest

from robcal.mocks.cell.world import Cell
from robcal.mocks.devices.ur_controller import UrController, UrControllerConfig

WELCOME = b"Connected: Universal Robots Dashboard Server\n"


@pytest.fixture
def ctl():
    with UrController(Cell.default(seed=3, robot="ur5e"), UrControllerConfig(host="auto")) as c:
        yield c
        assert c.thread_errors == []


def dial(ctl: UrController) -> socket.socket:
    s = socket.create_connection((ctl.host, ctl.config.dashboard_port), timeout=5.0)
    s.settimeout(5.0)
    return s


def read_line(s: socket.socket) -> bytes:
    out = b""
    while not out.endswith(b"\n"):
        chunk = s.recv(1)
        if not chunk:
            return out
        out += chunk
    return out


def eof(s: socket.socket) -> bool:
    """True when the mock has closed the connection (EOF or reset) within the socket timeout."""
    try:
        while True:
            if not s.recv(4096):
                return True
    except ConnectionResetError:
        return True


def test_welcome_then_one_reply_line_per_command(ctl: UrController) -> None:
    with dial(ctl) as s:
        assert read_line(s) == WELCOME
        s.sendall(b"robotmode\r\nget robot model\nis in remote control\n")
        assert read_line(s) == b"Robotmode: RUNNING\n"
        assert read_line(s) == ctl.config.robot_model.encode() + b"\n"
        assert read_line(s) == b"true\n"
        s.sendall(b"PolyscopeVersion\n")
        v = ctl.versions
        assert read_line(s) == f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Jan 01 2024)\n".encode()
        s.sendall(b"make coffee\n")
        assert read_line(s) == b"could not understand: 'make coffee'\n"
        s.sendall(b"quit\n")
        assert read_line(s) == b"Disconnected\n"
        assert eof(s)
    assert ctl.dashboard_log == ["robotmode", "get robot model", "is in remote control",
                                 "PolyscopeVersion", "make coffee", "quit"]


def test_a_line_without_end_closes_that_connection_only(ctl: UrController) -> None:
    with dial(ctl) as s:
        assert read_line(s) == WELCOME
        s.sendall(b"x" * 9000)  # more than a dashboard line, no end: garbage
        assert eof(s)
    with dial(ctl) as s:  # the server goes on serving
        assert read_line(s) == WELCOME
        s.sendall(b"running\n")
        assert read_line(s) == b"Program running: false\n"


def test_the_disconnect_fault_drops_the_dashboard_connection(ctl: UrController) -> None:
    with dial(ctl) as s:
        assert read_line(s) == WELCOME
        ctl.cell.faults.inject("robot", "disconnect")
        assert eof(s)
    with dial(ctl) as s:
        assert read_line(s) == WELCOME


def test_close_ends_the_dashboard_connections() -> None:
    c = UrController(Cell.default(seed=3, robot="ur5e"), UrControllerConfig(host="auto")).start()
    with dial(c) as s:
        assert read_line(s) == WELCOME
        c.close()
        assert eof(s)
    assert c.thread_errors == []


def ask(s: socket.socket, cmd: str) -> str:
    s.sendall(cmd.encode() + b"\n")
    return read_line(s).decode().rstrip("\n")


def test_program_replies_name_the_loaded_program_one_way(ctl: UrController) -> None:
    """UR's dashboard server: ``get loaded program`` is ``No program loaded`` before any program,
    ``programState`` is ``STOPPED`` then, ``isProgramSaved`` is ``true|false <program>``; once a
    program runs every reply names it by the same path."""
    with dial(ctl) as s:
        assert read_line(s) == WELCOME
        assert ask(s, "get loaded program") == "No program loaded"
        assert ask(s, "programState") == "STOPPED"
        assert ask(s, "isProgramSaved").split()[0] in ("true", "false")
        with ctl.lock:
            ctl.script.start_program("rtde_control_like", "")
        loaded = ask(s, "get loaded program")
        assert loaded.startswith("Loaded program: ")
        path = loaded.removeprefix("Loaded program: ")
        assert path == "/programs/rtde_control_like.urp"
        assert ask(s, "programState") == f"PLAYING {path}"
        saved = ask(s, "isProgramSaved")
        assert saved in (f"true {path}", f"false {path}")
        assert "could not understand" not in saved


def test_a_starved_mock_skips_packets_and_stays_on_the_recipe_grid() -> None:
    """A 125 Hz recipe on a 500 Hz controller: packets every 8 ms of robot time. When the mock
    is starved (one iteration advances 7 cycles instead of 1) the missed packets are dropped
    and the stream resumes on the 8 ms grid: never two packets closer than the period."""
    import struct

    from robcal.mocks.devices._serving import SocketLink
    from robcal.mocks.devices.ur_controller.rtde import Recipe, RtdeConn

    c = UrController(Cell.default(seed=3, robot="ur5e"),
                     UrControllerConfig(host="auto", version="5.11.0.0", time_scale=1.0))
    a, b = socket.socketpair()
    with a, b:
        conn = RtdeConn(1, SocketLink(a))
        conn.outputs.append(Recipe(1, ["timestamp"], ["DOUBLE"], 125.0))
        conn.started = True
        c.rtde.conns[id(conn.link)] = conn
        assert c.rate_hz == 500.0
        for n in [1] * 9 + [7] + [1] * 20 + [5] + [1] * 20:
            c._cycle(n, normal_cycles=1)
        b.settimeout(5.0)
        data = b""
        want = c.packets_sent * 12  # header 3 + recipe id 1 + double 8
        while len(data) < want:
            data += b.recv(65536)
    stamps = [struct.unpack(">d", data[i + 4:i + 12])[0] for i in range(0, len(data), 12)]
    assert len(stamps) >= 8
    gaps = [round((t1 - t0) * 1000, 6) for t0, t1 in itertools.pairwise(stamps)]
    assert min(gaps) >= 8.0, gaps
    assert all(round(t * 1000, 6) % 8.0 == 0 for t in stamps), stamps
