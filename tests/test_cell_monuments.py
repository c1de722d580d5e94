"""The simulated cell's monuments: a seeded new place of the tracker per placement, the truth
consistent in the cell frame, a nest in the head's view replaces the robot's reflector, bumps."""

from __future__ import annotations

import numpy as np
import pytest

from robcal.errors import ConfigError
from robcal.geometry import Pose
from robcal.mocks.cell.world import Cell

NESTS = {"M1": [-500.0, -1500.0, 200.0], "M2": [3500.0, -1200.0, 0.0], "M3": [3000.0, 3000.0, 1500.0]}


def cell(**mon) -> Cell:
    table = {"seed": 3, "truth": {"tracker_from_base": {"translation_mm": [4000.0, 1400.0, 600.0],
                                                        "kuka_abc_deg": [-160.0, 0.0, 0.0]}},
             "monuments": {"cell_from_base": {"translation_mm": [1000.0, 500.0, 0.0],
                                              "kuka_abc_deg": [10.0, 0.0, 0.0]},
                           "points": dict(NESTS), **mon}}
    return Cell.from_table(table)


def test_placement_moves_the_tracker_not_the_cell():
    c0, c5, c5b = cell(), cell(placement=5), cell(placement=5)
    cfb = Pose.from_kuka(1000.0, 500.0, 0.0, 10.0, 0.0, 0.0)
    for c in (c0, c5):
        m = c.monuments
        assert np.allclose(m.cell_from_base.matrix, cfb.matrix)
        assert np.allclose((m.tracker_from_cell @ m.cell_from_base).matrix, c.truth.tracker_from_base.matrix)
    assert np.allclose(c0.truth.tracker_from_base.matrix,
                       Pose.from_kuka(4000.0, 1400.0, 600.0, -160.0, 0.0, 0.0).matrix)
    assert not np.allclose(c5.truth.tracker_from_base.matrix, c0.truth.tracker_from_base.matrix)
    assert np.allclose(c5.truth.tracker_from_base.matrix, c5b.truth.tracker_from_base.matrix)  # seeded


def test_a_nest_in_view_is_what_the_tracker_sees_and_bumps_move_it():
    c = cell(placement=2, bumped_mm={"M2": [0.0, 0.0, 1.0]}, base_moved_mm=[0.0, 0.2, 0.0])
    m = c.monuments
    robot = c.reflector_true_tracker_mm()
    c.aim_head(m.tracker_mm("M1") * 0.999)
    assert np.allclose(c.reflector_true_tracker_mm(), m.tracker_mm("M1"))
    assert np.allclose(m.points_cell_mm["M2"], np.asarray(NESTS["M2"]) + np.array([0.0, 0.0, 1.0]))
    c.bump_monument("M1", [0.5, 0.0, 0.0])
    assert np.allclose(m.points_cell_mm["M1"], np.asarray(NESTS["M1"]) + np.array([0.5, 0.0, 0.0]))
    c.aim_head(robot)  # back to the robot: its reflector again
    assert np.allclose(c.reflector_true_tracker_mm(), robot)
    assert m.cell_from_base.translation_mm[1] == pytest.approx(500.2)


def test_config_errors():
    with pytest.raises(ConfigError, match="at least 3 nests"):
        cell(points={"A": [0, 0, 0], "B": [1, 0, 0]})
    with pytest.raises(ConfigError, match="no such nest"):
        cell(bumped_mm={"M9": [0, 0, 1]})
