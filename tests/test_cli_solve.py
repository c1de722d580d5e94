"""`robcal solve` end to end, as a user runs it (the installed console script)."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from robcal.cli import main

ROOT = Path(__file__).resolve().parent.parent
PAIRS = ROOT / "configs" / "examples" / "paper_table1_pairs.csv"
MEAS = ROOT / "configs" / "examples" / "example_measurements.csv"
HEADER_M = "phase,robot_x,robot_y,robot_z,robot_qw,robot_qx,robot_qy,robot_qz,tracker_x,tracker_y,tracker_z"


def run(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(args)
    out, err = capsys.readouterr()
    return rc, out, err


def test_pairs_summary_is_readable(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(["solve", "--pairs", str(PAIRS)], capsys)
    assert rc == 0, err
    assert "tracker_from_base" in out and "maps robot-base coordinates into the tracker frame" in out
    assert "base_from_tracker" in out
    assert "3D RMSE 0.6728 mm" in out
    assert "Expanded uncertainty (k = 2" in out and "arcsec" in out
    assert "cayley" in out


def test_pairs_json_has_the_documented_keys(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run(["solve", "--pairs", str(PAIRS), "--json"], capsys)
    assert rc == 0
    d = json.loads(out)
    for key in (
        "tracker_from_base",
        "base_from_tracker",
        "rmse_mm",
        "rmse_axis_mm",
        "max_error_mm",
        "residuals_mm",
        "outliers",
        "covariance",
    ):
        assert key in d, key
    assert d["rmse_mm"] == pytest.approx(0.6728, abs=5e-5)
    t = np.array(d["tracker_from_base"])
    np.testing.assert_allclose(np.array(d["base_from_tracker"]) @ t, np.eye(4), atol=1e-9)
    assert np.array(d["covariance"]).shape == (6, 6)
    assert len(d["residuals_mm"]) == 30


@pytest.mark.parametrize("method", ["cayley", "kabsch"])
def test_pairs_methods_and_noise_options(method: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run(
        [
            "solve",
            "--pairs",
            str(PAIRS),
            "--json",
            "--method",
            method,
            "--range-sigma-mm",
            "0.01",
            "--angle-sigma-urad",
            "10",
            "--sigma-mm",
            "0.4",
        ],
        capsys,
    )
    assert rc == 0
    d = json.loads(out)
    assert d["method"] == method
    assert d["noise"] == pytest.approx({"range_mm": 0.01, "angle_rad": 1e-5, "isotropic_mm": 0.4})
    # χ² recomputed here from the file and the reported pose: r = y − (R x + t), each point
    # weighted by its own covariance σ_r² u uᵀ + (ρ σ_a)² e_h e_hᵀ + (r σ_a)² e_v e_vᵀ + σ_iso² I
    pts = np.loadtxt(PAIRS, delimiter=",", comments="#", skiprows=4)[:, 1:]
    x, y = pts[:, :3], pts[:, 3:]
    t = np.array(d["tracker_from_base"])
    r = y - (x @ t[:3, :3].T + t[:3, 3])
    np.testing.assert_allclose(d["residuals_mm"], r, atol=1e-9)
    cost = 0.0
    for p, ri in zip(y, r, strict=True):
        rng, rho = np.linalg.norm(p), np.hypot(p[0], p[1])
        u = p / rng
        e_h = np.array([-p[1], p[0], 0.0]) / rho
        e_v = np.cross(u, e_h)
        cov = (0.01**2 * np.outer(u, u) + (rho * 1e-5) ** 2 * np.outer(e_h, e_h)
               + (rng * 1e-5) ** 2 * np.outer(e_v, e_v) + 0.4**2 * np.eye(3))
        cost += ri @ np.linalg.solve(cov, ri)
    dof = 3 * 30 - 6
    c = d["chi2"]
    assert c["dof"] == dof and c["cost"] == pytest.approx(cost, rel=1e-9)
    assert c["variance_factor"] == pytest.approx(cost / dof, rel=1e-9)
    cdf = scipy.stats.chi2.cdf(cost, dof)
    assert c["p_value"] == pytest.approx(2 * min(cdf, 1 - cdf), rel=1e-9)
    lo, hi = scipy.stats.chi2.ppf([0.025, 0.975], dof) / dof
    assert c["acceptance_variance_factor"] == pytest.approx([lo, hi], rel=1e-9)
    assert c["passed"] is (c["p_value"] >= 0.05)


def test_reject_outliers_option(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = run(["solve", "--pairs", str(PAIRS), "--json", "--reject-outliers"], capsys)
    d = json.loads(out)
    assert rc == 0 and d["outliers"] and d["n_used"] == 30 - len(d["outliers"])
    assert d["rmse_mm"] < 0.6728


def test_measurements_example(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, err = run(
        [
            "solve",
            "--measurements",
            str(MEAS),
            "--range-sigma-mm",
            "0.005",
            "--angle-sigma-urad",
            "5",
            "--sigma-mm",
            "0.015",
            "--reject-outliers",
            "--tolerance-mm",
            "0.1",
        ],
        capsys,
    )
    assert rc == 0, err
    assert "TCP (reflector centre in the flange frame)" in out
    assert "PASS" in out
    rc, out, _ = run(["solve", "--measurements", str(MEAS), "--json", "--monte-carlo", "200"], capsys)
    d = json.loads(out)
    for key in (
        "tcp_mm",
        "covariance",
        "initial_rotation",
        "paper",
        "verification",
        "cross_check",
        "monte_carlo",
    ):
        assert key in d
    assert np.array(d["covariance"]).shape == (9, 9)
    # the truth in the generator's header: TCP (-12.46, -60.71, 72.97) mm
    np.testing.assert_allclose(d["tcp_mm"], [-12.46, -60.71, 72.97], atol=0.1)
    assert d["outliers"]  # the example carries one gross error


def write(tmp_path: Path, text: str, name: str = "f.csv") -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


PAIR_HEADER = "robot_x,robot_y,robot_z,tracker_x,tracker_y,tracker_z\n"
GOOD_ROWS = "0,0,0,1,1,1\n100,0,0,101,1,1\n0,100,0,1,101,1\n0,0,100,1,1,101\n"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("robot_x,robot_y,tracker_x,tracker_y,tracker_z\n1,2,3,4,5\n", "missing column(s) robot_z"),
        (PAIR_HEADER + "0,0,0,1,1,1\n100,0,abc,101,1,1\n0,100,0,1,101,1\n", ":3: column 3 (robot_z): 'abc'"),
        (PAIR_HEADER + "0,0,0,1,1,1\n100,0,0,101,nan,1\n0,100,0,1,101,1\n", ":3: column 5 (tracker_y)"),
        (PAIR_HEADER + "0,0,0,1,1,1\n100,0,0,101\n", ":3: 4 field(s)"),
        (PAIR_HEADER + "0,0,0,1,1,1\n100,0,0,101,1,1\n", "at least 3"),
        (PAIR_HEADER + "0,0,0,1,1,1\n100,0,0,101,1,1\n200,0,0,201,1,1\n", "collinear"),
        ("", "empty file"),
    ],
)
def test_bad_pairs_files(tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, needle: str) -> None:
    path = write(tmp_path, text)
    rc, _out, err = run(["solve", "--pairs", path], capsys)
    assert rc != 0
    assert path in err and needle in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_missing_file(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run(["solve", "--pairs", "/nonexistent/x.csv"], capsys)
    assert rc != 0 and "no such file" in err


@pytest.mark.parametrize(
    ("row", "needle"),
    [
        ("elbow,0,0,0,1,0,0,0,1,2,3", "column 1 (phase): unknown phase 'elbow'"),
        ("home,0,0,0,1,0.1,0,0,1,2,3", "robot_qw..robot_qz): the quaternion has norm"),
        ("home,0,0,0,1,0,0,0,1,x,3", "column 10 (tracker_y): 'x' is not a number"),
        ("home,0,0,0,1,0,0,0,1,inf,3", "column 10 (tracker_y)"),
    ],
)
def test_bad_measurement_files(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], row: str, needle: str
) -> None:
    path = write(tmp_path, "# comment line\n" + HEADER_M + "\n" + row + "\n")
    rc, _, err = run(["solve", "--measurements", path], capsys)
    assert rc != 0
    assert f"{path}:3" in err and needle in err, err


def test_too_few_measurements(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = write(tmp_path, HEADER_M + "\nhome,0,0,0,1,0,0,0,1,2,3\n")
    rc, _, err = run(["solve", "--measurements", path], capsys)
    assert rc != 0 and path in err and "too few measurements" in err


def test_bad_options(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run(["solve", "--pairs", str(PAIRS), "--range-sigma-mm", "0.01"], capsys)
    assert rc != 0 and "go together" in err
    rc, _, err = run(["solve", "--pairs", str(PAIRS), "--sigma-mm", "-1"], capsys)
    assert rc != 0 and "non-negative" in err


def test_console_script_runs_from_another_directory(tmp_path: Path) -> None:
    exe = shutil.which("robcal")
    cmd = [exe] if exe else [sys.executable, "-m", "robcal"]
    p = subprocess.run(
        [*cmd, "solve", "--pairs", str(PAIRS), "--json"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["rmse_mm"] == pytest.approx(0.6728, abs=5e-5)


def _known_pairs(tmp_path: Path) -> tuple[Path, np.ndarray, np.ndarray, np.ndarray]:
    """A pairs file made from a known tracker_from_base (rotation 130° about a tilted axis,
    the base 4 m from the tracker), robot points in {B}; point 3's tracker reading is 0.5 mm off
    along +x of the tracker frame."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(11)
    axis = np.array([0.2, -0.1, 1.0]) / np.linalg.norm([0.2, -0.1, 1.0])
    r = Rotation.from_rotvec(np.radians(130.0) * axis)
    rot = r.as_matrix()
    t = np.array([4000.0, 1500.0, 600.0])
    robot = rng.uniform(-400, 400, (12, 3)) + np.array([1000.0, 0.0, 1200.0])
    tracker = robot @ rot.T + t
    tracker[3, 0] += 0.5
    f = tmp_path / "pairs.csv"
    rows = ["robot_x,robot_y,robot_z,tracker_x,tracker_y,tracker_z"]
    rows += [",".join(f"{v:.6f}" for v in (*a, *b)) for a, b in zip(robot, tracker, strict=True)]
    f.write_text("\n".join(rows) + "\n")
    return f, rot, t, robot


def test_pairs_json_keys_point_the_documented_way(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f, rot, t, _ = _known_pairs(tmp_path)
    rc, out, _ = run(["solve", "--pairs", str(f), "--json", "--sigma-mm", "0.02"], capsys)
    assert rc == 0
    d = json.loads(out)
    tfb = np.array(d["tracker_from_base"])
    # tracker_from_base maps base coordinates into the tracker frame: [R t] of the generator
    # (the 0.5 mm error on one of 12 points over a 400 mm spread tilts it by ≲ 1e-4 rad)
    np.testing.assert_allclose(tfb[:3, :3], rot, atol=2e-4)
    np.testing.assert_allclose(tfb[:3, 3], t, atol=0.5)
    # base_from_tracker maps a tracker point back to the robot point
    bft = np.array(d["base_from_tracker"])
    np.testing.assert_allclose(bft[:3, :3], rot.T, atol=2e-4)
    np.testing.assert_allclose(bft[:3, 3], -rot.T @ t, atol=0.5)
    # residual = measured tracker − predicted: point 3 has ≈ +0.5 mm in tracker x (less the
    # share the fit absorbs), the others small
    res = np.array(d["residuals_mm"])
    assert 0.35 < res[3, 0] < 0.5, res[3]
    assert np.abs(np.delete(res, 3, axis=0)).max() < 0.1
    assert d["errors_mm"][3] == pytest.approx(float(np.linalg.norm(res[3])), rel=1e-9)
    assert np.array(d["covariance"]).shape == (6, 6)
    # rotation angle of tracker_from_base is 130°
    assert d["rotation_angle_deg"] == pytest.approx(130.0, abs=0.01)


def test_kabsch_runs_no_cross_check_unless_asked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    f, *_ = _known_pairs(tmp_path)
    rc, out, _ = run(["solve", "--pairs", str(f), "--json", "--method", "kabsch"], capsys)
    assert rc == 0 and json.loads(out)["cross_check"] is None
    rc, out, _ = run(["solve", "--pairs", str(f), "--method", "kabsch"], capsys)
    assert rc == 0 and "Cross-check: not run" in out
    rc, out, _ = run(["solve", "--pairs", str(f), "--json", "--method", "kabsch", "--cross-check"], capsys)
    assert rc == 0 and json.loads(out)["cross_check"]["other"] == "cayley"
    rc, out, _ = run(["solve", "--pairs", str(f), "--json", "--no-cross-check"], capsys)
    assert rc == 0 and json.loads(out)["cross_check"] is None
