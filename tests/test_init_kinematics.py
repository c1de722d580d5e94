"""``robcal init --kinematics N``: the kinematic identification's poses designed around the measured
home, on the small Modbus cell (the KR 16-2 at 100×, tests/procedure_data/modbus_small.toml) from
a home other than the shipped one.

End to end (slow): init writes ``[procedure.kinematics].poses`` (designed, every one in the box,
within half a step of home, seen by the tracker's model), ``robcal dry-run`` of that file measures
exactly those poses after the sample points and identifies the arm: the verification passes, the
identified base is closer to the truth than the base + TCP fit's and the truth lies inside both
95 % regions. In-process: a box too small for the poses asked is refused with what to change,
before anything is written; the config reader takes given poses (nothing designed at run time)
and refuses them mixed with the design's keys.
"""

from __future__ import annotations

import copy
import itertools
import re
from pathlib import Path

import numpy as np
import pytest
from cli_runs import result_of, robcal_here
from inproc import robcal_inproc
from test_init import KR_HOME, MODBUS, SHIPPED_KR, SMALL, at_home, journal

from robcal.errors import ConfigError
from robcal.geometry import Pose
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.setup.config import load_config, parse_config

ROOT = Path(__file__).resolve().parents[1]
#: the mock's reflector as mounted (the flange's z axis, [mock.truth].reflector_facing): at this
#: home it is 12° off the beam, which the identification's turned poses must allow for
FACING = ("--facing", "0,0,1")
#: test_init's small design (5 TCP poses, 4 sample and 4 verification points), the box given here
TARGETS = SMALL[:-2]
assert SMALL[-2] == "--box-size"


@pytest.mark.slow
@pytest.mark.timeout(600)
@pytest.mark.parametrize("view", [FACING, ("--check-sight",)], ids=["facing", "check-sight"])
def test_init_designs_identification_poses_and_the_dry_run_identifies_the_arm(
        tmp_path: Path, view: tuple[str, ...]) -> None:
    """With the reflector's axis as mounted (``--facing``), or assumed to face the tracker at
    home and every target visited once (``--check-sight``: here it loses an identification pose
    turned 33° from the real axis, and replaces it)."""
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, KR_HOME, "cell.toml")
    site = tmp_path / "site.toml"
    r = robcal_here("init", "--dry-run", str(cfg_in), "--out", str(site), "--yes", *TARGETS,
                    "--box-size", "600", "--kinematics", "12", *view)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "12 poses for the kinematic identification" in r.stdout
    m = re.search(r"kinematics: 12 poses designed for the identification; predicted 1σ \(point σ "
                  r"[\d.]+ mm\): base ([\d.]+) mm, ([\d.]+) arcsec, TCP ([\d.]+) mm; .*expected gain "
                  r"([\d.]+)×/([\d.]+)×", r.stdout)
    assert m, r.stdout
    assert "assumed: no --facing" not in r.stdout  # the reflector's axis was given
    text = site.read_text()
    assert re.search(r"^poses = \[   # designed: around home's joints", text, re.M)
    assert "The identification's predicted gain over the base + TCP fit" in text
    cfg = load_config(site)  # the strict reader takes it as it is
    kin = cfg.procedure.kinematics
    assert kin is not None and len(kin.poses) == kin.count == 12
    lo, hi = np.array(cfg.safety.box_min_mm), np.array(cfg.safety.box_max_mm)
    home = cfg.procedure.home
    for p in kin.poses:
        assert np.all(p.translation_mm >= lo) and np.all(p.translation_mm <= hi)
        assert np.linalg.norm(p.translation_mm - home.translation_mm) <= cfg.safety.max_step_mm / 2
    recs = journal(tmp_path / "site.init.jsonl")
    designed = [rec for rec in recs if rec["type"] == "designed"]
    assert designed[-1]["kinematics"]["poses"] == 12 and designed[-1]["counts"]["sample"] == 4 + 12
    if "--check-sight" in view:  # every pose written was measured once and seen
        seen = np.array([rec["base_from_flange"]["translation_mm"] for rec in recs
                         if rec["type"] == "sight" and rec["seen"]])
        for p in kin.poses:
            assert np.min(np.linalg.norm(seen - p.translation_mm, axis=1)) < 0.01
    run = tmp_path / "run"
    d = robcal_here("dry-run", str(site), "--out", str(run), "--quiet", "--no-db")
    assert d.returncode == 0, d.stderr[-3000:]
    res = result_of(run)
    assert res["counts"]["sample"] == 4 + 12  # exactly the poses written, after the sample points
    assert res["verification"]["passed"] is True
    k = res["kinematics"]
    assert len(k["identified"]) >= 4 and k["fixed"]["j1.offset_rad"] == "redundant"
    # the run predicts what init predicted: the same poses, the same design figures
    pred = k["design"]["predicted_by_count"][-1]
    assert pred["base_mm"] == pytest.approx(float(m.group(1)), abs=0.002)
    assert pred["base_arcsec"] == pytest.approx(float(m.group(2)), abs=0.2)
    cmp = res["dry_run"]["kinematics"]
    assert cmp["model_frame"]["truth_inside_95"] and cmp["nominal_frame"]["truth_inside_95"], cmp
    assert min(cmp["base_improvement"]["translation"], cmp["base_improvement"]["rotation"]) > 1.0, cmp
    assert k["verification"]["identified"]["rmse_mm"] < k["verification"]["base_tcp_only"]["rmse_mm"]
    assert res["dry_run"]["truth_inside_95"] is True


def test_init_refuses_more_identification_poses_than_the_box_holds(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """A 250 mm box holds the other targets but only a few of the identification's candidates
    (joint vectors around home's whose flange lands inside it): refused, with the count it
    could design and what gives the poses room; nothing written."""
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, KR_HOME, "cell.toml")
    out = tmp_path / "site.toml"
    r = robcal_inproc(capsys, "init", "--dry-run", str(cfg_in), "--out", str(out), "--yes", *TARGETS,
                      "--box-size", "250", "--kinematics", "12", *FACING)
    assert r.returncode == 2, r.stderr
    m = re.search(r"cannot design 12 poses for the kinematic identification around this home \(only "
                  r"(\d+) reachable candidate poses found in the region, 12 asked.*\): ask for fewer "
                  r"\(--kinematics (\d+) at most\)", r.stderr)
    assert m and int(m.group(1)) < 12 and int(m.group(2)) <= int(m.group(1)), r.stderr
    assert "--box-size" in r.stderr and "--max-step" in r.stderr
    assert "Traceback" not in r.stderr and not out.exists()


def test_init_says_when_the_poses_rest_on_an_assumed_reflector_axis(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """No --facing, no --check-sight: the identification's poses were designed for a reflector
    aimed at the tracker at home; init writes them and says how far they turn it. On the way the
    pre-flight refuses the straight move to one of them (through the wrist singularity): that
    pose is dropped and another designed in its place."""
    cfg_in = at_home(tmp_path, MODBUS, SHIPPED_KR, KR_HOME, "cell.toml")
    out = tmp_path / "site.toml"
    r = robcal_inproc(capsys, "init", "--dry-run", str(cfg_in), "--out", str(out), "--yes", *TARGETS,
                      "--box-size", "600", "--kinematics", "12")
    assert r.returncode == 0, r.stderr
    assert re.search(r"pre-flight: dropped sample\[\d+\] \(an identification pose\) \(.*singularity.*\); "
                     "designing again", r.stdout), r.stdout
    m = re.search(r"kinematics: its poses turn the reflector up to (\d+)° off the beam.*\(assumed: no "
                  r"--facing\).*give --facing as mounted, or --check-sight", r.stdout)
    assert m and 0 < int(m.group(1)) <= 25, r.stdout  # within the ±30° acceptance less 5°
    kin = load_config(out).procedure.kinematics
    assert kin is not None and len(kin.poses) == 12


def test_init_refuses_a_negative_count_before_connecting(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    r = robcal_inproc(capsys, "init", "--dry-run", str(MODBUS), "--out", str(tmp_path / "s.toml"),
                      "--kinematics", "-1")
    assert r.returncode == 2 and "--kinematics -1: expected 0 or more" in r.stderr
    assert "locate the tracker" not in r.stdout


SHIPPED = ROOT / "configs" / "kr16_geocom_kinematics_dryrun.toml"


def _given(**extra: object) -> dict:
    raw = copy.deepcopy(load_config(SHIPPED).raw)
    raw["procedure"]["kinematics"] = {"info_threshold": 10.0, **extra}
    return raw


def test_given_identification_poses_are_measured_as_they_are_and_evaluated() -> None:
    """``[procedure.kinematics].poses`` (what init writes): the run measures those, in their
    order, after the sample points, and predicts what they give (no design at run time)."""
    raw = _given()
    poses = [[1066.832 + dx, dy, 1241.0 + dz, 180.0 + da, 60.0 + db, 180.0]
             for dx, dy, dz, da, db in ((-100, 150, 0, 10, 0), (100, -150, 100, -15, 10),
                                        (50, 200, -120, 0, -12), (-150, -100, 150, 20, 5))]
    raw["procedure"]["kinematics"]["poses"] = poses
    cfg = parse_config(raw, file="given.toml")
    kin = cfg.procedure.kinematics
    assert kin is not None and kin.count == 4
    designs: dict = {}
    targets = resolve_targets(cfg.procedure, designs=designs)
    for t, v in zip(targets["sample"][-4:], poses, strict=True):
        assert np.allclose(t.pose.matrix, Pose.from_kuka(*v).matrix, atol=1e-9)
    kd = designs["kinematics"]
    assert len(kd.poses) == 4 and len(kd.predicted) == 4 and kd.gain is not None
    # each pose adds information: the predicted σ never grows along the list
    base = [p["base_mm"] for p in kd.predicted]
    assert all(b <= a + 1e-12 for a, b in itertools.pairwise(base))


@pytest.mark.parametrize("key", ["count", "tilt_deg", "target_gain"])
def test_given_poses_with_the_designs_keys_are_refused(key: str) -> None:
    raw = _given(**{key: 24 if key == "count" else 20.0})
    raw["procedure"]["kinematics"]["poses"] = [[1066.832, 0.0, 1241.0, 180.0, 60.0, 180.0]]
    with pytest.raises(ConfigError, match=rf"\[procedure.kinematics\]\.{key}: give either poses"):
        parse_config(raw, file="given.toml")


def test_an_empty_poses_list_is_refused() -> None:
    raw = _given(poses=[])
    with pytest.raises(ConfigError, match=r"\[procedure.kinematics\]\.poses: expected at least one"):
        parse_config(raw, file="given.toml")


def test_the_written_section_is_the_one_the_reader_documents() -> None:
    """docs/procedure.md's table of settings names the key init writes."""
    doc = (ROOT / "docs" / "procedure.md").read_text(encoding="utf-8")
    row = next(line for line in doc.splitlines() if line.startswith("| `[procedure.kinematics]`"))
    assert "poses" in row and "robcal init --kinematics" in row
