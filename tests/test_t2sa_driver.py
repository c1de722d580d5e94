"""T2saTracker against the T2SA mock over loopback TCP: warm-up, the single-point result,
unsolicited events, busy, dialect files, and every injected fault."""

from __future__ import annotations

import socket
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_geocom_standin_cell import real_cell_or_standin
from waiting import wait_until

from robcal.drivers.registry import open_tracker
from robcal.drivers.t2sa import Dialect, T2saTracker
from robcal.drivers.tracker import Environment, LockState
from robcal.errors import (
    BeamBrokenError,
    BusyError,
    ConfigError,
    ConnectionLostError,
    DeviceTimeoutError,
    NoTargetError,
    NotReadyError,
    ProtocolError,
)
from robcal.mocks.devices.t2sa_server import T2saServer

TOL_MM = 0.5
SCALE = 500.0
FAST = {"timeout_s": 1.0, "poll_s": 0.01, "busy_backoff_s": 0.01, "warmup_timeout_s": 5.0,
        "extensions": True}  # robcal's mock is a bridge: it speaks robcal's extensions too


@pytest.fixture
def cell() -> Any:
    c = real_cell_or_standin(seed=7, time_scale=SCALE)
    c.set_static_reflector(np.array([2100.0, -1300.0, 350.0]))
    assert c.tracker.search()
    return c


@pytest.fixture
def server(cell: Any) -> Iterator[T2saServer]:
    with T2saServer(cell, warmup_s=30.0) as srv:
        yield srv


@pytest.fixture
def tracker(server: T2saServer) -> Iterator[T2saTracker]:
    with open_tracker("t2sa", {"url": server.url, **FAST}) as tr:
        yield tr


def true_point(tr: T2saTracker, cell: Any) -> None:
    m = tr.measure(duration_s=0.5)
    assert np.linalg.norm(m.xyz_mm - cell.reflector_true_tracker_mm()) < TOL_MM


def test_warm_up_then_measure(cell: Any, server: T2saServer, tracker: T2saTracker) -> None:
    assert server.mock.laser == "LON"  # the driver switched the laser on and waited
    tracker.set_environment(Environment(20.5, 1010.0, 40.0))
    # the weather reached the instrument as sent, and the instrument corrects with it: against the
    # cell's true air (20 °C, 1013.25 hPa, 50 %) its distances carry N(true) − N(configured) ppm,
    # worked out by hand with Leica's formula (robcal.geometry.atmosphere):
    # N(20, 1013.25, 50) = 278.39706; N(20.5, 1010, 40): 1 + αt = 1.0750503,
    # 0.29535·1010/1.0750503 = 277.47863, x = 1.382093, 10^x = 24.10419,
    # 4.126e-4·40/1.0750503·24.10419 = 0.37004 → 277.10859; difference 1.28846 ppm
    assert "!SET_ENV:20.50;1010.00;40.0" in [t for _, d, t in server.mock.transcript if d == "rx"]
    env = cell.tracker.environment
    assert (env.temp_c, env.pressure_hpa, env.humidity_pct) == (20.5, 1010.0, 40.0)
    assert cell.tracker.weather_ppm() == pytest.approx(1.28846, abs=2e-4)
    assert tracker.lock_state() is LockState.LOCKED
    true_point(tracker, cell)
    tracker.measure()
    assert (104, "Laser warmed up") in tracker.events  # unsolicited, between replies
    sent = [t for _, d, t in server.mock.transcript if d == "rx"]
    assert "!MEAS_SINGLE_POINT:A;ROBCAL;P2" in sent and "!MODE:STAT;500" in sent


def test_heartbeat_events_between_every_reply(cell: Any) -> None:
    with T2saServer(cell, laser="LON", event_every=1) as srv, \
            open_tracker("t2sa", {"url": srv.url, **FAST}) as tr:
        true_point(tr, cell)
        assert sum(1 for c, _ in tr.events if c == 111) >= 3


def test_busy_while_measuring(cell: Any) -> None:
    with T2saServer(cell, laser="LON") as srv, \
            open_tracker("t2sa", {"url": srv.url, **FAST, "busy_retries": 0}) as tr:
        tr.command("measure_mode", duration_ms=int(0.8 * SCALE * 1000))  # 0.8 s wall
        # a second client starts a measurement; the first one asks meanwhile
        with socket.create_connection(srv.address, timeout=2) as s:
            s.sendall(b"!MEAS_SINGLE_POINT:A;ROBCAL;P9\r\n")
            f = s.makefile("rb")
            wait_until(lambda: srv.mock._worker and srv.mock._worker.is_alive(), "the measurement running",
                       poll_s=0.001)
            with pytest.raises(BusyError) as err:
                tr.command("status")
            assert err.value.code == 201
            s.sendall(b"!HALT\r\n")
            assert f.readline().startswith(b"ACK-300")
            assert f.readline().startswith(b"ERR-305")  # the halted measurement


def test_not_ready_while_warming_up_past_the_limit(cell: Any) -> None:
    with T2saServer(cell, warmup_s=60.0 * SCALE) as srv:
        tr = T2saTracker.from_options({"url": srv.url, **FAST, "warmup_timeout_s": 0.2})
        with pytest.raises(NotReadyError):
            tr.connect()
        tr.close()


@pytest.mark.parametrize("kind", ["busy", "garble", "truncate", "bad_crc", "disconnect"])
def test_recovered_faults(kind: str, cell: Any, tracker: T2saTracker) -> None:
    tracker.command("measure_mode", duration_ms=500)
    cell.faults.inject("tracker", kind)
    true_point(tracker, cell)
    assert not cell.faults.pending("tracker", kind)


def test_late_point_is_never_taken_for_the_next(cell: Any, tracker: T2saTracker) -> None:
    tracker.command("measure_mode", duration_ms=500)
    cell.faults.inject("tracker", "late_reply", delay_s=1.2 * SCALE)
    with pytest.raises(DeviceTimeoutError):
        tracker.measure(duration_s=0.5)
    cell.set_static_reflector(np.array([1000.0, 1000.0, 1000.0]))
    assert cell.tracker.search()
    true_point(tracker, cell)  # the stale P1 result is flushed or discarded by name


@pytest.mark.parametrize(("kind", "error"), [("beam_break", BeamBrokenError), ("no_target", NoTargetError)])
def test_measurement_faults(kind: str, error: type[Exception], cell: Any, tracker: T2saTracker) -> None:
    cell.faults.inject("tracker", kind)
    with pytest.raises(error):
        tracker.measure(duration_s=0.5)
    cell.tracker.search()
    true_point(tracker, cell)


def test_asleep(cell: Any, tracker: T2saTracker) -> None:
    cell.faults.inject("tracker", "asleep", duration_s=0.1 * SCALE)
    with pytest.raises(NotReadyError):
        tracker.measure()


def test_disconnect_without_reconnect(cell: Any, server: T2saServer) -> None:
    with open_tracker("t2sa", {"url": server.url, **FAST, "reconnect": False}) as tr:
        cell.faults.inject("tracker", "disconnect")
        with pytest.raises(ConnectionLostError):
            tr.measure()


def test_a_site_dialect_is_a_configuration_change(tmp_path: Path, cell: Any) -> None:
    path = tmp_path / "site.toml"
    path.write_text('[t2sa.commands]\nmeasure_mode = ""\nlock_state = ""\n'
                    '[t2sa.names]\ngroup = "CELL1"\npoint_prefix = "Q"\n')
    with T2saServer(cell, laser="LON") as srv, \
            open_tracker("t2sa", {"url": srv.url, **FAST, "dialect_file": str(path)}) as tr:
        true_point(tr, cell)
        assert tr.lock_state() is LockState.UNKNOWN
        sent = [t for _, d, t in srv.mock.transcript if d == "rx"]
    assert "!MEAS_SINGLE_POINT:A;CELL1;Q1" in sent and not any(s.startswith("!MODE") for s in sent)


def test_dialect_validation(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"commands\.measur"):
        Dialect.load({"commands": {"measur": "!X"}})
    with pytest.raises(ConfigError, match="named groups"):
        Dialect.load({"replies": {"point": r"result (\S+)"}})
    with pytest.raises(ConfigError, match="bad template"):
        Dialect.load({"commands": {"search": "!FIND:{where}"}})
    bad = tmp_path / "bad.toml"
    bad.write_text("[t2sa\n")
    with pytest.raises(ConfigError, match=r"bad\.toml"):
        Dialect.from_file(bad)
    with pytest.raises(ConfigError, match=r"\[tracker\]\.port: unknown option"):
        T2saTracker.from_options({"url": "loop://", "port": 1})


def test_persistent_garbage_is_a_protocol_error(cell: Any) -> None:
    with T2saServer(cell, laser="LON") as srv, open_tracker("t2sa", {"url": srv.url, **FAST}) as tr:
        cell.faults.inject("tracker", "truncate", count=2, keep=3)  # "ACK" then nothing
        with pytest.raises(ProtocolError):
            tr.command("status")
        assert tr.command("status").code == 300
