"""ISO 9283 pose accuracy and repeatability: the cube's poses, AP/RP by hand, the tracker's own
share of RP, the plan through a check."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from procedure_fakes import FakeRobot, FakeTracker

from robcal.errors import ConfigError
from robcal.geometry import Pose
from robcal.procedure.check.iso9283 import RP_PER_SIGMA, evaluate_iso9283
from robcal.procedure.design.generate import iso9283_poses
from robcal.procedure.setup.config import load_config, parse_config
from robcal.procedure.setup.steps import MeasuredPoint

DATA = Path(__file__).parent / "procedure_data"


def config(tmp_path: Path, extra: str) -> object:
    p = tmp_path / "c.toml"
    p.write_text((DATA / "minimal.toml").read_text() + "\n" + extra)
    return load_config(p)


def test_cube_poses_sit_10_percent_of_the_diagonal_from_the_corners(tmp_path):
    cfg = config(tmp_path, "[check.iso9283]\ncycles = 3\ncube_side_mm = 300.0\n")
    poses = iso9283_poses(cfg)
    c = cfg.procedure.home.translation_mm
    assert len(poses) == 5 and np.allclose(poses[0].translation_mm, c)
    diag = 300.0 * math.sqrt(3)
    for p in poses[1:]:
        d = p.translation_mm - c
        corner = c + np.sign(d) * 150.0
        assert np.linalg.norm(p.translation_mm - corner) == pytest.approx(0.1 * diag)
        assert d[1] == pytest.approx(d[2])  # on the diagonal plane through the ±X edges
        assert np.allclose(p.rotation, cfg.procedure.home.rotation)


def point(j: int, k: int, xyz) -> MeasuredPoint:
    return MeasuredPoint(phase="iso", index=j, label=f"iso9283 P{j} cycle {k + 1}", repeat=k,
                         base_from_flange=Pose.identity(), joints_rad=np.zeros(6),
                         tracker_mm=np.asarray(xyz, dtype=float), robot={}, tracker={})


def test_ap_and_rp_by_hand(tmp_path):
    cfg = config(tmp_path, "[check.iso9283]\ncycles = 5\n")
    cal = {"tracker_from_base": np.eye(4).tolist(), "tcp_mm": [0.0, 0.0, 0.0]}
    cmd = [Pose(np.eye(3), [100.0 * j, 0.0, 0.0]) for j in range(1, 6)]
    d = 0.01
    pts = []
    for j in range(1, 6):
        xc = np.array([100.0 * j, 0.0, 0.0])
        off = xc + np.array([1.0, 0.0, 0.0])  # 1 mm pose accuracy error along x
        for k, e in enumerate([(d, 0, 0), (-d, 0, 0), (0, d, 0), (0, -d, 0), (0, 0, 0)]):
            pts.append(point(j, k, off + np.array(e)))
    iso = evaluate_iso9283(cfg, pts, cal, cmd)
    # mean = x_c + (1, 0, 0): AP = 1 mm; l = d, d, d, d, 0: l̄ = 0.8 d, S_l = √0.2 d
    p1 = iso["poses"][0]
    assert p1["ap_mm"] == pytest.approx(1.0) and p1["ap_xyz_mm"] == pytest.approx([1.0, 0.0, 0.0])
    assert p1["l_mean_mm"] == pytest.approx(0.8 * d) and p1["s_l_mm"] == pytest.approx(math.sqrt(0.2) * d)
    assert p1["rp_mm"] == pytest.approx(0.8 * d + 3 * math.sqrt(0.2) * d)
    assert iso["ap_mm"] == pytest.approx(1.0) and iso["cycles"] == 5
    # σ = 0.02 mm of tracker noise (minimal.toml) is 3.6 × 0.02 = 0.07 mm of RP, more than half of
    # the 0.021 mm measured: the check says the tracker cannot resolve it
    assert p1["rp_tracker_mm"] == pytest.approx(RP_PER_SIGMA * 0.02)
    assert any("cannot resolve the arm's repeatability" in w for w in iso["warnings"])


def test_rp_of_pure_noise_is_3p62_sigma():
    rng = np.random.default_rng(5)
    x = rng.normal(0.0, 1.0, (400_000, 3))
    l_i = np.linalg.norm(x - x.mean(axis=0), axis=1)
    assert l_i.mean() + 3 * l_i.std(ddof=1) == pytest.approx(RP_PER_SIGMA, rel=0.01)
    assert RP_PER_SIGMA == pytest.approx(3.62, abs=0.01)


def test_config_is_checked(tmp_path):
    with pytest.raises(ConfigError, match=r"\[check.iso9283\].*cycles"):
        config(tmp_path, "[check.iso9283]\ncycles = 1\n")
    with pytest.raises(ConfigError, match=r"\[check\].*bogus"):
        config(tmp_path, "[check]\nbogus = 1\n")
    data = {"check": {"alpha": 0.0}}
    with pytest.raises(ConfigError, match="alpha"):
        parse_config({**load_config(DATA / "minimal.toml").raw, **data}, file="x.toml")


def test_a_check_runs_the_iso_cycles_and_reports_ap_rp(tmp_path):
    from robcal.procedure.check.check import check_summary_lines, finish_check
    from robcal.procedure.outputs.formats import load_calibration
    from robcal.procedure.outputs.result import finish_run
    from robcal.procedure.run.session import execute

    cfg = config(tmp_path, "[check.iso9283]\ncycles = 4\ncube_side_mm = 200.0\n")
    robot = FakeRobot(cfg.safety)
    cal = execute(cfg, tmp_path / "cal", tracker=FakeTracker(robot, seed=1), robot=robot, quiet=True)
    finish_run(cfg, cal)

    robot = FakeRobot(cfg.safety)
    out = execute(cfg, tmp_path / "chk", tracker=FakeTracker(robot, seed=2), robot=robot, quiet=True,
                  check=True)
    assert sum(p.phase == "iso" for p in out.points) == 20
    res, _ = finish_check(cfg, out, load_calibration(tmp_path / "cal" / "result.json"), None)
    iso = res["iso9283"]
    assert [p["pose"] for p in iso["poses"]] == ["P1", "P2", "P3", "P4", "P5"]
    assert all(p["n"] == 4 for p in iso["poses"])
    # a perfect fake arm: AP is the calibration's error only, RP the tracker's noise
    assert iso["ap_mm"] < 0.2 and iso["rp_mm"] < 0.2
    assert res["check"]["n_points"] == 1 + 6  # home and the verification points, not the ISO ones
    lines = check_summary_lines(res)
    assert any(x.startswith("ISO 9283 (4 cycles): AP ") for x in lines)
