"""The [mock] TOML table: strict validation, errors naming the file and the key, shipped configs."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from robcal.errors import ConfigError
from robcal.mocks.cell.world import Cell

CELLS = Path(__file__).resolve().parents[1] / "configs" / "cells"


@pytest.mark.parametrize(("table", "pattern"), [
    ({"sed": 1}, r"^\[mock\]\.sed: unknown key"),
    ({"seed": -1}, r"\[mock\]\.seed: expected an integer >= 0, got -1"),
    ({"seed": 1.5}, r"\[mock\]\.seed: expected an integer"),
    ({"time_scale": 0}, r"\[mock\]\.time_scale: expected a number > 0, got 0"),
    ({"tracker": {"range_sigma_um": -1}},
     r"\[mock\.tracker\]\.range_sigma_um: expected a number >= 0, got -1"),
    ({"tracker": {"range_sigma_um": "5"}}, r"\[mock\.tracker\]\.range_sigma_um: expected a finite number"),
    ({"tracker": {"outlier_rate": True}}, r"\[mock\.tracker\]\.outlier_rate: expected a finite number"),
    ({"tracker": {"outlier_rate": 2.0}}, r"\[mock\.tracker\]\.outlier_rate: expected a number in \[0, 1\]"),
    ({"tracker": {"range_sigma": 5}},
     r"\[mock\.tracker\]\.range_sigma: unknown key \(known keys here: .*range_sigma_um"),
    ({"tracker": {"auto_relock": "yes"}}, r"\[mock\.tracker\]\.auto_relock: expected true or false"),
    ({"tracker": {"min_range_m": 70.0}}, r"\[mock\.tracker\]\.min_range_m: must be below max_range_m"),
    ({"tracker": {"configured_reflector": "RRR2"}}, r"configured_reflector: expected one of 'RRR1\.5'"),
    ({"tracker": 3}, r"\[mock\.tracker\]: expected a table, got int"),
    ({"robot": {"model": "kr17"}},
     r"\[mock\.robot\]\.model: expected one of 'kr16_2', 'piper', 'ur5e', got 'kr17'"),
    ({"robot": {"home_joints_deg": [0, 0, 0]}}, r"\[mock\.robot\]\.home_joints_deg: expected a list of 6"),
    ({"robot": {"home_joints_deg": [0, -90, 90, 0, 140, 0]}},
     r"\[mock\.robot\]\.home_joints_deg: outside the joint limits: joint 5 = 140"),
    ({"robot": {"link_error_sigma_mm": math.inf}}, r"link_error_sigma_mm: expected a finite number"),
    ({"truth": {"tcp_mm": [1, 2]}}, r"\[mock\.truth\]\.tcp_mm: expected a list of 3 finite numbers"),
    ({"truth": {"reflector_facing": [0, 0, 0]}}, r"\[mock\.truth\]\.reflector_facing: expected a non-zero"),
    ({"truth": {"tracker_from_base": {"kuka_abc_deg": [0, 0, 0]}}},
     r"\[mock\.truth\.tracker_from_base\]\.translation_mm: missing"),
    ({"truth": {"tracker_from_base": {"translation_mm": [0, 0, 0], "kuka_abc_deg": [0, 0, 0],
                                      "rotvec_rad": [0, 0, 0]}}},
     r"\[mock\.truth\.tracker_from_base\]: give exactly one rotation"),
    ({"truth": {"tracker_from_base": {"translation_mm": [0, 0, 0], "quat_wxyz": [1, 1, 0, 0]}}},
     r"\[mock\.truth\.tracker_from_base\]\.quat_wxyz: quaternion .* unit norm"),
    ({"truth": {"tracker_from_base": {"translation_mm": [0, 0, 0], "kuka_abc": [0, 0, 0]}}},
     r"give exactly one rotation"),
    ({"occlusions": [{"kind": "cone"}]}, r"\[\[mock\.occlusions\]\] #1\.kind: expected one of"),
    ({"occlusions": [{"kind": "sphere", "center_mm": [1, 2, 3]}]},
     r"\[\[mock\.occlusions\]\] #1\.radius_mm: missing"),
    ({"occlusions": [{"kind": "window", "start_s": 3.0, "end_s": 4.0}, {"kind": "window", "start_s": 3.0}]},
     r"\[\[mock\.occlusions\]\] #2\.end_s: missing"),
    ({"occlusions": [{"kind": "box", "min_mm": [0, 0, 0], "max_mm": [1, -1, 1]}]},
     r"#1\.max_mm: must exceed min_mm"),
    ({"occlusions": {"kind": "box"}}, r"\[mock\]\.occlusions: expected an array of tables"),
    ({"faults": [{"target": "laser", "kind": "beam_break"}]},
     r"\[\[mock\.faults\]\] #1\.target: expected one of"),
    ({"faults": [{"target": "tracker", "kind": "garble", "count": 0}]},
     r"#1\.count: expected an integer >= 1"),
    ({"faults": [{"target": "tracker", "kind": "garble", "every": 2}]}, r"#1\.every: unknown key"),
])
def test_bad_tables_raise_config_error_naming_the_key(table: dict, pattern: str) -> None:
    with pytest.raises(ConfigError, match=pattern):
        Cell.from_table(table)


def test_errors_name_the_file(tmp_path: Path) -> None:
    f = tmp_path / "cell.toml"
    f.write_text("[mock]\nseed = 1\n[mock.tracker]\nrange_sigma_um = -2.0\n")
    where = re.escape(str(f))
    with pytest.raises(ConfigError,
                       match=rf"^{where}: \[mock\.tracker\]\.range_sigma_um: expected a number >= 0"):
        Cell.from_file(f)
    f.write_text("[mock]\nseed = \n")
    with pytest.raises(ConfigError, match=rf"^{where}: not valid TOML"):
        Cell.from_file(f)
    f.write_text("[robot]\nseed = 1\n")
    with pytest.raises(ConfigError, match=rf"^{where}: no \[mock\] table"):
        Cell.from_file(f)
    with pytest.raises(ConfigError, match="cannot read"):
        Cell.from_file(tmp_path / "missing.toml")
    # an embedding config names its own place
    with pytest.raises(ConfigError, match=r"^run\.toml: \[run\.mock\.robot\]\.model"):
        Cell.from_table({"robot": {"model": "x"}}, where="[run.mock]", file="run.toml")


def test_a_full_table_round_trips_into_the_truth(tmp_path: Path) -> None:
    f = tmp_path / "cell.toml"
    f.write_text("""
[mock]
seed = 12
time_scale = 50.0

[mock.robot]
model = "kr16_2"
home_joints_deg = [0.0, -90.0, 90.0, 0.0, 10.0, 0.0]
joint_offset_sigma_deg = 0.0
link_error_sigma_mm = 0.0
repeatability_mm = 0.0

[mock.truth]
tcp_mm = [1.0, 2.0, 100.0]
reflector_facing = [0.0, 0.0, 2.0]
acceptance_half_angle_deg = 25.0

[mock.truth.tracker_from_base]
translation_mm = [3000.0, 500.0, -1200.0]
kuka_abc_deg = [-170.0, 0.0, 0.0]

[mock.tracker]
warm_up_s = 30.0

[[mock.occlusions]]
kind = "window"
start_s = 100.0
end_s = 101.0

[[mock.faults]]
target = "tracker"
kind = "garble"
count = 2
at_s = 5.0
params = { byte = 3 }
""")
    cell = Cell.from_file(f)
    assert cell.seed == 12 and cell.clock.time_scale == 50.0 and cell.source == str(f)
    np.testing.assert_allclose(cell.truth.tcp_mm, [1.0, 2.0, 100.0])
    np.testing.assert_allclose(cell.truth.reflector_facing_flange, [0.0, 0.0, 1.0])
    assert cell.truth.acceptance_half_angle_rad == pytest.approx(math.radians(25.0))
    assert cell.truth.tracker_from_base.to_kuka()[3] == pytest.approx(-170.0)
    np.testing.assert_allclose(cell.robot.home_joints_rad, np.radians([0, -90, 90, 0, 10, 0]))
    # zero errors: the true arm is the nominal one
    q = cell.robot.joints_rad
    np.testing.assert_allclose(cell.robot.flange_true().matrix, cell.robot.flange_nominal().matrix,
                               atol=1e-12)
    assert not cell.tracker.warmed_up()
    (fault,) = cell.faults.pending("tracker", "garble")
    assert fault.count == 2 and fault.at_s == 5.0 and fault.params == {"byte": 3}
    assert cell.robot.true.fk(q).matrix.tolist() == cell.robot.nominal.fk(q).matrix.tolist()


@pytest.mark.parametrize("name", ["kr16_paper_cell.toml", "ur5e_cell.toml"])
def test_shipped_cells_load_and_see_the_reflector(name: str) -> None:
    cell = Cell.from_file(CELLS / name)
    cell.clock.advance(cell.tracker.spec.warm_up_s + 1.0)
    assert cell.tracker.warmed_up()
    if cell.tracker.lock_state() != "locked":
        assert cell.tracker.search()
    assert cell.tracker.measure(1.0).status in ("ok", "beam_broken")  # beam_broken: re-lock in progress
    cell.clock.advance(2.0)
    r = cell.tracker.measure(1.0)
    assert r.status == "ok", r.message
    assert np.linalg.norm(r.xyz_mm - cell.reflector_true_tracker_mm()) < 0.2


def test_paper_cell_reproduces_table_1_point_1_at_home() -> None:
    # the paper's Table 1 point 1 is the KR 16-2 at HOME: base (1160.97, -60.71, 1332.46) mm,
    # measured (1555.48, -889.29, 579.13) mm in the tracker frame
    cell = Cell.from_file(CELLS / "kr16_paper_cell.toml")
    tcp_b = cell.robot.flange_nominal().apply(cell.truth.tcp_mm)
    np.testing.assert_allclose(tcp_b, [1160.9726, -60.7142, 1332.4611], atol=1e-3)
    cell.clock.advance(3600.0)
    w = cell.tracker.true_weather()
    cell.tracker.set_environment(w.temp_c, w.pressure_hpa, w.humidity_pct)
    assert cell.tracker.search()
    cell.clock.advance(2.0)
    r = cell.tracker.measure(2.0)
    assert r.status == "ok", r.message
    assert np.linalg.norm(r.xyz_mm - [1555.4806, -889.2862, 579.1305]) < 1.5  # the arm's own error
