"""GeoComTracker against the GeoCOM mock over loopback TCP: the measured point equals the cell's
true reflector within noise; CRC and precision negotiation; warnings; the lock state machine."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from test_geocom_standin_cell import real_cell_or_standin
from waiting import wait_until

from robcal.drivers.geocom import GeoComTracker
from robcal.drivers.geocom.catalogue import IncMode, MeasurePrg, OnOff
from robcal.drivers.registry import open_tracker
from robcal.drivers.tracker import Environment, LockState
from robcal.errors import (
    BeamBrokenError,
    BusyError,
    ConfigError,
    ConnectionLostError,
    LicenceError,
    NoTargetError,
    ProtocolError,
)
from robcal.mocks.devices.geocom_server import GeoComServer

TOL_MM = 0.5  # far above the simulated noise (tens of µm), far below any protocol slip


@pytest.fixture
def cell() -> Any:
    c = real_cell_or_standin(seed=3, time_scale=500.0)
    c.set_static_reflector(np.array([1500.0, 3200.0, 250.0]))
    return c


@pytest.fixture
def server(cell: Any) -> Iterator[GeoComServer]:
    with GeoComServer(cell) as srv:
        yield srv


def driver(url: str, **options: Any) -> GeoComTracker:
    return open_tracker("geocom", {"url": url, "timeout_s": 2.0, **options})


def test_measure_equals_truth(cell: Any, server: GeoComServer) -> None:
    with driver(server.url) as tr:
        assert tr.crc_enabled and tr.precision == 15
        assert tr.identity.model == "TS60"
        tr.set_environment(Environment(21.0, 1005.0, 45.0))
        # Leica's ΔD1 for 21 °C, 1005 hPa, 45 % worked out by hand (tests/test_geometry.py):
        # 286.338 − (0.29535·1005/1.0768808 − 4.126e-4·45/1.0768808·10^1.395456) = 11.1309 ppm.
        # GeoCOM takes the humidity as a wet-bulb temperature (Stull's formula, ±0.3 °C ≈ ±3 % RH
        # ≈ ±0.03 ppm); a 1 K error in the temperature would be 0.95 ppm off
        assert tr.ppm == pytest.approx(11.1309, abs=0.03)
        tr.search()
        m = tr.measure(duration_s=0.5)
    truth = cell.reflector_true_tracker_mm()
    assert np.linalg.norm(m.xyz_mm - truth) < TOL_MM
    assert m.distance_mm == pytest.approx(np.linalg.norm(truth), abs=TOL_MM)
    assert m.face == 1 and m.status == "ok" and m.warnings == ()
    # GeoCOM sends no measurement time (the EDM program sets it): none is claimed for the record
    assert m.duration_s is None
    j = m.to_json()
    assert {"x_mm", "y_mm", "z_mm", "status"} <= set(j) and j["duration_s"] is None


def test_moved_reflector_is_found_again(cell: Any, server: GeoComServer) -> None:
    with driver(server.url) as tr:
        first = tr.measure()
        new = np.array([-2200.0, 1800.0, -400.0])
        cell.set_static_reflector(new)
        with pytest.raises(NoTargetError):  # the ATR window around the old direction is empty
            tr.measure()
        tr.search(near_xyz_mm=new + np.array([30.0, -20.0, 10.0]), radius_mm=100.0)
        second = tr.measure()
    assert np.linalg.norm(second.xyz_mm - new) < TOL_MM
    assert np.linalg.norm(first.xyz_mm - second.xyz_mm) > 1000


def test_crc_off_when_the_instrument_lacks_it(cell: Any) -> None:
    with GeoComServer(cell, crc_supported=False) as srv, driver(srv.url) as tr:
        assert not tr.crc_enabled
        m = tr.measure()
    assert np.linalg.norm(m.xyz_mm - cell.reflector_true_tracker_mm()) < TOL_MM


def test_crc_on_demanded_but_missing_is_an_error(cell: Any) -> None:
    with GeoComServer(cell, crc_supported=False) as srv:
        tr = driver(srv.url, crc="on")
        with pytest.raises(ProtocolError, match="crc = 'on' but the instrument does not answer CRC"):
            tr.connect()
        tr.close()


def test_precision_is_negotiated_and_used(cell: Any, server: GeoComServer) -> None:
    assert server.mock.state.precision == 7  # the instrument's default
    with driver(server.url, precision=12) as tr:
        assert tr.precision == 12
        tr.measure()
    replies = [t for _, d, t in server.mock.transcript if d == "tx" and t.count(".") >= 3]
    assert replies and all(len(tok.split(".")[1]) == 12 for tok in replies[-1].split(":")[1].split(",")[1:])


def test_incomplete_correction_is_a_flagged_warning(cell: Any, server: GeoComServer) -> None:
    with driver(server.url) as tr:
        tr.call("TMC_SetInclineSwitch", OnOff.OFF)
        m = tr.measure()
    assert m.warnings == ("1283 TMC_NO_FULL_CORRECTION",) and m.status == "warning"
    assert np.linalg.norm(m.xyz_mm - cell.reflector_true_tracker_mm()) < TOL_MM


def test_busy_while_the_edm_runs(cell: Any, server: GeoComServer) -> None:
    # the instrument's clock at a tenth of real time: the distance measurement started by the
    # first call lasts seconds of wall time, so the second call lands inside it however loaded
    # the machine is (at the fixture's 500x it lasted a few ms, and a late second call missed it)
    cell.clock.time_scale = 0.1
    with driver(server.url, busy_retries=0) as tr:
        tr.call("TMC_DoMeasure", MeasurePrg.DEF_DIST, IncMode.AUTO_INC)
        with pytest.raises(BusyError) as err:
            tr.call("TMC_DoMeasure", MeasurePrg.DEF_DIST, IncMode.AUTO_INC)
        assert err.value.code == 1293
        tr.call("TMC_DoMeasure", MeasurePrg.CLEAR, IncMode.AUTO_INC)


def test_distance_less_reply_is_never_a_point(server: GeoComServer) -> None:
    with driver(server.url) as tr:
        reply, vals = tr.call_raw("TMC_GetSimpleMea", 0, IncMode.AUTO_INC)  # no DoMeasure first
        assert reply.rc == 1285 and vals is not None and vals[2] == 0.0
        with pytest.raises(BeamBrokenError, match="1285"):
            tr.call("TMC_GetSimpleMea", 0, IncMode.AUTO_INC)


def test_lock_state_machine(cell: Any, server: GeoComServer) -> None:
    with driver(server.url, lock=True) as tr:
        assert tr.lock_state() is LockState.NONE
        tr.search()
        assert tr.lock_state() is LockState.LOCKED
        m = tr.measure()
        assert m.lock is LockState.LOCKED
        tr.call("AUS_SetUserLockState", OnOff.OFF)
        assert tr.lock_state() is LockState.NONE
    assert np.linalg.norm(m.xyz_mm - cell.reflector_true_tracker_mm()) < TOL_MM


def test_missing_licence(cell: Any) -> None:
    with GeoComServer(cell, aut_licence=False) as srv, driver(srv.url) as tr, \
            pytest.raises(LicenceError):
        tr.search()


def test_options_are_strict() -> None:
    with pytest.raises(ConfigError, match=r"\[tracker\.x\]\.baud: unknown option"):
        GeoComTracker.from_options({"url": "loop://", "baud": 9600}, where="[tracker.x]")
    with pytest.raises(ConfigError, match="url"):
        GeoComTracker.from_options({})
    with pytest.raises(ConfigError, match="crc"):
        GeoComTracker.from_options({"url": "loop://", "crc": "maybe"})
    assert GeoComTracker.from_options({"url": "loop://", "crc": True}).options.crc == "on"


def _connections_become(server: GeoComServer, n: int) -> bool:
    return bool(wait_until(lambda: server.connections == n, f"{n} connections to the mock"))


def test_close_is_idempotent(server: GeoComServer, mocker: Any) -> None:
    tr = driver(server.url)
    tr.connect()
    assert _connections_become(server, 1)
    released = mocker.spy(tr, "_close_internal")
    tr.close()
    assert _connections_become(server, 0)  # the instrument saw the link end
    tr.close()
    assert released.call_count == 1  # the second close touched nothing
    with pytest.raises(ConnectionLostError, match="not connected"):
        _ = tr.identity
