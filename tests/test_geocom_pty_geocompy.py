"""The serial path (a pseudo-terminal with baud-rate byte timing) and an independent client:
the published geocompy 1.0.0 talks to the mock over TCP."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from test_geocom_standin_cell import real_cell_or_standin

from robcal.drivers.registry import open_tracker
from robcal.mocks.devices.geocom_server import GeoComPtyServer, GeoComServer

TOL_MM = 0.5


@pytest.fixture
def cell() -> Any:
    c = real_cell_or_standin(seed=11, time_scale=500.0)
    c.set_static_reflector(np.array([800.0, 2900.0, -150.0]))
    return c


def test_driver_over_pty(cell: Any, tmp_path: Any) -> None:
    log = tmp_path / "wire.log"
    with GeoComPtyServer(cell, baudrate=115200) as srv:
        assert srv.url.startswith("/dev/")
        with open_tracker("geocom", {"url": f"spy://{srv.url}?file={log}", "baudrate": 115200,
                                     "timeout_s": 2.0}) as tr:
            m = tr.measure()
            assert tr.crc_enabled
    assert np.linalg.norm(m.xyz_mm - cell.reflector_true_tracker_mm()) < TOL_MM
    assert log.stat().st_size > 0


def test_pty_byte_timing_follows_the_baud_rate() -> None:
    cell = real_cell_or_standin(seed=1, time_scale=1.0)  # wire time in real time
    with GeoComPtyServer(cell, baudrate=9600) as srv, \
            open_tracker("geocom", {"url": f"{srv.url}?baudrate=9600", "timeout_s": 3.0, "crc": "off"}) as tr:
        t0 = cell.clock.now()  # the clock the mock paces the wire on
        tr.call("COM_NullProc")  # request and reply at 10 bits per byte
        wire_s = cell.clock.now() - t0
        n = len(f"%R1Q,0,{tr._trid}:\r\n") + len(f"%R1P,0,{tr._trid}:0\r\n")
    assert wire_s >= 0.9 * n * 10 / 9600


@pytest.mark.parametrize("checksum", [False, True])
def test_geocompy_client(cell: Any, checksum: bool) -> None:
    from geocompy.communication import open_socket
    from geocompy.geo import GeoCom
    from geocompy.geo.gcdata import Inclination, Measurement
    from geocompy.geo.gctypes import GeoComCode

    truth = cell.reflector_true_tracker_mm()
    with GeoComServer(cell) as srv:
        host, port = srv.address
        with open_socket(host, port, "tcp", timeout=5) as conn:
            tps = GeoCom(conn, checksum=checksum, attempts=1)
            assert tps.precision == 7  # synced from COM_GetDoublePrecision
            assert tps.com.nullprocess().error == GeoComCode.OK
            assert tps.com.set_double_precision(12).error == GeoComCode.OK
            tps.precision = 12
            assert tps.com.get_double_precision().params == 12
            assert tps.csv.get_instrument_name().params == "TS60"
            assert tps.tmc.do_measurement(Measurement.DISTANCE, Inclination.AUTO).error == GeoComCode.OK
            mea = tps.tmc.get_simple_measurement(wait=5)
            assert mea.error == GeoComCode.OK, mea
            hz, v, d = (float(x) for x in mea.params)
            coord = tps.tmc.get_coordinate(wait=5)
            assert coord.error == GeoComCode.OK, coord
            e, n, h = coord.params[0].x, coord.params[0].y, coord.params[0].z
            unknown = tps.request(65000)
            assert unknown.error == GeoComCode.COM_PROC_UNAVAIL
    xyz = 1000 * d * np.array([math.sin(v) * math.sin(hz), math.sin(v) * math.cos(hz), math.cos(v)])
    assert np.linalg.norm(xyz - truth) < TOL_MM
    assert np.linalg.norm(1000 * np.array([e, n, h]) - truth) < TOL_MM
    rx = [t for _, d_, t in srv.mock.transcript if d_ == "rx"]
    assert any(t.startswith("%R1Q,2108,") for t in rx)
    crc_fields = [len(t.split(":")[0].split(",")) == 4 for t in rx if t.startswith("%R1Q,2108,")]
    assert crc_fields == [checksum]  # geocompy's CRC option really was used (or not)
