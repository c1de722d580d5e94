"""The files a robot controller or ROS takes, one writer per format (``robcal export``).

Each writer takes the frames to export (:class:`Frame`: ``parent_from_child``, mm), the
provenance comment's lines and the numbering options, and returns file name → text.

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
"""

from __future__ import annotations

import json
import shlex
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from xml.sax.saxutils import escape as xml_escape
from xml.sax.saxutils import quoteattr

import numpy as np

from robcal.geometry import Pose, matrix_to_fanuc_wpr_deg

FORMATS = ("kuka", "ur", "abb", "fanuc", "ros")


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


def controller_frames(cal: Any) -> dict[str, str]:
    """A calibration (``cal.pose``: tracker_from_base, ``cal.tcp_mm``) in the controllers' own
    formats, from the same code as ``robcal export`` (procedure/outputs/exports.py): KUKA FRAME
    literals (mm, A, B, C deg about Z, Y, X) and UR poses (m, rotation vector); result.json's
    ``controller_frames``."""
    base_from_tracker = cal.pose.inverse()
    reflector = Pose(np.eye(3), cal.tcp_mm)
    return {
        "kuka_base_data_tracker_frame": kuka_frame_literal(base_from_tracker),
        "kuka_tool_data_reflector": kuka_frame_literal(reflector),
        "ur_feature_tracker_frame": ur_pose_literal(base_from_tracker),
        "ur_tcp_reflector": ur_pose_literal(reflector),
    }
