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


def test_a_relocation_carries_the_tracker_across_the_cell():
    """``placement = { moved_mm, turned_deg }``: the tripod carried metres away and turned; the
    tracker's new place in its old frame is exactly that, the cell (nests, base) stays put."""
    moved, turned = [-1500.0, 1000.0, 250.0], -60.0
    c0, c1 = cell(), cell(placement={"moved_mm": moved, "turned_deg": turned})
    old_from_new = c0.monuments.tracker_from_cell @ c1.monuments.tracker_from_cell.inverse()
    np.testing.assert_allclose(old_from_new.translation_mm, moved, atol=1e-9)
    c, s = np.cos(np.radians(turned)), np.sin(np.radians(turned))
    np.testing.assert_allclose(old_from_new.rotation, [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]],
                               atol=1e-12)
    assert np.allclose(c1.monuments.cell_from_base.matrix, c0.monuments.cell_from_base.matrix)
    # the nests and the base are where they were, seen from the new place
    p_old = c0.monuments.tracker_mm("M1")
    np.testing.assert_allclose(old_from_new.apply(c1.monuments.tracker_mm("M1")), p_old, atol=1e-9)
    np.testing.assert_allclose((c1.monuments.tracker_from_cell @ c1.monuments.cell_from_base).matrix,
                               c1.truth.tracker_from_base.matrix, atol=1e-9)


@pytest.mark.parametrize(("placement", "message"), [
    ({"moved_m": [1.0, 0.0, 0.0]}, r"\[mock\.monuments\.placement\]\.moved_m: unknown key"),
    ({"turned_deg": 200.0},
     r"\[mock\.monuments\.placement\]\.turned_deg: expected a number in \[-180, 180\], got 200"),
    ({"moved_mm": [1.0, 0.0]}, r"\[mock\.monuments\.placement\]\.moved_mm: expected a list of 3"),
])
def test_a_bad_relocation_is_refused_naming_the_field(placement, message):
    with pytest.raises(ConfigError, match=message):
        cell(placement=placement)
