"""One format module (the measurements CSV written by a run is the one ``robcal solve`` reads)
and the pairs fit beside ``calibrate()``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robcal.geometry import Pose
from robcal.procedure.outputs.formats import (
    MEASUREMENT_COLUMNS,
    dumps_json,
    read_measurements,
    read_pairs,
    write_measurements_csv,
)
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver.calibrate import PHASES
from robcal.solver.pairs import fit_pairs

ROOT = Path(__file__).resolve().parents[1]
TABLE1 = ROOT / "configs" / "examples" / "paper_table1_pairs.csv"


def _point(phase: str, i: int, pose: Pose, xyz: list[float]) -> MeasuredPoint:
    return MeasuredPoint(phase=phase, index=i, label=f"{phase}[{i}]", repeat=0, base_from_flange=pose,
                         joints_rad=np.zeros(6), tracker_mm=np.array(xyz), robot={}, tracker={})


def test_a_written_measurements_csv_reads_back_row_for_row(tmp_path: Path) -> None:
    poses = [Pose.from_kuka(1000.0 + 10 * i, -5.0 * i, 900.0, 10.0 * i, 80.0, -30.0)
             for i in range(len(PHASES))]
    points = [_point(ph, i, p, [3000.0 + i, 100.0 - i, 700.5])
              for i, (ph, p) in enumerate(zip(PHASES, poses, strict=True))]
    path = write_measurements_csv(points, tmp_path / "m.csv")
    assert path.read_text().splitlines()[0] == ",".join(MEASUREMENT_COLUMNS)
    m = read_measurements(str(path))
    assert m.phases == PHASES and m.lines == tuple(range(2, 2 + len(PHASES)))
    np.testing.assert_allclose(m.flange_mm, [p.translation_mm for p in poses], atol=1e-6)
    dots = np.sum(m.quat_wxyz * np.array([p.quat_wxyz() for p in poses]), axis=1)
    np.testing.assert_allclose(np.abs(dots), 1.0, atol=1e-12)
    np.testing.assert_allclose(m.tracker_mm[:, 0], 3000.0 + np.arange(len(PHASES)))


def test_json_is_written_without_nan_and_with_numpy_as_lists() -> None:
    doc = json.loads(dumps_json({"a": np.array([1.0, np.nan]), "b": np.float64(np.inf), 3: (np.int64(2),)}))
    assert doc == {"a": [1.0, None], "b": None, "3": [2]}


def test_fit_pairs_solves_the_papers_table_1_with_the_cross_check() -> None:
    robot, tracker, lines = read_pairs(str(TABLE1))
    res = fit_pairs(robot, tracker)
    assert res.fit.n_points == 30 and lines[0] == 5
    assert res.fit.rmse_mm == pytest.approx(0.6728, abs=5e-5)  # the README's figure
    assert res.check is not None and res.check.other == "cayley" and res.other is not None
    assert res.other.rmse_mm > res.fit.rmse_mm  # the least-squares optimum beats the paper's fit
    keys = res.checks_dict()
    assert keys["cross_check"]["other_rmse_mm"] == res.other.rmse_mm and keys["monte_carlo"] is None
    plain = fit_pairs(robot, tracker, method="kabsch", monte_carlo=20, seed=1)
    assert plain.check is None and plain.monte_carlo is not None and plain.monte_carlo.draws == 20
