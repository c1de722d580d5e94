"""The cell's parts apart: ``[mock].seed_arm``, ``seed_tracker`` and ``seed_noise`` (docs/cell.md,
"Reproducibility"). The same arm measured twice with fresh noise; ``seed`` alone (or each part's
seed equal to it) draws exactly what it drew before the parts had their own seeds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from robcal.errors import ConfigError
from robcal.mocks.cell.world import Cell

POSE_B = np.radians([25.0, -80.0, 95.0, 0.0, 10.0, 0.0])


def table(**seeds: int) -> dict:
    """A KR 16-2 cell with a random default geometry (the layout's draws) and axis tilts."""
    return {"seed": 5, **seeds, "time_scale": 50.0,
            "robot": {"model": "kr16_2", "axis_tilt_sigma_deg": 0.01},
            "truth": {"tcp_mm": [12.0, -8.0, 95.0], "acceptance_half_angle_deg": 90.0}}


def readings(cell: Cell, n: int = 4) -> np.ndarray:
    """n measurements at two poses (the robot's repeatability and the tracker's noise in them)."""
    out = []
    for k in range(n):
        cell.robot.set_joints(POSE_B if k % 2 else cell.robot.home_joints_rad)
        cell.clock.advance(1.0)
        r = cell.tracker.measure(0.5)
        assert r.status == "ok", r.message
        out.append(r.xyz_mm)
    return np.array(out)


def arm(cell: Cell) -> np.ndarray:
    """The true arm's forward kinematics at two poses (its drawn errors in them)."""
    return np.array([cell.robot.true.fk(q).matrix for q in (cell.robot.home_joints_rad, POSE_B)])


def systematics(cell: Cell) -> np.ndarray:
    return np.array(dataclasses.astuple(cell.truth.tracker_systematics))


def test_the_parts_seeds_default_to_seed_and_change_nothing():
    plain, same = Cell.from_table(table()), Cell.from_table(table(seed_arm=5, seed_tracker=5, seed_noise=5))
    assert plain.seeds == same.seeds == {"arm": 5, "tracker": 5, "noise": 5}
    np.testing.assert_array_equal(arm(plain), arm(same))
    np.testing.assert_array_equal(systematics(plain), systematics(same))
    np.testing.assert_array_equal(plain.truth.tracker_from_base.matrix, same.truth.tracker_from_base.matrix)
    np.testing.assert_array_equal(readings(plain), readings(same))
    assert plain.rng.random() == same.rng.random()


def test_fresh_noise_measures_the_same_cell_again():
    a, b = Cell.from_table(table()), Cell.from_table(table(seed_noise=6))
    # the same arm, tracker errors and layout ...
    np.testing.assert_array_equal(arm(a), arm(b))
    np.testing.assert_array_equal(systematics(a), systematics(b))
    np.testing.assert_array_equal(a.truth.tracker_from_base.matrix, b.truth.tracker_from_base.matrix)
    np.testing.assert_array_equal(a.truth.tcp_mm, b.truth.tcp_mm)
    # ... measured with other noise: the readings differ by about the noise (µm), not more
    ra, rb = readings(a), readings(b)
    diff = np.linalg.norm(ra - rb, axis=1)
    assert np.all(diff > 0.0) and np.all(diff < 0.2), diff


def test_each_part_follows_its_own_seed():
    base = Cell.from_table(table())
    other_arm = Cell.from_table(table(seed_arm=7))
    other_tracker = Cell.from_table(table(seed_tracker=7))
    as_seed7 = Cell.from_table({**table(), "seed": 7})
    # another arm, the same tracker; another tracker, the same arm
    assert np.abs(arm(other_arm) - arm(base)).max() > 1e-3
    np.testing.assert_array_equal(systematics(other_arm), systematics(base))
    assert np.abs(systematics(other_tracker) - systematics(base)).max() > 0.0
    np.testing.assert_array_equal(arm(other_tracker), arm(base))
    # a part's seed draws what `seed` = that value gives that part
    np.testing.assert_array_equal(arm(other_arm), arm(as_seed7))
    np.testing.assert_array_equal(systematics(other_tracker), systematics(as_seed7))
    # the layout's random defaults stay with `seed`
    np.testing.assert_array_equal(other_arm.truth.tracker_from_base.matrix,
                                  base.truth.tracker_from_base.matrix)


@pytest.mark.parametrize(("key", "value", "message"), [
    ("seed_nosie", 3, r"\[mock\]\.seed_nosie: unknown key .*seed_noise"),
    ("seed_noise", -1, r"\[mock\]\.seed_noise: expected an integer >= 0, got -1"),
    ("seed_arm", 1.5, r"\[mock\]\.seed_arm: expected an integer, got 1.5"),
    ("seed_tracker", True, r"\[mock\]\.seed_tracker: expected an integer, got True"),
])
def test_bad_seeds_are_refused_naming_the_field(key, value, message):
    with pytest.raises(ConfigError, match=message):
        Cell.from_table({**table(), key: value}, file="cells/a.toml")


def test_a_check_against_the_mocks_draws_fresh_noise_unless_told():
    """``robcal check --dry-run``'s noise seed (docs/check.md): ``--seed-noise`` wins; a config
    that sets ``[mock].seed_noise`` keeps it (None: the mocks read it); else a fresh one per check."""
    from pathlib import Path

    from robcal.procedure.run.dryrun import check_noise_seed
    from robcal.procedure.setup.config import load_config

    cfg = load_config(str(Path(__file__).parent / "procedure_data" / "modbus_small.toml"))
    assert "seed_noise" not in cfg.mock
    fresh = {check_noise_seed(cfg, None) for _ in range(5)}
    assert len(fresh) == 5 and all(isinstance(s, int) and s >= 0 for s in fresh)
    assert check_noise_seed(cfg, 17) == 17
    pinned = dataclasses.replace(cfg, mock={**cfg.mock, "seed_noise": 3})
    assert check_noise_seed(pinned, None) is None and check_noise_seed(pinned, 4) == 4
    with pytest.raises(ConfigError, match="--seed-noise: expected an integer >= 0, got -2"):
        check_noise_seed(cfg, -2)
