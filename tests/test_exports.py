"""robcal export: each controller format parsed back (round trip to 1e-9) and checked against
values worked out by hand from the vendor's convention.

The parsers and rotation formulas here are written independently of robcal (plain numpy and
the vendors' formulas), so a sign or order error in robcal's conversion fails these tests.
"""

from __future__ import annotations

import json
import math
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from robcal.cli import main
from robcal.geometry import Pose
from robcal.procedure.outputs.exports import ExportOptions, ExportRefused, render

NUM = r"(-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?)"


# ---- the vendors' formulas, by hand ------------------------------------------------------------
def rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def quat_wxyz_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def rotvec_matrix(r: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(r))
    if th < 1e-15:
        return np.eye(3)
    k = r / th
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * kx + (1 - math.cos(th)) * kx @ kx


# ---- parsers of each format -------------------------------------------------------------------
def parse_kuka(text: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for arr, n, body in re.findall(r"^(BASE|TOOL)_DATA\[(\d+)\]=\{(.*)\}$", text, re.M):
        v = dict((k, float(x)) for k, x in re.findall(r"([XYZABC]) " + NUM, body))
        r = rz(math.radians(v["A"])) @ ry(math.radians(v["B"])) @ rx(math.radians(v["C"]))
        out[f"{arr}{n}"] = (r, np.array([v["X"], v["Y"], v["Z"]]))
    return out


def parse_ur(text: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for name, body in re.findall(r"^global (\w+) = p\[(.*)\]$", text, re.M):
        v = np.array([float(x) for x in body.split(",")])
        out[name] = (rotvec_matrix(v[3:]), v[:3] * 1000.0)
    return out


def parse_abb(text: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    pose = r"\[\[" + r",\s*".join([NUM] * 3) + r"\],\s*\[" + r",\s*".join([NUM] * 4) + r"\]\]"
    for _kind, name, rest in re.findall(r"PERS (wobjdata|tooldata) (\w+) := \[(.*)\];", text):
        m = re.search(pose, rest)
        assert m, rest
        v = [float(x) for x in m.groups()]
        assert abs(np.linalg.norm(v[3:]) - 1) < 1e-11  # RAPID wants a normalised quaternion
        out[name] = (quat_wxyz_matrix(*v[3:]), np.array(v[:3]))
    return out


def parse_fanuc(text: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    prs: dict[int, dict[int, float]] = {}
    for pr, i, v in re.findall(r"PR\[(\d+),(\d)\]=" + NUM + " ;", text):
        prs.setdefault(int(pr), {})[int(i)] = float(v)
    out = {}
    for what, n, pr in re.findall(r"(UFRAME|UTOOL)\[(\d+)\]=PR\[(\d+)\] ;", text):
        e = prs[int(pr)]
        r = rz(math.radians(e[6])) @ ry(math.radians(e[5])) @ rx(math.radians(e[4]))
        out[f"{what}{n}"] = (r, np.array([e[1], e[2], e[3]]))
    return out


def parse_ros(files: dict[str, str]) -> list[dict[str, tuple[np.ndarray, np.ndarray]]]:
    sh, yml, urdf = {}, {}, {}
    for line in files["robcal_static_tf.sh"].splitlines():
        if line.startswith("ros2 run tf2_ros static_transform_publisher"):
            a = dict(re.findall(r"--([\w-]+) (\S+)", line))
            q = [float(a[k]) for k in ("qw", "qx", "qy", "qz")]
            sh[(a["frame-id"], a["child-frame-id"])] = (
                quat_wxyz_matrix(*q), 1000.0 * np.array([float(a[k]) for k in "xyz"]))
    blocks = re.findall(r"frame_id: \"([\w/]+)\"\}\n\s+child_frame_id: \"([\w/]+)\"\n"
                        r".*?translation: \{x: " + NUM
                        + ", y: " + NUM + ", z: " + NUM + r"\}\n\s+rotation: \{x: " + NUM + ", y: "
                        + NUM + ", z: " + NUM + ", w: " + NUM + r"\}", files["robcal_tf.yaml"], re.S)
    for parent, child, *v in blocks:
        f = [float(x) for x in v]
        yml[(parent, child)] = (quat_wxyz_matrix(f[6], f[3], f[4], f[5]), 1000.0 * np.array(f[:3]))
    root = ET.fromstring(files["robcal_frames.urdf.xacro"])
    for j in root.iter("joint"):
        assert j.get("type") == "fixed"
        o = j.find("origin")
        xyz = [float(x) for x in o.get("xyz").split()]
        r, p, y = (float(x) for x in o.get("rpy").split())
        urdf[(j.find("parent").get("link"), j.find("child").get("link"))] = (
            rz(y) @ ry(p) @ rx(r), 1000.0 * np.array(xyz))
    return [sh, yml, urdf]


# ---- results to export ------------------------------------------------------------------------
CYCLIC = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # 120° about (1,1,1)/√3


def result_for(base_from_tracker: Pose, tcp=(11.92, -7.935, 95.366), passed=True) -> dict:
    return {
        "name": "unit", "created_utc": "2026-12-15T12:00:00Z",
        "tracker_from_base": base_from_tracker.inverse().matrix.tolist(), "tcp_mm": list(tcp),
        "verification": {"n_points": 30, "rmse_mm": 0.12, "max_error_mm": 0.23, "tolerance_mm": 0.5,
                         "passed": passed},
        "provenance": {"config_sha256": "ab" * 32, "devices": {
            "tracker": {"model": "AT960", "serial": "123"}, "robot": {"model": "KR16"}}},
        "uncertainty": {"translation_expanded_mm": [0.6, 0.3, 0.5],
                        "rotation_expanded_arcsec": [47.0, 105.0, 104.0],
                        "tcp_expanded_mm": [0.2, 0.2, 0.6]},
    }


def random_pose(rng: np.random.Generator) -> Pose:
    q = rng.normal(size=4)
    q /= np.linalg.norm(q)
    return Pose(quat_wxyz_matrix(*q), rng.uniform(-5000, 5000, 3))


def close(a: tuple[np.ndarray, np.ndarray], r: np.ndarray, t, tol: float = 1e-9) -> None:
    assert np.abs(a[0] - r).max() < tol, (a[0], r)
    assert np.abs(a[1] - np.asarray(t)).max() < tol, (a[1], t)


# ---- round trips ------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", range(20))
def test_every_format_parses_back_to_the_pose(seed):
    rng = np.random.default_rng(seed)
    bft = random_pose(rng)
    tcp = rng.uniform(-300, 300, 3)
    res = result_for(bft, tcp)
    R, t = bft.rotation, bft.translation_mm
    k = parse_kuka(render(res, "kuka")["robcal_kuka.dat"])
    close(k["BASE1"], R, t)
    close(k["TOOL1"], np.eye(3), tcp)
    u = parse_ur(render(res, "ur")["robcal_ur.script"])
    close(u["robcal_tracker_feature"], R, t)
    close(u["robcal_reflector_tcp"], np.eye(3), tcp)
    a = parse_abb(render(res, "abb")["RobcalFrames.mod"])
    close(a["wobj_tracker"], R, t)
    close(a["tool_reflector"], np.eye(3), tcp)
    f = parse_fanuc(render(res, "fanuc")["ROBCAL_FRAMES.LS"])
    close(f["UFRAME1"], R, t)
    close(f["UTOOL1"], np.eye(3), tcp)
    for parsed in parse_ros(render(res, "ros")):
        close(parsed[("base_link", "tracker")], R, t)
        close(parsed[("tool0", "reflector")], np.eye(3), tcp)


def test_near_gimbal_lock_and_half_turn_still_round_trip():
    for r in (ry(math.radians(90.0)), ry(math.radians(-89.99999)), rx(math.pi), rz(math.pi) @ rx(0.3)):
        res = result_for(Pose(r, [1.0, 2.0, 3.0]))
        close(parse_kuka(render(res, "kuka")["robcal_kuka.dat"])["BASE1"], r, [1, 2, 3])
        close(parse_ur(render(res, "ur")["robcal_ur.script"])["robcal_tracker_feature"], r, [1, 2, 3])
        close(parse_fanuc(render(res, "fanuc")["ROBCAL_FRAMES.LS"])["UFRAME1"], r, [1, 2, 3])


# ---- by hand: a 120° turn about (1, 1, 1)/√3 maps x→y, y→z, z→x ---------------------------------
# Rz(90°)·Rx(90°) is that matrix, so KUKA A = 90, B = 0, C = 90 and FANUC W = 90, P = 0, R = 90;
# the rotation vector is (2π/3)/√3 · (1, 1, 1); the quaternion cos 60°, sin 60°/√3 · (1, 1, 1) =
# (0.5, 0.5, 0.5, 0.5); URDF rpy = (π/2, 0, π/2).
HAND = Pose(CYCLIC, [1000.0, -250.5, 30.0])


def numbers(s: str) -> list[float]:
    return [float(x) for x in re.findall(NUM, s)]


def test_kuka_by_hand():
    text = render(result_for(HAND), "kuka")["robcal_kuka.dat"]
    line = next(x for x in text.splitlines() if x.startswith("BASE_DATA[1]="))
    assert numbers(line.split("=", 1)[1]) == pytest.approx([1000.0, -250.5, 30.0, 90.0, 0.0, 90.0], abs=1e-9)
    tool = next(x for x in text.splitlines() if x.startswith("TOOL_DATA[1]="))
    assert numbers(tool.split("=", 1)[1]) == pytest.approx([11.92, -7.935, 95.366, 0, 0, 0], abs=1e-9)
    assert 'BASE_NAME[1,]="tracker"' in text


def test_ur_by_hand():
    text = render(result_for(HAND), "ur")["robcal_ur.script"]
    feat = re.search(r"robcal_tracker_feature = p\[(.*)\]", text).group(1)
    c = 2 * math.pi / 3 / math.sqrt(3)  # 1.2091995761561452
    assert numbers(feat) == pytest.approx([1.0, -0.2505, 0.03, c, c, c], abs=1e-12)
    tcp = re.search(r"robcal_reflector_tcp = p\[(.*)\]", text).group(1)
    assert numbers(tcp) == pytest.approx([0.01192, -0.007935, 0.095366, 0, 0, 0], abs=1e-12)
    assert "set_tcp(robcal_reflector_tcp)" in text


def test_abb_by_hand():
    text = render(result_for(HAND), "abb")["RobcalFrames.mod"]
    wobj = re.search(r"PERS wobjdata wobj_tracker := \[FALSE, TRUE, \"\", (\[\[.*?\]\]), "
                     r"\[\[0, 0, 0\], \[1, 0, 0, 0\]\]\];", text)
    assert numbers(wobj.group(1)) == pytest.approx([1000.0, -250.5, 30.0, 0.5, 0.5, 0.5, 0.5], abs=1e-12)
    tool = re.search(r"PERS tooldata tool_reflector := \[TRUE, (\[\[.*?\]\]), \[0\.001,", text)
    assert numbers(tool.group(1)) == pytest.approx([11.92, -7.935, 95.366, 1, 0, 0, 0], abs=1e-12)
    assert text.startswith("MODULE RobcalFrames") and text.rstrip().endswith("ENDMODULE")


def test_abb_quaternion_of_a_turn_about_y_by_hand():
    # 30° about Y: q = (cos 15°, 0, sin 15°, 0)
    text = render(result_for(Pose(ry(math.radians(30)), [0, 0, 0])), "abb")["RobcalFrames.mod"]
    wobj = re.search(r"wobj_tracker := \[FALSE, TRUE, \"\", (\[\[.*?\]\])", text)
    assert numbers(wobj.group(1))[3:] == pytest.approx(
        [math.cos(math.radians(15)), 0, math.sin(math.radians(15)), 0], abs=1e-12)


def test_fanuc_by_hand():
    text = render(result_for(HAND), "fanuc")["ROBCAL_FRAMES.LS"]
    v = {int(i): float(x) for i, x in re.findall(r"PR\[81,(\d)\]=" + NUM, text)}
    assert [v[i] for i in range(1, 7)] == pytest.approx([1000.0, -250.5, 30.0, 90.0, 0.0, 90.0], abs=1e-9)
    assert "UFRAME[1]=PR[81] ;" in text and "UTOOL[1]=PR[82] ;" in text
    assert text.startswith("/PROG  ROBCAL_FRAMES") and "/MN" in text and text.rstrip().endswith("/END")
    # KUKA and FANUC agree on the matrix with C = W, B = P, A = R (here a turn with all three)
    r = rz(math.radians(30)) @ ry(math.radians(20)) @ rx(math.radians(10))
    t2 = render(result_for(Pose(r, [0, 0, 0])), "fanuc")["ROBCAL_FRAMES.LS"]
    v2 = {int(i): float(x) for i, x in re.findall(r"PR\[81,(\d)\]=" + NUM, t2)}
    assert [v2[4], v2[5], v2[6]] == pytest.approx([10.0, 20.0, 30.0], abs=1e-9)


def test_ros_by_hand():
    files = render(result_for(HAND), "ros")
    line = next(x for x in files["robcal_static_tf.sh"].splitlines() if "--child-frame-id tracker" in x)
    a = dict(re.findall(r"--([\w-]+) (\S+)", line))
    assert [float(a[k]) for k in ("x", "y", "z", "qx", "qy", "qz", "qw")] == pytest.approx(
        [1.0, -0.2505, 0.03, 0.5, 0.5, 0.5, 0.5], abs=1e-12)
    assert a["frame-id"] == "base_link"
    joint = next(j for j in ET.fromstring(files["robcal_frames.urdf.xacro"]).iter("joint")
                 if j.find("child").get("link") == "tracker")
    assert numbers(joint.find("origin").get("rpy")) == pytest.approx([math.pi / 2, 0, math.pi / 2], abs=1e-12)
    assert 'child_frame_id: "tracker"' in files["robcal_tf.yaml"]  # quoted: `null` stays a name


def test_same_kuka_and_ur_strings_as_result_json():
    from robcal.procedure.outputs.controller_files import controller_frames
    from robcal.procedure.outputs.exports import kuka_frame_literal, ur_pose_literal

    class Cal:
        pose = HAND.inverse()
        tcp_mm = np.array([11.92, -7.935, 95.366])

    cf = controller_frames(Cal())
    assert cf["kuka_base_data_tracker_frame"] == kuka_frame_literal(HAND)
    assert numbers(cf["kuka_base_data_tracker_frame"]) == pytest.approx([1000, -250.5, 30, 90, 0, 90],
                                                                        abs=1e-9)
    text = render(result_for(HAND), "kuka")["robcal_kuka.dat"]
    assert kuka_frame_literal(HAND, typed=False) in text
    assert cf["ur_tcp_reflector"] in render(result_for(HAND), "ur")["robcal_ur.script"]
    assert ur_pose_literal(HAND) in render(result_for(HAND), "ur")["robcal_ur.script"]


# ---- provenance, refusal, CLI ------------------------------------------------------------------
@pytest.mark.parametrize("fmt", ["kuka", "ur", "abb", "fanuc", "ros"])
def test_every_file_carries_provenance(fmt):
    for name, text in render(result_for(HAND), fmt, source="runs/x/result.json", sha256="f" * 64).items():
        head = text[:text.index("tracker frame in the robot base")]  # before the first frame
        assert "export of runs/x/result.json (sha256 ffffffffffffffff)" in head, name
        assert "verification PASSED on 30 points" in text, name
        assert "tracker model=AT960 serial=123 | robot model=KR16" in text, name


def test_failed_verification_refused_unless_forced():
    res = result_for(HAND, passed=False)
    with pytest.raises(ExportRefused, match="failed its verification"):
        render(res, "kuka")
    text = render(res, "kuka", force=True)["robcal_kuka.dat"]
    assert "WARNING: exported with --force although the verification FAILED" in text


def test_cli_export(tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "result.json").write_text(json.dumps(result_for(HAND)))
    assert main(["export", str(run), "--format", "fanuc", "--base-number", "3", "--tool-number", "5"]) == 0
    out = capsys.readouterr().out.split()
    assert out == [str(run / "export" / "ROBCAL_FRAMES.LS")]
    text = (run / "export" / "ROBCAL_FRAMES.LS").read_text()
    assert "UFRAME[3]=PR[81] ;" in text and "UTOOL[5]=PR[82] ;" in text
    bad = result_for(HAND, passed=False)
    (run / "result.json").write_text(json.dumps(bad))
    assert main(["export", str(run), "--format", "ur"]) == 2
    assert "failed its verification" in capsys.readouterr().err
    assert main(["export", str(run), "--format", "ur", "--force", "--out", str(tmp_path / "o")]) == 0
    assert (tmp_path / "o" / "robcal_ur.script").exists()
    assert main(["export", str(tmp_path / "nowhere"), "--format", "ur"]) == 2
    assert "cannot read the" in capsys.readouterr().err


def test_cell_frame_exported_when_the_result_has_one():
    res = result_for(HAND)
    cell_from_base = Pose(rz(0.5), [10.0, 20.0, 30.0])
    res["cell_from_base"] = cell_from_base.matrix.tolist()
    k = parse_kuka(render(res, "kuka")["robcal_kuka.dat"])
    close(k["BASE2"], cell_from_base.inverse().rotation, cell_from_base.inverse().translation_mm)
    f = parse_fanuc(render(res, "fanuc")["ROBCAL_FRAMES.LS"])
    close(f["UFRAME2"], cell_from_base.inverse().rotation, cell_from_base.inverse().translation_mm)
    close(f["UTOOL1"], np.eye(3), [11.92, -7.935, 95.366])


# ---- issue 22 items 9-12: names, parent frames, k, strict reading, all-or-nothing writing ---------
EVIL = "b$(touch PWNED)"


def _run_dir(tmp_path, res: dict, name: str = "run"):
    run = tmp_path / name
    run.mkdir()
    (run / "result.json").write_text(json.dumps(res))
    return run


def _run_script_with_stub_ros2(tmp_path, script_text: str) -> list[list[str]]:
    """Run robcal_static_tf.sh with bash in tmp_path, ``ros2`` a stub recording its arguments."""
    import os
    import shutil
    import subprocess

    stub_dir = tmp_path / "stub"
    stub_dir.mkdir()
    calls_dir = tmp_path / "ros2-calls"
    calls_dir.mkdir()
    # one file per call, written whole: the script may start its publishers side by side
    (stub_dir / "ros2").write_text("#!/bin/sh\n"
                                   f"printf '%s\\0' \"$@\" > \"$(mktemp -p {calls_dir} call.XXXXXX)\"\n")
    (stub_dir / "ros2").chmod(0o755)
    script = tmp_path / "robcal_static_tf.sh"
    script.write_text(script_text)
    env = {"PATH": f"{stub_dir}:{os.path.dirname(shutil.which('printf') or '/usr/bin/printf')}:/usr/bin:/bin"}
    r = subprocess.run(["bash", str(script)], cwd=tmp_path, env=env, capture_output=True, text=True,
                       timeout=30)
    assert r.returncode == 0, r.stderr
    return [f.read_text().split("\0")[:-1] for f in sorted(calls_dir.iterdir())]


@pytest.mark.parametrize(("option", "value"), [
    ("--base-link", EVIL), ("--base-link", "base link"), ("--base-link", 'base"link'),
    ("--flange-link", ""), ("--flange-link", "0tool"), ("--base-link", "/base_link"),
    ("--base-link", "a//b"), ("--flange-link", "tool0\n")])
def test_ros_frame_names_follow_the_ros_rules(tmp_path, capsys, option, value):
    run = _run_dir(tmp_path, result_for(HAND))
    assert main(["export", str(run), "--format", "ros", option, value]) == 2
    err = capsys.readouterr().err
    assert option in err and "letters, digits and underscores" in err and "Traceback" not in err
    assert not (run / "export").exists()
    assert not (tmp_path / "PWNED").exists()


def test_valid_namespaced_names_reach_ros2_intact(tmp_path, capsys):
    run = _run_dir(tmp_path, result_for(HAND))
    assert main(["export", str(run), "--format", "ros", "--base-link", "cell_1/base_link",
                 "--flange-link", "arm/tool0", "--out", str(tmp_path / "o")]) == 0
    calls = _run_script_with_stub_ros2(tmp_path, (tmp_path / "o" / "robcal_static_tf.sh").read_text())
    pairs = {(c[c.index("--frame-id") + 1], c[c.index("--child-frame-id") + 1]) for c in calls}
    assert pairs == {("cell_1/base_link", "tracker"), ("arm/tool0", "reflector")}


def test_ros_writer_quotes_every_value_even_unchecked_ones(tmp_path):
    """Defence in depth: the writer itself quotes (shlex) and escapes (XML), so even a name that
    bypassed the check cannot run a command or break the URDF."""
    import defusedxml.ElementTree as DET

    from robcal.procedure.outputs.exports import WRITERS, ExportOptions, frames_of

    flange = 'fl "ange" <&> \'x\''
    files = WRITERS["ros"](frames_of(result_for(HAND)), ["prov"],
                           ExportOptions(base_link=EVIL, flange_link=flange))
    calls = _run_script_with_stub_ros2(tmp_path, files["robcal_static_tf.sh"])
    assert not (tmp_path / "PWNED").exists()
    frame_ids = [c[c.index("--frame-id") + 1] for c in calls]
    assert sorted(frame_ids) == sorted([EVIL, flange])
    root = DET.fromstring(files["robcal_frames.urdf.xacro"])
    assert {j.find("parent").get("link") for j in root.iter("joint")} == {EVIL, flange}
    ids = re.findall(r"\{frame_id: (\"(?:[^\"\\]|\\.)*\")", files["robcal_tf.yaml"])
    assert sorted(json.loads(s) for s in ids) == sorted([EVIL, flange])


# ---- item 10: the parent frame of the base frame, per robot model ------------------------------
def ur_result(bft: Pose) -> dict:
    res = result_for(bft)
    res["provenance"]["devices"]["robot"] = {"controller": "UR 5.11.1.108318", "model": "UR5"}
    return res


def test_ur_export_lands_on_ur_description_base_not_base_link():
    # ur_description (ur.urdf.xacro): joint base_link-base_fixed_joint, parent base_link, child
    # base, origin xyz="0 0 0" rpy="0 0 ${pi}": base_link_from_base = Rz(π). The controller's
    # Base frame (the one result.json's tracker_from_base refers to) is ur_description's `base`.
    base_link_from_base = Pose(rz(math.pi), [0.0, 0.0, 0.0])
    bft = Pose(rz(0.7) @ rx(0.2), [2280.0, -140.0, 35.0])
    res = ur_result(bft)
    tracker_from_base = np.asarray(res["tracker_from_base"])
    files = render(res, "ros")
    for parsed in parse_ros(files):
        (parent, R, t), = [(p, *v) for (p, c), v in parsed.items() if c == "tracker"]
        exported = Pose(R, t)
        if parent == "base":
            base_link_from_tracker = base_link_from_base @ exported
        else:
            assert parent == "base_link", parent
            base_link_from_tracker = exported
        # tracker_from_base = tracker_from_base_link · base_link_from_base
        got = (base_link_from_tracker.inverse() @ base_link_from_base).matrix
        assert np.abs(got - tracker_from_base).max() < 1e-6
    assert "ur_description" in files["robcal_static_tf.sh"]
    # asked for base_link explicitly, the half turn is applied to it
    files = render(res, "ros", options=ExportOptions(base_link="base_link"))
    for parsed in parse_ros(files):
        R, t = parsed[("base_link", "tracker")]
        got = (Pose(R, t).inverse() @ base_link_from_base).matrix
        assert np.abs(got - tracker_from_base).max() < 1e-6


def test_kuka_export_keeps_base_link():
    files = render(result_for(HAND), "ros")
    for parsed in parse_ros(files):
        assert ("base_link", "tracker") in parsed


# ---- item 11: the coverage factor is the result's --------------------------------------------
def _with_k(k: float, where: str = "uncertainty") -> dict:
    res = result_for(HAND)
    if where == "uncertainty":
        res["uncertainty"]["k"] = k
    else:
        res["uncertainty_self_check"] = {"k": k}
    return res


@pytest.mark.parametrize("fmt", ["kuka", "ur", "abb", "fanuc", "ros"])
@pytest.mark.parametrize("where", ["uncertainty", "uncertainty_self_check"])
def test_exports_state_the_results_coverage_factor(fmt, where):
    for text in render(_with_k(2.3712345, where), fmt).values():
        assert "expanded uncertainty (k=2.37)" in text
        assert "(k=2)" not in text


def test_report_prints_k_to_two_decimals(tmp_path):
    from robcal.procedure.outputs.report import write_report

    res = _with_k(2.2276616965606144)
    v = res["verification"]
    v.update(rmse_axis_mm=[0.1, 0.05, 0.07], errors_mm=[0.1, 0.2, 0.23], errors_xyz_mm=[[0.1, 0, 0]] * 3)
    res["uncertainty"].update(translation_std_mm=[0.3, 0.1, 0.2], rotation_std_arcsec=[20, 40, 40],
                              tcp_std_mm=[0.1, 0.1, 0.3])
    text = write_report(res, tmp_path).read_text()
    assert "k=2.23 x" in text and "2.2276616965606144" not in text


# ---- item 12: numbers in range, strict reading, all-or-nothing writing -------------------------
@pytest.mark.parametrize(("fmt", "args", "words"), [
    ("kuka", ["--base-number", "33"], ["--base-number", "BASE_DATA", "1–32"]),
    ("kuka", ["--base-number", "99999"], ["--base-number", "1–32"]),
    ("kuka", ["--tool-number", "17"], ["--tool-number", "TOOL_DATA", "1–16"]),
    ("fanuc", ["--base-number", "10"], ["--base-number", "UFRAME", "1–9"]),
    ("fanuc", ["--tool-number", "11"], ["--tool-number", "UTOOL", "1–10"]),
    ("fanuc", ["--fanuc-pr", "99999"], ["--fanuc-pr", "PR", "1–100"]),
    ("fanuc", ["--fanuc-pr", "100"], ["--fanuc-pr", "1–100"]),  # two frames: PR[100], PR[101]
])
def test_frame_numbers_in_the_controllers_range(tmp_path, capsys, fmt, args, words):
    run = _run_dir(tmp_path, result_for(HAND))
    assert main(["export", str(run), "--format", fmt, *args]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert not (run / "export").exists()


def test_frame_numbers_at_the_top_of_the_range_pass(tmp_path):
    run = _run_dir(tmp_path, result_for(HAND))
    assert main(["export", str(run), "--format", "kuka", "--base-number", "32", "--tool-number", "16"]) == 0
    assert main(["export", str(run), "--format", "fanuc", "--base-number", "9", "--tool-number", "10",
                 "--fanuc-pr", "99"]) == 0
    # a cell frame needs a second base number: 32 + 1 is out of range
    res = result_for(HAND)
    res["cell_from_base"] = np.eye(4).tolist()
    run2 = _run_dir(tmp_path, res, "run2")
    assert main(["export", str(run2), "--format", "kuka", "--base-number", "32"]) == 2


def test_out_that_is_a_file_is_refused_before_writing(tmp_path, capsys):
    run = _run_dir(tmp_path, result_for(HAND))
    (tmp_path / "afile").write_text("x")
    assert main(["export", str(run), "--format", "ros", "--out", str(tmp_path / "afile")]) == 2
    err = capsys.readouterr().err
    assert "--out" in err and "not a folder" in err and "Traceback" not in err
    assert (tmp_path / "afile").read_text() == "x"


def test_ros_target_that_is_a_folder_writes_nothing(tmp_path, capsys):
    run = _run_dir(tmp_path, result_for(HAND))
    out = tmp_path / "o"
    (out / "robcal_tf.yaml").mkdir(parents=True)
    assert main(["export", str(run), "--format", "ros", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "robcal_tf.yaml" in err and "folder" in err
    assert sorted(p.name for p in out.iterdir()) == ["robcal_tf.yaml"]  # nothing else written


def test_read_only_out_folder_is_refused(tmp_path, capsys):
    import os

    if os.geteuid() == 0:
        # root writes anywhere: simulate the read-only folder by failing the temporary folder
        pytest.skip("running as root: permissions are not enforced")
    run = _run_dir(tmp_path, result_for(HAND))
    out = tmp_path / "ro"
    out.mkdir()
    out.chmod(0o555)
    try:
        assert main(["export", str(run), "--format", "ros", "--out", str(out)]) == 2
        assert "cannot write" in capsys.readouterr().err
        assert list(out.iterdir()) == []
    finally:
        out.chmod(0o755)


def test_a_failure_while_writing_leaves_no_files(tmp_path, capsys, monkeypatch):
    """Root ignores permissions, so the write failure is injected: nothing reaches --out."""
    from pathlib import Path

    run = _run_dir(tmp_path, result_for(HAND))
    out = tmp_path / "o"
    real = Path.write_text
    calls = {"n": 0}

    def flaky(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError(28, "No space left on device")
        return real(self, *a, **kw)

    monkeypatch.setattr(Path, "write_text", flaky)
    assert main(["export", str(run), "--format", "ros", "--out", str(out)]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert not out.exists() or list(out.iterdir()) == []


@pytest.mark.parametrize(("edit", "words"), [
    (lambda r: r["verification"].update(passed="false"), ["verification.passed", "true or false"]),
    (lambda r: r.update(tcp_mm=[1.0, float("nan"), 2.0]), ["result.json", "tcp_mm[1]", "finite"]),
    (lambda r: r.update(base_from_tracker=np.eye(4).tolist()),
     ["base_from_tracker", "tracker_from_base", "inverse"]),
])
def test_result_read_strictly(tmp_path, capsys, edit, words):
    res = result_for(HAND)
    edit(res)
    run = _run_dir(tmp_path, res)
    assert main(["export", str(run), "--format", "kuka"]) == 2
    err = capsys.readouterr().err
    assert all(w in err for w in words), err
    assert "Traceback" not in err


def test_stored_base_from_tracker_that_agrees_passes(tmp_path):
    res = result_for(HAND)
    res["base_from_tracker"] = HAND.matrix.tolist()
    assert main(["export", str(_run_dir(tmp_path, res)), "--format", "kuka"]) == 0


def test_passed_true_over_tolerance_is_not_exported_as_passed(tmp_path, capsys):
    res = result_for(HAND)
    res["verification"].update(max_error_mm=0.9, tolerance_mm=0.5, passed=True)
    run = _run_dir(tmp_path, res)
    assert main(["export", str(run), "--format", "kuka"]) == 2
    assert "FAILED" in capsys.readouterr().err
    assert main(["export", str(run), "--format", "kuka", "--force"]) == 0
    text = (run / "export" / "robcal_kuka.dat").read_text()
    assert "PASSED" not in text and "verification FAILED" in text
