"""``robcal compensate`` and the correction range (docs/solver.md "Using the identified model").

A synthetic cell (the nominal KR 16-2 with drawn geometric errors, a tracker with noise) is
identified once per module; its result.json holds what a run's does (``kinematics``,
``provenance.robot.model``). The round trip: each command, through the nominal IK a controller
runs and the *identified* arm's forward kinematics (what the real arm does under that model),
gives the target back within the IK's tolerance. The parsers are strict and keep what they do
not rewrite; a target beyond the correction range is refused with both numbers.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from inproc import robcal_inproc

from robcal.drivers.robot import CorrectionRange
from robcal.errors import InputFileError, SafetyError
from robcal.geometry import Pose, exp_so3
from robcal.kinematics import IK_TOL_MM, kr16_2
from robcal.procedure.outputs.compensate import load_model
from robcal.procedure.outputs.targetfiles import read_targets
from robcal.solver.identify import fk_batch, identify, prior_sigmas
from robcal.solver.noise import TrackerNoise

NOM = kr16_2()
PRIOR = prior_sigmas(NOM, joint_offset_rad=math.radians(0.01), link_mm=0.1)
NOISE = TrackerNoise(range_mm=0.006, angle_rad=5e-6, isotropic_mm=0.011)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    rng = np.random.default_rng(4242)
    x = rng.normal(size=PRIOR.size) * PRIOR * 2.0  # an arm well beyond its nominal geometry
    true = NOM.with_errors(x)
    q = rng.uniform(np.radians([-60, -115, 25, -160, -110, -175]), np.radians([60, -45, 125, 160, -15, 175]),
                    (40, 6))
    t_fb = Pose(exp_so3([0.0, 0.0, 2.5]), np.array([2800.0, 500.0, -300.0]))
    tcp = np.array([30.0, -20.0, 120.0])
    rf, pf = fk_batch(true, q)
    y0 = t_fb.apply(np.einsum("nij,j->ni", rf, tcp) + pf)
    y = y0 + np.einsum("nij,nj->ni", np.linalg.cholesky(NOISE.covariance(y0)), rng.normal(size=(40, 3)))
    ident = identify(NOM, q, y, prior_sigma=PRIOR, initial_tracker_from_base=t_fb.matrix,
                     initial_tcp_mm=tcp + 1.0, noise=NOISE)
    d = tmp_path_factory.mktemp("run")
    res = {"name": "synthetic", "created_utc": "2026-01-01T00:00:00Z", "robcal_version": "test",
           "tracker_from_base": ident.start.tracker_from_base.tolist(), "tcp_mm": list(ident.start.tcp_mm),
           "provenance": {"robot": {"driver": "modbus", "model": "kr16_2"}}, "kinematics": ident.as_dict()}
    (d / "result.json").write_text(json.dumps(res))
    return d


def _reached(model, cmd: Pose, target: Pose) -> Pose:
    """Where the identified arm goes for ``cmd``: the nominal controller's joints (its IK, seeded
    on the target's branch), through the identified forward kinematics."""
    q = model.nominal.ik(cmd, model.nominal.ik(target, model.nominal.home_joints_rad))
    return model.model.fk(q)


TARGETS_KUKA = [(1100.0, 50.0, 1200.0, 180.0, 60.0, 180.0), (1000.0, -150.0, 1300.0, 170.0, 55.0, 175.0),
                (1250.0, 200.0, 1050.0, -175.0, 62.0, 178.0)]


def test_round_trip_the_identified_arm_reaches_each_target(run_dir: Path) -> None:
    model = load_model(run_dir)
    for t in TARGETS_KUKA:
        target = Pose.from_kuka(*t)
        cmd, _ = model.command(target)
        moved = float(np.linalg.norm(cmd.translation_mm - target.translation_mm))
        assert moved > 0.05  # the arm's errors (2× prior) need a real change...
        got = _reached(model, cmd, target)
        assert np.linalg.norm(got.translation_mm - target.translation_mm) < 10 * IK_TOL_MM  # ...that lands
        assert np.allclose(got.rotation, target.rotation, atol=1e-9)
        # and the target commanded as it is misses by about what was corrected
        miss = _reached(model, target, target)
        assert np.linalg.norm(miss.translation_mm - target.translation_mm) == pytest.approx(moved, rel=0.2)


def test_predicted_accuracy_is_above_the_repeatability_and_below_the_correction(run_dir: Path) -> None:
    model = load_model(run_dir)
    q = np.array([model.command(Pose.from_kuka(*t))[1] for t in TARGETS_KUKA])
    s = model.sigma_mm(q)
    assert s.shape == (3,) and np.all(np.isfinite(s)) and np.all(s > 0)
    assert np.all(s < 0.5)  # a 40-point identification predicts to tenths of a mm at most


def _cli(capsys, run_dir: Path, src: Path, out: Path):
    return robcal_inproc(capsys, "compensate", str(run_dir), "--targets", str(src), "--out", str(out))


def test_kuka_dat_in_dat_out_names_comments_status_turn_kept(run_dir: Path, tmp_path: Path, capsys) -> None:
    src = tmp_path / "pick.dat"
    lines = ["&ACCESS RVP", "DEFDAT pick", "; the pick points"]
    for i, t in enumerate(TARGETS_KUKA):
        x, y, z, a, b, c = t
        lines.append(f"DECL E6POS XP{i + 1}={{X {x},Y {y},Z {z},A {a},B {b},C {c},S 2,T 35,E1 0.0,E2 0.0}}"
                     f" ; point {i + 1}")
    lines += ["DECL E6AXIS XHOME={A1 0.0,A2 -90.0,A3 90.0,A4 0.0,A5 30.0,A6 0.0}", "ENDDAT"]
    src.write_text("\n".join(lines) + "\n")
    out = tmp_path / "pick_comp.dat"
    r = _cli(capsys, run_dir, src, out)
    assert r.returncode == 0, r.stderr
    assert "3 targets compensated" in r.stdout and "not compensated: line 7" in r.stdout
    # T 35 says A1 < 0, true for XP1 and XP3 (y > 0 on a KUKA) but not for XP2 (y = -150): a
    # warning names it (the compensation is for the configuration the arm takes there)
    assert "XP2: T 35 given" in r.stderr and "XP1" not in r.stderr and "XP3" not in r.stderr
    text = out.read_text().splitlines()
    assert text[:2] == ["&ACCESS RVP", "DEFDAT pick"] and text[-1] == "ENDDAT"
    assert text[2].startswith("; robcal compensate") and any("sha256" in t for t in text[2:6])
    assert "; the pick points" in text and lines[-2] in text
    back = read_targets(out)
    assert [t.name for t in back.targets] == ["XP1", "XP2", "XP3"]
    decls = [t for t in text if t.startswith("DECL E6POS")]
    assert all(", S 2" not in d and ",S 2,T 35,E1 0.0,E2 0.0}" in d for d in decls)
    assert [d.rsplit(";", 1)[1] for d in decls] == [" point 1", " point 2", " point 3"]
    model = load_model(run_dir)
    side = json.loads((tmp_path / "pick_comp.dat.json").read_text())
    assert side["provenance"]["robcal_version"] and side["provenance"]["result_sha256"]
    for t, ft, row in zip(TARGETS_KUKA, back.targets, side["targets"], strict=True):
        target = Pose.from_kuka(*t)
        got = _reached(model, ft.pose, target)
        assert np.linalg.norm(got.translation_mm - target.translation_mm) < 1e-3  # 4 decimals written
        assert row["predicted_sigma_mm"] > 0


def test_csv_and_urscript_round_trip(run_dir: Path, tmp_path: Path, capsys) -> None:
    model = load_model(run_dir)
    csv = tmp_path / "t.csv"
    csv.write_text("# cell targets\nname,x_mm,y_mm,z_mm,rx_rad,ry_rad,rz_rad\n" + "".join(
        f"p{i},{p.translation_mm[0]},{p.translation_mm[1]},{p.translation_mm[2]},"
        + ",".join(str(v) for v in p.rotvec()) + "\n"
        for i, p in enumerate(Pose.from_kuka(*t) for t in TARGETS_KUKA)))
    script = tmp_path / "t.script"
    script.write_text("def prog():\n" + "".join(
        f"  wp{i} = p[{p.translation_mm[0] / 1000}, {p.translation_mm[1] / 1000}, "
        f"{p.translation_mm[2] / 1000}, {', '.join(str(v) for v in p.rotvec())}]  # taught\n"
        for i, p in enumerate(Pose.from_kuka(*t) for t in TARGETS_KUKA))
        + "  movel(wp0, a=1.2, v=0.25)\nend\n")
    for src, out, tol in ((csv, tmp_path / "c.csv", 1e-3), (script, tmp_path / "c.script", 1e-3)):
        r = _cli(capsys, run_dir, src, out)
        assert r.returncode == 0, r.stderr
        back = read_targets(out)
        assert len(back.targets) == 3
        for t, ft in zip(TARGETS_KUKA, back.targets, strict=True):
            target = Pose.from_kuka(*t)
            got = _reached(model, ft.pose, target)
            assert np.linalg.norm(got.translation_mm - target.translation_mm) < tol
    assert read_targets(tmp_path / "c.script").targets[0].name == "wp0"
    assert "movel(wp0, a=1.2, v=0.25)" in (tmp_path / "c.script").read_text()
    assert "# cell targets" in (tmp_path / "c.csv").read_text()


def test_a_run_without_an_identified_model_is_refused(tmp_path: Path, capsys) -> None:
    (tmp_path / "result.json").write_text(json.dumps({"tracker_from_base": np.eye(4).tolist(),
                                                      "tcp_mm": [0.0, 0.0, 100.0]}))
    src = tmp_path / "t.csv"
    src.write_text("name,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg\np,1100,0,1200,180,60,180\n")
    r = _cli(capsys, tmp_path, src, tmp_path / "o.csv")
    assert r.returncode != 0 and "no identified kinematic model" in r.stderr
    assert "[procedure.kinematics]" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o.csv").exists()


@pytest.mark.parametrize(("name", "text", "expected"), [
    ("a.csv", "name,x_mm,y_mm,z_mm\n", "a.csv:1: header"),
    ("a.csv", "name,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg\np,1,2,3,4,5\n", "a.csv:2: 6 fields, expected 7"),
    ("a.csv", "name,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg\np,1,2,x3,4,5,6\n", "a.csv:2: column 'z_mm'"),
    ("a.csv", "name,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg\np,1,2,3,4,5,6\np,1,2,3,4,5,6\n",
     "already used on line 2"),
    ("a.dat", "DEFDAT a\nDECL E6POS P1={X 1,Y 2,Z 3,A 4,B 5}\nENDDAT\n", "a.dat:2: P1: missing C"),
    ("a.dat", "DECL E6POS P1={X 1,Y 2,Z 3,A 4,B 5,C 6,Q 1}\n", "a.dat:1: P1: field 'Q'"),
    ("a.dat", "DECL FRAME F={X 1,Y 2,Z 3,A 4,B 5,C 6,S 2}\n", "field 'S': not a FRAME component"),
    ("a.dat", "DECL E6POS P1={X 1,Y 2,Z nan,A 4,B 5,C 6}\n", "a.dat:1: P1.Z: expected a number"),
    ("a.dat", "DECL POS P1={X 1,Y 2,Z 3,A 4,B 5,C 6,S 2.5}\n", "P1.S: expected an integer"),
    ("a.dat", "DECL E6POS P1={X 1,Y 2\n", "a.dat:1: expected DECL"),
    ("a.script", "movel(p[0.1, 0.2, 0.3, 0, 0], a=1)\n", "a.script:1: p[...] with 5 values"),
    ("a.script", "x = p[0.1, 0.2, 0.3, 0, 3.14, zz]\n", "a.script:1: p[...] value 6 (rz)"),
    ("a.script", "x = p[0.1, 0.2,\n", "a.script:1: a p[ without its closing ]"),
    ("a.txt", "x\n", "unknown target file type"),
    ("a.dat", "DEFDAT a\nENDDAT\n", "no targets found"),
])
def test_parsers_name_file_line_and_field(tmp_path: Path, name: str, text: str, expected: str) -> None:
    p = tmp_path / name
    p.write_text(text)
    with pytest.raises(InputFileError) as exc:
        read_targets(p)
    assert expected in str(exc.value)


def test_a_target_beyond_the_correction_range_is_refused_with_both_numbers() -> None:
    from robcal.procedure.run.preflight import check_correction_range
    from robcal.procedure.setup.steps import Move

    rng = CorrectionRange(max_translation_mm=650.0, max_axis_mm=600.0, max_rotation_rad=math.radians(85.0),
                          source="test")
    start = Pose.from_kuka(1066.8, 0.0, 1241.0, 180.0, 60.0, 180.0)
    near = Pose.from_kuka(1466.8, 400.0, 1241.0, 180.0, 60.0, 180.0)  # 565.7 mm: inside
    far = Pose.from_kuka(1466.8, 400.0, 1541.0, 180.0, 60.0, 180.0)  # 640.3 mm... and 300 in z
    farther = Pose.from_kuka(1566.8, 400.0, 1541.0, 180.0, 60.0, 180.0)  # 707.1 mm: beyond the norm

    def plan(*targets: Pose):
        for i, t in enumerate(targets):
            yield Move(t, f"t[{i}]")
        return []

    assert rng.excess(start, near) == "" and rng.excess(start, far) == ""
    assert check_correction_range(plan(near, far), rng, start) == 2
    with pytest.raises(SafetyError) as exc:
        check_correction_range(plan(near, farther), rng, start)
    msg = str(exc.value)
    assert "t[1]" in msg and "707.1 mm" in msg and "650 mm" in msg and "nothing moved" in msg
    turned = Pose.from_kuka(1066.8, 0.0, 1241.0, 180.0, 60.0 + 86.0, 180.0)
    assert "86.00°" in rng.excess(start, turned) and "85°" in rng.excess(start, turned)


def test_the_noise_floor_is_the_expected_rmse_of_the_stated_noise() -> None:
    """result.json closed_loop's floors: an isotropic σ per axis gives an expected 3-D RMSE of
    √3 σ; the repeatability adds in quadrature on each axis."""
    from robcal.procedure.run.closedloop import noise_floor
    from robcal.procedure.setup.config import load_config, parse_config

    raw = load_config(Path(__file__).parent / "procedure_data" / "minimal.toml").raw
    raw["solver"]["noise"] = {"sigma_mm": 0.02, "repeatability_sigma_mm": 0.015}
    cfg = parse_config(raw, file="edited.toml")
    pts = np.array([[3000.0, 0.0, 0.0], [0.0, 4000.0, 500.0]])
    f = noise_floor(cfg, pts, 0.0)
    assert f["tracker_noise_rmse_mm"] == pytest.approx(math.sqrt(3) * 0.02, rel=1e-9)
    assert f["noise_floor_rmse_mm"] == pytest.approx(math.sqrt(3) * math.hypot(0.02, 0.015), rel=1e-9)
