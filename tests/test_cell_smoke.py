"""The cell's contract in one quick pass: what the mocks code against."""

from __future__ import annotations

import math

import numpy as np

from robcal.mocks.cell.world import Cell, SimReading, polar_to_xyz, xyz_to_polar


def test_default_cell_contract() -> None:
    cell = Cell.default(seed=0, robot="kr16_2", time_scale=50)
    assert cell.seed == 0 and cell.clock.time_scale == 50
    assert isinstance(cell.rng, np.random.Generator)
    assert cell.tracker.lock_state() == "locked" and cell.tracker.warmed_up()
    r = cell.tracker.measure(1.0)
    assert isinstance(r, SimReading) and r.status == "ok"
    np.testing.assert_allclose(r.xyz_mm, polar_to_xyz(r.hz_rad, r.v_rad, r.distance_mm), atol=1e-9)
    truth = cell.reflector_true_tracker_mm()
    assert np.linalg.norm(r.xyz_mm - truth) < 0.1
    expect = cell.truth.tracker_from_base.apply(cell.robot.flange_true().apply(cell.truth.tcp_mm))
    np.testing.assert_allclose(truth, expect)
    q = cell.robot.home_joints_rad + np.radians([10, 5, -5, 0, 20, 30])
    cell.robot.set_joints(q)
    np.testing.assert_allclose(cell.robot.joints_rad, q)
    assert np.linalg.norm(cell.robot.flange_nominal().translation_mm
                          - cell.robot.flange_true().translation_mm) < 2.0


def test_polar_convention() -> None:
    # Hz clockwise from +y towards +x, V zenith
    np.testing.assert_allclose(polar_to_xyz(0.0, math.pi / 2, 1000.0), [0, 1000, 0], atol=1e-9)
    np.testing.assert_allclose(polar_to_xyz(math.pi / 2, math.pi / 2, 1000.0), [1000, 0, 0], atol=1e-9)
    np.testing.assert_allclose(polar_to_xyz(0.0, 0.0, 1000.0), [0, 0, 1000], atol=1e-9)
    hz, v, d = xyz_to_polar([-1000.0, -1000.0, -500.0])
    assert 0 <= hz < 2 * math.pi and abs(hz - math.radians(225)) < 1e-12
    np.testing.assert_allclose(polar_to_xyz(hz, v, d), [-1000.0, -1000.0, -500.0], atol=1e-9)


def test_beam_break_fault() -> None:
    cell = Cell.default(seed=3, time_scale=50)
    cell.faults.inject("tracker", "beam_break")
    r = cell.tracker.measure(0.5)
    assert r.status == "beam_broken" and math.isnan(r.distance_mm)
    assert cell.tracker.lock_state() == "none"
    assert cell.tracker.search() and cell.tracker.lock_state() == "locked"
    assert cell.tracker.measure(0.5).status == "ok"
