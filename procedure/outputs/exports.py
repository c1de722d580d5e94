"""A calibration in the form a robot controller or ROS takes (``robcal export``).

What is exported, from a run's ``result.json``:

- the **base frame**: the tracker frame (or, with monuments, the cell frame) expressed in the
  robot base, ``base_from_tracker``: loaded as a KUKA ``BASE_DATA``, a UR feature, an ABB
  ``wobjdata`` user frame, a FANUC ``UFRAME``, or a ROS ``base_link → tracker`` transform, it
  lets the robot move in tracker (cell) coordinates;
- the **tool**: the reflector centre in the flange frame, ``flange_from_reflector`` (the optical
  TCP; orientation that of the flange).

Conventions, each from the vendor's own documentation (docs/exports.md):

| format | translation | rotation |
|---|---|---|
| KUKA KRL ``FRAME`` | mm | A, B, C deg: ``R = Rz(A)·Ry(B)·Rx(C)`` |
| UR URScript ``p[…]`` | m | rotation vector (axis·angle, rad) |
| ABB RAPID ``pose`` | mm | unit quaternion q1..q4 = w, x, y, z |
| FANUC ``UFRAME``/``UTOOL`` | mm | W, P, R deg: ``R = Rz(R)·Ry(P)·Rx(W)`` |
| ROS tf / URDF | m | quaternion x, y, z, w (tf); roll-pitch-yaw about fixed X, Y, Z (URDF) |

The angle conversions are robcal's one implementation (``robcal.geometry``); this module
only formats. Every number is written with enough digits that parsing the file back gives the
pose to 1e-9 (mm, deg, m, rad); the controller rounds to its own REAL precision on load (a
32-bit REAL holds about 0.5 µm at 4 m). Controllers reference a base frame to WORLD: the files
assume the robot base is the world frame (KUKA ``$ROBROOT``, ABB base frame, FANUC world at
their defaults); if it is not, compose with that offset first.

Every file starts with a provenance comment: robcal version, the result file and its SHA-256,
the run name and time, the configuration hash, the devices, the verification verdict and the
expanded uncertainty. A result whose verification failed is refused unless ``force=True``.
"""

from __future__ import annotations

import json
import math
import os
import re
import shlex
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from xml.sax.saxutils import escape as xml_escape
from xml.sax.saxutils import quoteattr

import numpy as np

from robcal import __version__
from robcal.errors import ConfigError, InputFileError
from robcal.geometry import Pose, matrix_to_fanuc_wpr_deg

FORMATS = ("kuka", "ur", "abb", "fanuc", "ros")


class ExportRefused(ConfigError):
    """The result is not fit to be loaded into a controller (failed verification)."""


@dataclass(frozen=True)
class Frame:
    """One transform to export: ``parent_from_child`` with names for both ends."""

    name: str            # identifier-safe name of the child frame ("tracker", "reflector")
    kind: str            # "base" (a user frame / work object) or "tool"
    parent_from_child: Pose
    what: str            # one line for the comment
    parent: str | None = None  # ROS parent link, when render() chose it (else the options')


@dataclass(frozen=True)
class ExportOptions:
    base_number: int = 1          # KUKA BASE_DATA[n], FANUC UFRAME[n]
    tool_number: int = 1          # KUKA TOOL_DATA[n], FANUC UTOOL[n]
    fanuc_pr: int = 81            # first position register the FANUC program uses (one per frame)
    base_link: str | None = None  # ROS parent of the base frame (None: the robot model's, ROS_BASE)
    flange_link: str = "tool0"    # ROS parent of the tool frame


# ---- controller ranges, as the vendors document them (docs/exports.md) --------------------------
#: option → {format: (first, last, what)}: KUKA KSS $config.dat declares BASE_DATA[32] and
#: TOOL_DATA[16]; FANUC R-30iA/B have user frames UFRAME[1..9] (0 is world), tool frames
#: UTOOL[1..10] and, in the standard configuration, position registers PR[1..100].
NUMBER_RANGES: dict[str, dict[str, tuple[int, int, str]]] = {
    "base_number": {"kuka": (1, 32, "KUKA BASE_DATA"), "fanuc": (1, 9, "FANUC UFRAME")},
    "tool_number": {"kuka": (1, 16, "KUKA TOOL_DATA"), "fanuc": (1, 10, "FANUC UTOOL")},
    "fanuc_pr": {"fanuc": (1, 100, "FANUC position registers PR")},
}

#: A ROS 2 / tf2 frame id robcal accepts: tokens of letters, digits and underscores, not
#: starting with a digit, joined by single slashes; no leading slash (tf2 drops it).
FRAME_RULE = ("letters, digits and underscores in tokens joined by single '/', each token not "
              "starting with a digit, no leading or trailing '/' (ROS 2 names, tf2 frame ids)")
_FRAME_RE = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(?:/[A-Za-z_][A-Za-z0-9_]*)*")

#: The parent of the base frame per robot family in its ROS description. The controller's Base
#: frame (the one tracker_from_base refers to) is, in ur_description, the link ``base``;
#: ``base_link → base`` is a half turn about z (joint base_link-base_fixed_joint, rpy 0 0 π). In
#: the ROS-Industrial descriptions of KUKA arms (kuka_experimental) ``base_link`` coincides with
#: the controller's base. Offsets: ``name_from_controller_base`` for a parent name asked for.
ROS_BASE: dict[str, tuple[str, dict[str, np.ndarray]]] = {
    "ur": ("base", {"base": np.eye(4),
                    "base_link": np.diag([-1.0, -1.0, 1.0, 1.0])}),  # base_link_from_base = Rz(π)
    "other": ("base_link", {}),
}


def robot_family(result: dict[str, Any]) -> str:
    """``"ur"`` for a Universal Robots run (the robot identity says so), else ``"other"``."""
    prov = result.get("provenance") or {}
    devices = prov.get("devices") or result.get("devices") or {}
    robot = devices.get("robot") or {} if isinstance(devices, dict) else {}
    if not isinstance(robot, dict):
        return "other"
    text = " ".join(str(robot.get(k, "")) for k in ("driver", "model", "controller"))
    return "ur" if re.search(r"(^|\s)(ur[-_]?rtde|UR\d|UR\s+\d|ur\d+e?)", text) else "other"


def check_options(opt: ExportOptions, fmt: str, n_base: int = 1, n_tool: int = 1) -> None:
    """Refuse numbers out of the controller's range and ROS names outside the ROS rules, naming
    the option and the rule (exit 2)."""
    counts = {"base_number": n_base, "tool_number": n_tool, "fanuc_pr": n_base + n_tool}
    for name, per_fmt in NUMBER_RANGES.items():
        value = getattr(opt, name)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"--{name.replace('_', '-')} {value!r}: expected a whole number")
        if fmt not in per_fmt:
            if value < 1:
                raise ConfigError(f"--{name.replace('_', '-')} {value}: expected a number ≥ 1")
            continue
        lo, hi, what = per_fmt[fmt]
        last = value + counts[name] - 1
        if value < lo or last > hi:
            used = f"[{value}]" if counts[name] == 1 else f"[{value}..{last}] ({counts[name]} frames)"
            raise ConfigError(f"--{name.replace('_', '-')} {value}: {what}{used} is outside the "
                              f"controller's range {lo}–{hi}")
    if fmt == "ros":
        for name in ("base_link", "flange_link"):
            value = getattr(opt, name)
            if value is None and name == "base_link":
                continue
            if not isinstance(value, str) or not _FRAME_RE.fullmatch(value):
                raise ConfigError(f"--{name.replace('_', '-')} {value!r}: not a ROS frame name: "
                                  f"expected {FRAME_RULE}")


# ---- number formatting: one place, enough digits for a 1e-9 round trip ------------------------
def _mm(v: float) -> str:
    return f"{v:.9f}"


def _deg(v: float) -> str:
    return f"{v:.10f}"


def _m(v: float) -> str:
    return f"{v:.12f}"


def _unit(v: float) -> str:
    """Rotation vector (rad), quaternion components."""
    return f"{v:.12f}"


def _clean_zero(x: float) -> float:
    return 0.0 if abs(x) < 1e-15 else float(x)


# ---- the formats --------------------------------------------------------------------------------
def kuka_frame_literal(pose: Pose, *, typed: bool = True) -> str:
    """A KRL ``FRAME`` aggregate: ``{FRAME: X …, Y …, Z …, A …, B …, C …}`` (mm, deg)."""
    x, y, z, a, b, c = (_clean_zero(v) for v in pose.to_kuka())
    body = (f"X {_mm(x)}, Y {_mm(y)}, Z {_mm(z)}, A {_deg(a)}, B {_deg(b)}, C {_deg(c)}")
    return f"{{FRAME: {body}}}" if typed else f"{{{body}}}"


def ur_pose_literal(pose: Pose) -> str:
    """A URScript pose ``p[x, y, z, rx, ry, rz]`` (m, rotation vector rad)."""
    v = [_clean_zero(x) for x in pose.to_ur()]
    return "p[" + ", ".join([*(_m(x) for x in v[:3]), *(_unit(x) for x in v[3:])]) + "]"


def abb_pose_literal(pose: Pose) -> str:
    """A RAPID ``pose``: ``[[x, y, z], [q1, q2, q3, q4]]`` (mm, quaternion w, x, y, z)."""
    t = [_clean_zero(x) for x in pose.translation_mm]
    q = [_clean_zero(x) for x in pose.quat_wxyz()]
    return "[[" + ", ".join(_mm(x) for x in t) + "], [" + ", ".join(_unit(x) for x in q) + "]]"


def fanuc_xyzwpr(pose: Pose) -> tuple[float, float, float, float, float, float]:
    """(X, Y, Z mm, W, P, R deg), ``R = Rz(R)·Ry(P)·Rx(W)``."""
    w, p, r = matrix_to_fanuc_wpr_deg(pose.rotation)
    x, y, z = (float(v) for v in pose.translation_mm)
    return tuple(_clean_zero(v) for v in (x, y, z, w, p, r))  # type: ignore[return-value]


def urdf_rpy(pose: Pose) -> tuple[float, float, float]:
    """URDF ``rpy``: roll, pitch, yaw (rad) about the fixed X, Y, Z axes, ``R = Rz(y)·Ry(p)·Rx(r)``."""
    w, p, r = matrix_to_fanuc_wpr_deg(pose.rotation)
    return tuple(_clean_zero(float(np.radians(v))) for v in (w, p, r))  # type: ignore[return-value]


def _numbered(frames: list[Frame], opt: ExportOptions) -> list[tuple[Frame, int]]:
    """Each frame with its controller number: base frames from ``base_number`` up, tools from
    ``tool_number`` up."""
    nxt = {"base": opt.base_number, "tool": opt.tool_number}
    out = []
    for f in frames:
        out.append((f, nxt[f.kind]))
        nxt[f.kind] += 1
    return out


def _kuka(frames: list[Frame], prov: list[str], opt: ExportOptions) -> dict[str, str]:
    lines = [f"; {p}" for p in prov]
    lines.append("; paste into KRC:\\R1\\System\\$config.dat (or set via the HMI frame menus)")
    for f, n in _numbered(frames, opt):
        arr = "BASE" if f.kind == "base" else "TOOL"
        lines.append(f"; {arr}_DATA[{n}]: {f.what}")
        lines.append(f"{arr}_DATA[{n}]={kuka_frame_literal(f.parent_from_child, typed=False)}")
        lines.append(f'{arr}_NAME[{n},]="{f.name}"')
    return {"robcal_kuka.dat": "\n".join(lines) + "\n"}


def _ur(frames: list[Frame], prov: list[str], opt: ExportOptions) -> dict[str, str]:
    lines = [f"# {p}" for p in prov]
    lines.append("# URScript: run before the program (or enter the values in Installation > "
                 "Features / TCP); the base frame is a feature pose in the robot base")
    for f in frames:
        var = f"robcal_{f.name}_{'feature' if f.kind == 'base' else 'tcp'}"
        lines.append(f"# {var}: {f.what}")
        lines.append(f"global {var} = {ur_pose_literal(f.parent_from_child)}")
    tools = [f for f in frames if f.kind == "tool"]
    if tools:
        lines.append(f"set_tcp(robcal_{tools[0].name}_tcp)")
    return {"robcal_ur.script": "\n".join(lines) + "\n"}


# tool0's own load: RAPID needs a mass > 0; the real tool's load must be entered
_ABB_NO_LOAD = "[0.001, [0, 0, 0.001], [1, 0, 0, 0], 0, 0, 0]"


def _abb(frames: list[Frame], prov: list[str], opt: ExportOptions) -> dict[str, str]:
    lines = ["MODULE RobcalFrames"]
    lines += [f"  ! {p}" for p in prov]
    for f in frames:
        lines.append(f"  ! {f.what}")
        if f.kind == "base":
            # [robhold, ufprog, ufmec, uframe, oframe]
            lines.append(f'  PERS wobjdata wobj_{f.name} := [FALSE, TRUE, "", '
                         f"{abb_pose_literal(f.parent_from_child)}, [[0, 0, 0], [1, 0, 0, 0]]];")
        else:
            lines.append("  ! load data: tool0's placeholder; enter the real tool's mass and centre of "
                         "gravity")
            lines.append(f"  PERS tooldata tool_{f.name} := [TRUE, "
                         f"{abb_pose_literal(f.parent_from_child)}, {_ABB_NO_LOAD}];")
    lines.append("ENDMODULE")
    return {"RobcalFrames.mod": "\n".join(lines) + "\n"}


def _fanuc(frames: list[Frame], prov: list[str], opt: ExportOptions) -> dict[str, str]:
    body = [f"! {p.replace(';', ',')} ;" for p in prov]
    for k, (f, n) in enumerate(_numbered(frames, opt)):
        pr = opt.fanuc_pr + k
        x, y, z, w, p, r = fanuc_xyzwpr(f.parent_from_child)
        body.append(f"! {f.what.replace(';', ',')} ;")
        body.append(f"PR[{pr}]=LPOS ;")
        body.append(f"PR[{pr}]=PR[{pr}]-PR[{pr}] ;")
        for i, v in enumerate((x, y, z, w, p, r), start=1):
            body.append(f"PR[{pr},{i}]={_mm(v) if i <= 3 else _deg(v)} ;")
        if f.kind == "base":
            body.append(f"UFRAME[{n}]=PR[{pr}] ;")
        else:
            body.append(f"UTOOL[{n}]=PR[{pr}] ;")
    lines = ["/PROG  ROBCAL_FRAMES", "/ATTR", "OWNER\t\t= MNEDITOR;", 'COMMENT\t\t= "robcal frames";',
             "PROG_SIZE\t= 0;", "FILE_NAME\t= ;", "VERSION\t\t= 0;", f"LINE_COUNT\t= {len(body)};",
             "MEMORY_SIZE\t= 0;", "PROTECT\t\t= READ_WRITE;", "DEFAULT_GROUP\t= 1,*,*,*,*;", "/MN"]
    lines += [f"{i:4d}:  {b}" for i, b in enumerate(body, start=1)]
    lines += ["/POS", "/END"]
    return {"ROBCAL_FRAMES.LS": "\n".join(lines) + "\n"}


def _ros(frames: list[Frame], prov: list[str], opt: ExportOptions) -> dict[str, str]:
    """Every value written is quoted for its file: ``shlex.quote`` in the shell script, a JSON
    (double-quoted YAML) string in the YAML, ``quoteattr``/``escape`` in the URDF; render() has
    already refused names outside the ROS rules, so this is the second line of defence."""
    def parent(f: Frame) -> str:
        if f.parent is not None:
            return f.parent
        return (opt.base_link or "base_link") if f.kind == "base" else opt.flange_link

    def comment(text: str) -> str:  # inside <!-- -->: no "--", nothing markup-like
        return xml_escape(" ".join(text.split()).replace("--", "- -"))

    q = shlex.quote
    sh = ["#!/bin/sh"] + [f"# {p}" for p in prov]
    yml = [f"# {p}" for p in prov] + ["transforms:"]
    urdf = ['<?xml version="1.0"?>', "<!--", *(f"  {comment(p)}" for p in prov), "-->",
            '<robot name="robcal_frames" xmlns:xacro="http://www.ros.org/wiki/xacro">']
    for f in frames:
        t = f.parent_from_child.translation_mm / 1000.0
        quat = f.parent_from_child.quat_wxyz()
        tx, ty, tz = (_clean_zero(v) for v in t)
        qw, qx, qy, qz = (_clean_zero(v) for v in quat)
        par = parent(f)
        sh.append(f"# {' '.join(f.what.split())}")
        sh.append(f"ros2 run tf2_ros static_transform_publisher --x {_m(tx)} --y {_m(ty)} --z {_m(tz)} "
                  f"--qx {_unit(qx)} --qy {_unit(qy)} --qz {_unit(qz)} --qw {_unit(qw)} "
                  f"--frame-id {q(par)} --child-frame-id {q(f.name)} &")
        yml += [f"  # {' '.join(f.what.split())}",
                f"  - header: {{frame_id: {json.dumps(par)}}}",
                f"    child_frame_id: {json.dumps(f.name)}",
                "    transform:",
                f"      translation: {{x: {_m(tx)}, y: {_m(ty)}, z: {_m(tz)}}}",
                f"      rotation: {{x: {_unit(qx)}, y: {_unit(qy)}, z: {_unit(qz)}, w: {_unit(qw)}}}"]
        rr, pp, yy = urdf_rpy(f.parent_from_child)
        urdf += [f"  <!-- {comment(f.what)} -->",
                 f"  <link name={quoteattr(f.name)}/>",
                 f"  <joint name={quoteattr(f'{par}_to_{f.name}')} type=\"fixed\">",
                 f"    <parent link={quoteattr(par)}/>",
                 f"    <child link={quoteattr(f.name)}/>",
                 f'    <origin xyz="{_m(tx)} {_m(ty)} {_m(tz)}" rpy="{_unit(rr)} {_unit(pp)} {_unit(yy)}"/>',
                 "  </joint>"]
    sh.append("wait")
    urdf.append("</robot>")
    return {"robcal_static_tf.sh": "\n".join(sh) + "\n",
            "robcal_tf.yaml": "\n".join(yml) + "\n",
            "robcal_frames.urdf.xacro": "\n".join(urdf) + "\n"}


WRITERS: dict[str, Callable[[list[Frame], list[str], ExportOptions], dict[str, str]]] = {
    "kuka": _kuka, "ur": _ur, "abb": _abb, "fanuc": _fanuc, "ros": _ros,
}


# ---- from a result ------------------------------------------------------------------------------
def frames_of(result: dict[str, Any]) -> list[Frame]:
    """The frames a result defines: the base frame(s), then the tool."""
    tfb = Pose.from_matrix(np.asarray(result["tracker_from_base"], dtype=float))
    frames = [Frame("tracker", "base", tfb.inverse(),
                    "tracker frame in the robot base (base_from_tracker)")]
    cfb = result.get("cell_from_base")
    if isinstance(cfb, dict) and "matrix" in cfb:
        cfb = cfb["matrix"]
    if cfb is not None:
        frames.append(Frame("cell", "base", Pose.from_matrix(np.asarray(cfb, dtype=float)).inverse(),
                            "cell (monument) frame in the robot base (base_from_cell)"))
    tcp = np.asarray(result["tcp_mm"], dtype=float)
    frames.append(Frame("reflector", "tool", Pose(np.eye(3), tcp),
                        "reflector centre in the flange frame (optical TCP, flange orientation)"))
    return frames


def verification_state(result: dict[str, Any]) -> tuple[bool | None, str]:
    """(passed, one line). The verdict is recomputed from the stored maximum error and tolerance:
    a stored ``passed: true`` with the maximum error over the tolerance is FAILED."""
    v = result.get("verification") or {}
    if not v.get("n_points"):
        return None, "not verified (no verification points)"
    ok = v.get("passed") is True
    tol, worst = v.get("tolerance_mm"), v.get("max_error_mm")
    contradiction = ""
    if ok and isinstance(tol, (int, float)) and isinstance(worst, (int, float)) and not worst <= tol:
        ok = False
        contradiction = (f"; the stored verdict says passed but the maximum error {worst:.4f} mm is "
                         f"over the tolerance {tol} mm")
    return ok, (f"verification {'PASSED' if ok else 'FAILED'} on {v['n_points']} points: RMSE "
                f"{v['rmse_mm']:.4f} mm, max {v['max_error_mm']:.4f} mm "
                f"(tolerance {v.get('tolerance_mm')} mm){contradiction}")


# the keys of a device identity worth a line in a controller file (not addresses or start poses)
_IDENTITY_KEYS = ("driver", "dialect", "model", "serial", "firmware", "rob_type", "controller", "version")


def provenance_lines(result: dict[str, Any], source: str, sha256: str) -> list[str]:
    prov = result.get("provenance") or {}
    u = result.get("uncertainty") or {}
    devices = prov.get("devices") or result.get("devices") or {}
    lines = [
        f"robcal {__version__} export of {source} (sha256 {sha256[:16]})",
        f"run {result.get('name', '?')} created {result.get('created_utc', '?')}, "
        f"config sha256 {str(prov.get('config_sha256', '?'))[:16]}",
        " | ".join(f"{kind} " + (" ".join(f"{k}={v}" for k, v in dict(devices.get(kind) or {}).items()
                                         if k in _IDENTITY_KEYS and v) or "?")
                  for kind in ("tracker", "robot")),
        verification_state(result)[1],
    ]
    if u.get("translation_expanded_mm"):
        def fmt(key: str, spec: str) -> str:
            return "/".join(f"{v:{spec}}" for v in u.get(key, []))

        lines.append(f"expanded uncertainty ({coverage_text(result)}): "
                     f"base {fmt('translation_expanded_mm', '.3f')} mm, "
                     f"{fmt('rotation_expanded_arcsec', '.1f')} arcsec, "
                     f"TCP {fmt('tcp_expanded_mm', '.3f')} mm")
    lines.append("units and conventions: docs/exports.md, base frames assume robot base = world")
    return [" ".join(line.split()) for line in lines]  # one comment line each, whatever a name holds


def coverage_factor(result: dict[str, Any]) -> float | None:
    """The coverage factor the result's expanded uncertainties were computed with: the
    uncertainty section's ``k``, else the self-check's; ``None`` when the result does not say."""
    for section in ("uncertainty", "uncertainty_self_check"):
        k = (result.get(section) or {}).get("k")
        if isinstance(k, (int, float)) and not isinstance(k, bool) and math.isfinite(k):
            return float(k)
    return None


def coverage_text(result: dict[str, Any]) -> str:
    """``k=2.37`` (two decimals), or ``k not stated`` for an old result without one."""
    k = coverage_factor(result)
    return "k not stated" if k is None else f"k={k:.2f}"


def render(result: dict[str, Any], fmt: str, *, source: str = "result.json", sha256: str = "",
           options: ExportOptions | None = None, force: bool = False) -> dict[str, str]:
    """File name → text of the export in ``fmt``. Refuses a failed verification unless ``force``."""
    if fmt not in WRITERS:
        raise ConfigError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    ok, text = verification_state(result)
    if ok is False and not force:
        raise ExportRefused(f"{source}: {text}; refusing to export a calibration that failed its "
                            "verification (--force exports it anyway)")
    opt = options or ExportOptions()
    frames = frames_of(result)
    check_options(opt, fmt, n_base=sum(f.kind == "base" for f in frames),
                  n_tool=sum(f.kind == "tool" for f in frames))
    prov = provenance_lines(result, source, sha256)
    if ok is False:
        prov.insert(0, "WARNING: exported with --force although the verification FAILED")
    if fmt == "ros":
        frames, note = ros_base_frames(frames, result, opt)
        prov.append(note)
    return WRITERS[fmt](frames, prov, opt)


def ros_base_frames(frames: list[Frame], result: dict[str, Any],
                    opt: ExportOptions) -> tuple[list[Frame], str]:
    """The base frames re-parented for ROS: on the robot family's link that is the controller's
    base frame (``ROS_BASE``), or on ``--base-link`` with that link's known offset applied."""
    family = robot_family(result)
    default, offsets = ROS_BASE[family]
    name = opt.base_link or default
    link_from_base = Pose.from_matrix(offsets.get(name, np.eye(4)))
    out = [Frame(f.name, f.kind, link_from_base @ f.parent_from_child, f.what, parent=name)
           if f.kind == "base" else f for f in frames]
    if family == "ur":
        note = (f"ROS parent of the base frames: {name}; the UR controller's Base frame is "
                "ur_description's link 'base' (base_link -> base is a half turn about z, rpy 0 0 pi)"
                + ("; the half turn is applied here" if name == "base_link" else "")
                + ("" if name in offsets else f"; {name} is assumed to coincide with 'base'"))
    else:
        note = (f"ROS parent of the base frames: {name}, assumed to coincide with the controller's "
                "base frame (as base_link does in the ROS-Industrial KUKA descriptions)")
    return out, note


def load_result(path: str | Path) -> tuple[dict[str, Any], str, Path]:
    """A run folder or its result.json → (result, sha256, path), read strictly: the transforms
    finite and rigid, ``tcp_mm`` three finite numbers, a stored ``base_from_tracker`` the inverse
    of ``tracker_from_base`` (1e-6), the verification's numbers numbers and ``passed`` a JSON
    boolean. Every refusal names the file and the key."""
    from robcal.procedure.outputs.formats import load_calibration

    p = Path(path)
    if p.is_dir():
        p = p / "result.json"
    res = load_calibration(p)  # tracker_from_base (finite, rigid) and tcp_mm (finite), or refused
    sha = res.pop("_sha256")
    res.pop("_path", None)
    tfb = np.asarray(res["tracker_from_base"], dtype=float)
    if "base_from_tracker" in res:
        bft = res["base_from_tracker"]
        try:
            arr = np.asarray(bft, dtype=float)
            ok_shape = arr.shape == (4, 4) and bool(np.isfinite(arr).all())
        except (ValueError, TypeError):
            ok_shape = False
        if not ok_shape:
            raise InputFileError(f"{p}: base_from_tracker: expected a finite 4×4 transform")
        dev = float(np.abs(arr - np.linalg.inv(tfb)).max())
        if dev > 1e-6:
            raise InputFileError(f"{p}: base_from_tracker is not the inverse of tracker_from_base "
                                 f"(they differ by up to {dev:.3g} beyond 1e-6): the file is "
                                 "inconsistent, refusing to guess which one is right")
    for key in ("cell_from_base",):
        if res.get(key) is not None:
            m = res[key]["matrix"] if isinstance(res[key], dict) and "matrix" in res[key] else res[key]
            try:
                arr = np.asarray(m, dtype=float)
                Pose.from_matrix(arr)
                good = arr.shape == (4, 4) and bool(np.isfinite(arr).all())
            except (ValueError, TypeError):
                good = False
            if not good:
                raise InputFileError(f"{p}: {key}: expected a finite 4×4 rigid transform")
    v = res.get("verification")
    if v is not None:
        if not isinstance(v, dict):
            raise InputFileError(f"{p}: verification: expected a JSON object")
        if "passed" in v and v["passed"] is not None and not isinstance(v["passed"], bool):
            raise InputFileError(f"{p}: verification.passed: expected true or false (a JSON "
                                 f"boolean), found {v['passed']!r:.40}")
        for key in ("n_points", "rmse_mm", "max_error_mm", "tolerance_mm"):
            x = v.get(key)
            if x is None and key == "tolerance_mm":
                continue
            if v.get("n_points") and (isinstance(x, bool) or not isinstance(x, (int, float))
                                      or not math.isfinite(x)):
                raise InputFileError(f"{p}: verification.{key}: expected a finite number, found "
                                     f"{x!r:.40}")
    return res, sha, p


def export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None, *,
           options: ExportOptions | None = None, force: bool = False) -> list[Path]:
    """Render, check the output folder, then write all the files or none: they are written into
    a temporary folder inside ``out`` and moved into place once every one is written."""
    res, sha, p = load_result(run_dir)
    files = render(res, fmt, source=str(p), sha256=sha, options=options, force=force)
    out = Path(out_dir) if out_dir is not None else p.parent / "export"
    where = "--out " if out_dir is not None else ""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"{where}{out}: not a folder (a file of that name exists)")
    for name in files:
        target = out / name
        if target.is_dir() or (target.exists() and not target.is_file()):
            raise ConfigError(f"{where}{out}: {name} is a folder (or not a regular file): "
                              "refusing to write over it; nothing was written")
    created = not out.exists()
    tmp: Path | None = None
    try:
        out.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=".robcal-export-", dir=out))
        for name, text in files.items():
            (tmp / name).write_text(text, encoding="utf-8")
        written: list[Path] = []
        for name in files:  # renames within one folder: they do not fail once the writes passed
            os.replace(tmp / name, out / name)
            written.append(out / name)
    except OSError as exc:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            tmp = None
        if created:
            shutil.rmtree(out, ignore_errors=True)
        done = locals().get("written") or []
        raise InputFileError(f"{where}{out}: cannot write the export: {exc.strerror or exc}; "
                             + (f"only {', '.join(x.name for x in done)} replaced" if done
                                else "nothing was written")) from exc
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return written
