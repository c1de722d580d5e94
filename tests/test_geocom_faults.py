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
from robcal.mocks.devices.geocom_server import GeoComServer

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
def test_truncated_anywhere_is_never_a_point(keep: int, cell: Any, server: GeoComServer,
                                             tracker: GeoComTracker) -> None:
    for n in range(1, 5):  # hits each request of a measurement in turn
        cell.faults.inject("tracker", "truncate", keep=keep)
        assert_true_point(tracker, cell)
        # the fault fired: a reply went out cut short (not longer than keep, shorter than it was)
        assert len(server.mock.faults_applied) == n
        kind, before, sent = server.mock.faults_applied[-1]
        assert kind == "truncate" and len(sent) < len(before) and len(sent) <= keep + 2
        assert before.startswith(sent[:-2])


def test_a_valid_looking_garble_is_caught_by_the_crc(cell: Any, server: GeoComServer,
                                                     tracker: GeoComTracker) -> None:
    """One digit of a value changed: the line still parses; the CRC catches it."""
    assert tracker.crc_enabled
    for n in range(1, 5):
        cell.faults.inject("tracker", "garble")
        assert_true_point(tracker, cell)
        kind, before, sent = server.mock.faults_applied[-1]
        assert kind == "garble" and len(sent) == len(before) and sent != before
        diff = [i for i in range(len(sent)) if sent[i] != before[i]]
        assert len(diff) == 1 and chr(sent[diff[0]]).isdigit() and chr(before[diff[0]]).isdigit()
        assert len(server.mock.faults_applied) == n


def test_junk_without_crc_is_still_detected(cell: Any, server: GeoComServer) -> None:
    """Without the CRC only a garble that breaks the syntax can be detected (a changed digit
    cannot: that is why the driver negotiates the CRC by default)."""
    with open_tracker("geocom", {"url": server.url, "timeout_s": 1.0, "crc": "off"}) as tr:
        assert not tr.crc_enabled
        for _ in range(4):
            cell.faults.inject("tracker", "garble", mode="junk")
            assert_true_point(tr, cell)
        assert [k for k, _, _ in server.mock.faults_applied] == ["garble"] * 4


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
