"""The mock devices are devices on a network port: garbage, a megabyte line and a flood of
connections cost them neither their memory nor their life, and a good client is answered
afterwards."""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from waiting import wait_until

from robcal.drivers.registry import open_tracker
from robcal.mocks.cell.world import Cell
from robcal.mocks.devices._serving import MAX_CONNECTIONS, MAX_LINE_BYTES
from robcal.mocks.devices.geocom_server import GeoComServer
from robcal.mocks.devices.t2sa_server import T2saServer

REFLECTOR = np.array([2100.0, -1300.0, 350.0])


def tol_mm(cell: Cell, duration_s: float = 0.2) -> float:
    """5σ of a reading's 3D error from the configured tracker spec (µm; σ = a + b·d at
    base_measurement_s, scaled by √(base/T) within its clip): the range and two transverse noise
    terms, and the held systematics (range offset and scale, V index; collimation, trunnion tilt
    and Hz eccentricity move the point across the line of sight by (c + i·cosV + e·sinV)·d)."""
    s, d_m = cell.tracker.spec, float(np.linalg.norm(REFLECTOR)) / 1000.0
    k = min(max((s.base_measurement_s / duration_s) ** 0.5, s.noise_floor_ratio), s.noise_max_ratio)
    noise = ((s.range_sigma_um + s.range_sigma_um_per_m * d_m) * k) ** 2 \
        + 2 * ((s.transverse_sigma_um + s.transverse_sigma_um_per_m * d_m) * k) ** 2
    held = s.range_offset_sigma_um**2 + (s.range_scale_sigma_ppm * d_m) ** 2 \
        + (s.v_index_sigma_urad * d_m) ** 2 + 2 * (s.axis_error_sigma_urad * d_m) ** 2
    return 5e-3 * float(np.sqrt(noise + s.systematics_scale**2 * held))


@pytest.fixture
def cell() -> Cell:
    c = Cell.default(seed=5, time_scale=500.0)
    c.set_static_reflector(REFLECTOR)
    assert c.tracker.search()
    return c


def abuse(srv: Any) -> None:
    """Random bytes, a 1 MB line, lines of NULs, many connections at once (held open); each
    abuse on its own connection (a device may hang up on garbage)."""
    address = srv.address
    rng = np.random.default_rng(1)
    for data in (b"%R1Q,5008:" + b"9" * 1_000_000 + b"\r\n",  # a megabyte, then its end
                 rng.integers(0, 256, 200_000, dtype=np.uint8).tobytes(),
                 b"\x00" * 5000 + b"\n" + b"\xff\xfe\r\n" * 100,
                 b"A" * 3 * MAX_LINE_BYTES):  # and one that never ends
        with socket.create_connection(address, timeout=5) as s, contextlib.suppress(OSError):
            s.sendall(data)
            time.sleep(0.1)
    wait_until(lambda: srv.overlong_lines >= 1, "an overlong line counted")  # the server reads at its pace
    held = []
    seen = srv.accepted_connections + srv.refused_connections
    try:
        for _ in range(4 * MAX_CONNECTIONS):
            try:  # a stranger's flood: an attempt the full backlog drops is given up, not waited out
                c = socket.create_connection(address, timeout=0.25)
            except OSError:
                continue
            c.sendall(os.urandom(64))
            held.append(c)
        wait_until(lambda: srv.accepted_connections + srv.refused_connections >= seen + len(held),
                   "the server took or refused every connection")
    finally:
        for c in held:
            c.close()
    wait_until(lambda: srv.connections == 0, "the server noticed the closed connections")


def measured(url: str, dialect: str, **opts: Any) -> np.ndarray:
    with open_tracker(dialect, {"url": url, "timeout_s": 5.0, **opts}) as tr:
        return tr.measure(duration_s=0.2).xyz_mm


@pytest.mark.parametrize("make, dialect, opts", [
    (lambda cell: GeoComServer(cell), "geocom", {}),
    (lambda cell: T2saServer(cell, laser="LON"), "t2sa", {"poll_s": 0.01, "extensions": True}),
])
def test_tracker_mocks_survive_garbage_and_floods(cell: Cell, make: Callable[[Cell], Any], dialect: str,
                                                  opts: dict[str, Any]) -> None:
    with make(cell) as srv:
        abuse(srv)
        assert srv.overlong_lines >= 1
        xyz = measured(srv.url, dialect, **opts)
        assert np.linalg.norm(xyz - cell.reflector_true_tracker_mm()) < tol_mm(cell)
        srv.check()  # no serving thread died
        assert srv.connections <= 1


def test_connections_beyond_the_limit_are_closed_not_served(cell: Cell) -> None:
    with GeoComServer(cell) as srv:
        held = [socket.create_connection(srv.address, timeout=2) for _ in range(MAX_CONNECTIONS + 5)]
        try:
            wait_until(lambda: srv.refused_connections >= 5, "the connections beyond the limit refused")
            assert srv.connections == MAX_CONNECTIONS
        finally:
            for c in held:
                c.close()
        wait_until(lambda: srv.connections == 0, "the server noticed the closed connections")
        assert np.linalg.norm(measured(srv.url, "geocom") - cell.reflector_true_tracker_mm()) < tol_mm(cell)


def test_modbus_mock_survives_garbage_and_answers_a_good_client(cell: Cell) -> None:
    from pyModbusTCP.client import ModbusClient

    from robcal.mocks.devices.modbus_server import ModbusRobotMock

    with ModbusRobotMock(cell, "robcal-mailbox") as mock:
        address = ("127.0.0.1", mock.port)
        with socket.create_connection(address, timeout=5) as s:
            s.sendall(os.urandom(100_000))
            # an MBAP header announcing 65535 bytes, then three such frames' worth of zeros
            s.sendall(b"\x00\x01\x00\x00\xff\xff\x01\x03" + b"\x00" * 200_000)
        # pymodbus decodes (and logs) the garbage frame by frame, in time that grows faster than
        # its length (a megabyte: 1.5 s idle, 30 s beside two other test workers); a poll, so
        # only a mock that never recovers waits this out
        wait_until(lambda: mock.connections == 0, "the garbage connection gone", timeout_s=150.0)
        held = []
        for _ in range(50):
            try:  # as above: an attempt the full backlog drops is given up
                held.append(socket.create_connection(address, timeout=0.25))
            except OSError:
                pass
        for c in held:
            c.close()
        wait_until(lambda: mock.connections == 0, "the flood's connections gone")
        c = ModbusClient(host="127.0.0.1", port=mock.port, unit_id=1, timeout=30.0, auto_open=True)
        regs = c.read_holding_registers(128, 8)
        c.close()
        assert regs is not None and regs[0] == 1  # map_version


def test_ur_mock_survives_garbage_rtde_packets(cell: Cell) -> None:
    """RTDE packets a stranger may send (too short, wrong sizes, unknown types, random bytes):
    the mock answers a good client afterwards and no serving thread failed."""
    import struct

    from robcal.mocks.devices.ur_controller import UrController, UrControllerConfig
    from robcal.mocks.devices.ur_controller.rtde import T_DATA, T_IN, T_OUT, T_START, V_REQ

    def pkt(ptype: int, body: bytes) -> bytes:
        return struct.pack(">HB", len(body) + 3, ptype) + body

    with UrController(cell, UrControllerConfig(host="auto")) as ctl:
        address = (ctl.host, ctl.config.rtde_port)
        rng = np.random.default_rng(2)
        bad = [pkt(T_OUT, b""), pkt(T_OUT, b"\x00\x01"), pkt(T_OUT, struct.pack(">d", float("nan")) + b"x"),
               pkt(T_IN, b"\xff" * 40), pkt(T_DATA, b"\x07"), pkt(T_START, b""), pkt(V_REQ, b""),
               pkt(0, b"zz"), struct.pack(">HB", 2, V_REQ), struct.pack(">HB", 65535, T_DATA) + b"\x01" * 100,
               rng.integers(0, 256, 5000, dtype=np.uint8).tobytes()]
        for data in bad:
            with socket.create_connection(address, timeout=5) as s:
                s.sendall(data)
                time.sleep(0.05)
        for port, flood in ((ctl.config.dashboard_port, b"x" * 1_000_000),
                            (ctl.config.script_port, b"def f():\n" + b"  y = 1\n" * 700_000)):
            with socket.create_connection((ctl.host, port), timeout=5) as s, \
                    contextlib.suppress(OSError):
                s.sendall(flood)  # the mock closes the connection part-way
        # every connection's serving thread has ended (a failure in one is recorded by then)
        wait_until(lambda: not [t for t in threading.enumerate()
                                if t.name.startswith("mock-ur-") and t.name.endswith("-conn")],
                   "the mock done with the bad connections")
        with socket.create_connection(address, timeout=30) as s:
            s.sendall(pkt(V_REQ, struct.pack(">H", 2)))
            head = s.recv(3)
            size, ptype = struct.unpack(">HB", head)
            body = s.recv(size - 3)
        assert ptype == V_REQ and body == b"\x01"
        assert ctl.thread_errors == []
