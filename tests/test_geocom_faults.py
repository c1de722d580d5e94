"""Every injected tracker fault gives its typed error or a documented recovery in the GeoCOM
driver, and never a wrong point. Faults go through ``cell.faults`` only."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from test_geocom_standin_cell import real_cell_or_standin

from robcal.drivers.geocom import GeoComTracker
from robcal.drivers.registry import open_tracker
from robcal.errors import (
    BeamBrokenError,
    BusyError,
    ConnectionLostError,
    DeviceTimeoutError,
    NoTargetError,
    NotReadyError,
)
from robcal.mocks.geocom_server import GeoComServer

TOL_MM = 0.5
SCALE = 500.0


@pytest.fixture
def cell() -> Any:
    c = real_cell_or_standin(seed=5, time_scale=SCALE)
    c.set_static_reflector(np.array([-900.0, 2700.0, 600.0]))
    return c


@pytest.fixture
def server(cell: Any) -> Iterator[GeoComServer]:
    with GeoComServer(cell) as srv:
        yield srv


@pytest.fixture
def tracker(server: GeoComServer) -> Iterator[GeoComTracker]:
    with open_tracker("geocom", {"url": server.url, "timeout_s": 1.0, "busy_backoff_s": 0.01}) as tr:
        yield tr


def assert_true_point(tr: GeoComTracker, cell: Any) -> None:
    m = tr.measure()
    assert np.linalg.norm(m.xyz_mm - cell.reflector_true_tracker_mm()) < TOL_MM


# recoveries: the measurement still succeeds, with the true point
@pytest.mark.parametrize("kind", ["busy", "garble", "truncate", "bad_crc", "disconnect", "asleep"])
def test_recovered_faults(kind: str, cell: Any, tracker: GeoComTracker) -> None:
    cell.faults.inject("tracker", kind)
    assert_true_point(tracker, cell)
    assert not cell.faults.pending("tracker", kind)  # the fault was really exercised


@pytest.mark.parametrize("keep", [5, 12, 20, 30, 40])
def test_truncated_anywhere_is_never_a_point(keep: int, cell: Any, tracker: GeoComTracker) -> None:
    for _ in range(4):  # hits each request of a measurement in turn
        cell.faults.inject("tracker", "truncate", keep=keep)
        assert_true_point(tracker, cell)


def test_garble_without_crc_is_still_detected(cell: Any, server: GeoComServer) -> None:
    with open_tracker("geocom", {"url": server.url, "timeout_s": 1.0, "crc": "off"}) as tr:
        assert not tr.crc_enabled
        for _ in range(4):
            cell.faults.inject("tracker", "garble")
            assert_true_point(tr, cell)


def test_persistent_busy_is_busy_error(cell: Any, tracker: GeoComTracker) -> None:
    cell.faults.inject("tracker", "busy", count=10)
    with pytest.raises(BusyError):
        tracker.measure()
    cell.faults.clear()
    assert_true_point(tracker, cell)


def test_late_reply_times_out_then_resynchronises(cell: Any, tracker: GeoComTracker) -> None:
    cell.faults.inject("tracker", "late_reply", delay_s=1.5 * SCALE)  # 1.5 s wall > 1 s timeout
    with pytest.raises(DeviceTimeoutError):
        tracker.measure()
    assert_true_point(tracker, cell)  # the stale reply (old TrId) is discarded
    assert tracker.stale_replies >= 1


def test_disconnect_without_reconnect_is_connection_lost(cell: Any, server: GeoComServer) -> None:
    with open_tracker("geocom", {"url": server.url, "timeout_s": 1.0, "reconnect": False}) as tr:
        cell.faults.inject("tracker", "disconnect")
        with pytest.raises(ConnectionLostError):
            tr.measure()


def test_asleep_window_is_not_ready(cell: Any, tracker: GeoComTracker) -> None:
    cell.faults.inject("tracker", "asleep", duration_s=0.2 * SCALE)
    with pytest.raises(NotReadyError) as err:
        tracker.measure()
    assert err.value.code == 3108


def test_beam_break_is_beam_broken(cell: Any, tracker: GeoComTracker) -> None:
    cell.faults.inject("tracker", "beam_break")
    with pytest.raises(BeamBrokenError) as err:
        tracker.measure()
    assert err.value.code == 1285
    tracker.search()
    assert_true_point(tracker, cell)


def test_no_target_is_no_target(cell: Any, tracker: GeoComTracker) -> None:
    cell.faults.inject("tracker", "no_target")
    with pytest.raises(NoTargetError) as err:
        tracker.measure()
    assert err.value.code in (8710, 1292)
    assert_true_point(tracker, cell)
