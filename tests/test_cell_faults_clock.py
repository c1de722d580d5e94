"""FaultInjector (counted and windowed faults, consumed once, thread-safe) and SimClock."""

from __future__ import annotations

import itertools
import threading

import numpy as np
import pytest

from robcal.mocks.cell.clock import SimClock
from robcal.mocks.cell.world import Cell, FaultInjector


def test_counted_faults_are_consumed_once_each() -> None:
    clock = SimClock(1.0)
    fi = FaultInjector(clock)
    f = fi.inject("tracker", "garble", count=2, byte=5)
    assert fi.active("tracker", "garble") is None  # counted faults are not windows
    assert fi.take("tracker", "bad_crc") is None and fi.take("robot", "garble") is None
    a, b = fi.take("tracker", "garble"), fi.take("tracker", "garble")
    assert a is f and b is f and f.params == {"byte": 5} and f.taken == 2
    assert fi.take("tracker", "garble") is None
    assert [x.kind for _, x in fi.history] == ["garble", "garble"]
    assert fi.pending() == []


def test_scheduled_and_window_faults() -> None:
    clock = SimClock(1.0)
    fi = FaultInjector(clock)
    fi.inject("robot", "drop", at_s=10.0)
    w = fi.inject("tracker", "busy", at_s=5.0, duration_s=2.0)
    assert fi.take("robot", "drop") is None  # not yet
    assert fi.active("tracker", "busy") is None
    clock.advance(5.5)
    assert fi.active("tracker", "busy") is w and fi.active("tracker", "busy") is w  # not consumed
    assert fi.take("tracker", "busy") is None  # windows are not taken
    assert fi.hit("tracker", "busy") is w
    assert fi.overlapping("tracker", "busy", 0.0, 5.1) is w
    assert fi.overlapping("tracker", "busy", 0.0, 4.9) is None
    clock.advance(2.0)
    assert fi.active("tracker", "busy") is None
    assert fi.take("robot", "drop") is None
    clock.advance(3.0)
    assert fi.hit("robot", "drop") is not None and fi.take("robot", "drop") is None
    g = fi.inject("tracker", "disconnect", count=3)
    assert fi.cancel(g) and fi.take("tracker", "disconnect") is None


def test_inject_rejects_bad_arguments() -> None:
    fi = FaultInjector(SimClock(1.0))
    with pytest.raises(ValueError, match="target"):
        fi.inject("laser", "beam_break")
    with pytest.raises(ValueError, match="count"):
        fi.inject("tracker", "beam_break", count=0)
    with pytest.raises(ValueError, match="duration_s"):
        fi.inject("tracker", "beam_break", duration_s=-1.0)


def test_faults_are_thread_safe() -> None:
    fi = FaultInjector(SimClock(1.0))
    fi.inject("tracker", "late_reply", count=500)
    got: list[int] = []
    lock = threading.Lock()

    def worker() -> None:
        n = 0
        while fi.take("tracker", "late_reply") is not None:
            n += 1
        with lock:
            got.append(n)

    threads = [threading.Thread(target=worker) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10.0)
    assert sum(got) == 500 and len(fi.history) == 500


def test_config_scheduled_fault_reaches_the_tracker() -> None:
    cell = Cell.from_table({"seed": 1, "faults": [
        {"target": "tracker", "kind": "beam_break", "at_s": 3.0, "duration_s": 1.0}]})
    assert cell.tracker.measure(0.5).status == "ok"
    cell.clock.advance(3.2)
    assert cell.tracker.measure(0.1).status == "beam_broken" and cell.tracker.lock_state() == "none"


def test_clock_scales_time_and_is_monotonic() -> None:
    clock = SimClock(50.0)
    t0 = clock.now()
    clock.sleep(1.0)  # 1 simulated second = 20 ms of wall time (bench/, not a timed test)
    assert clock.now() - t0 >= 1.0
    assert clock.to_wall_s(1.0) == pytest.approx(0.02)
    clock.sleep_until(clock.now() + 0.5)
    assert clock.to_wall_s(5.0) == pytest.approx(0.1)
    before = clock.now()
    assert clock.advance(100.0) >= before + 100.0
    with pytest.raises(ValueError, match="cannot go back"):
        clock.advance(-1.0)
    clock.time_scale = 1.0  # continuous across a change of scale
    assert clock.now() >= before + 100.0 and clock.time_scale == 1.0
    with pytest.raises(ValueError, match="positive finite"):
        SimClock(0.0)
    seen: list[list[float]] = [[] for _ in range(4)]

    def reader(k: int) -> None:
        for _ in range(2000):
            seen[k].append(clock.now())

    threads = [threading.Thread(target=reader, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10.0)
    for s in seen:
        assert all(b >= a for a, b in itertools.pairwise(s))


def test_a_fault_after_readings_waits_for_the_tracker_s_good_readings() -> None:
    """``after_readings`` holds a counted fault back until the tracker's N-th good reading, however
    much simulated time has passed; a window cannot wait for readings."""
    clock = SimClock(1.0)
    fi = FaultInjector(clock)
    f = fi.inject("robot", "controller_stop", at_s=0.0, after_readings=3)
    clock.advance(1000.0)
    for _ in range(2):
        fi.reading_given()
        assert fi.take("robot", "controller_stop") is None
    fi.reading_given()
    assert fi.take("robot", "controller_stop") is f and fi.pending() == []
    with pytest.raises(ValueError, match="after_readings"):
        fi.inject("robot", "drop", duration_s=1.0, after_readings=2)
    with pytest.raises(ValueError, match="after_readings"):
        fi.inject("robot", "drop", after_readings=-1)


def test_the_sim_tracker_counts_only_good_readings() -> None:
    cell = Cell.default(seed=3)
    cell.set_static_reflector(np.array([2100.0, -1300.0, 350.0]))
    assert cell.tracker.search()
    cell.clock.advance(cell.tracker.spec.warm_up_s + 1.0)
    cell.faults.inject("tracker", "beam_break", count=1)
    f = cell.faults.inject("robot", "controller_stop", after_readings=2)
    assert cell.tracker.measure(0.5).status == "beam_broken"
    assert cell.faults.readings == 0
    assert cell.tracker.search()
    assert cell.tracker.measure(0.5).status == "ok" and cell.faults.readings == 1
    assert cell.faults.take("robot", "controller_stop") is None
    assert cell.tracker.measure(0.5).status == "ok"
    assert cell.faults.take("robot", "controller_stop") is f
