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

import hashlib
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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


@dataclass(frozen=True)
class ExportOptions:
    base_number: int = 1          # KUKA BASE_DATA[n], FANUC UFRAME[n]
    tool_number: int = 1          # KUKA TOOL_DATA[n], FANUC UTOOL[n]
    fanuc_pr: int = 81            # first position register the FANUC program uses (one per frame)
    base_link: str = "base_link"  # ROS parent of the base frame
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
    def parent(f: Frame) -> str:
        return opt.base_link if f.kind == "base" else opt.flange_link

    sh = ["#!/bin/sh"] + [f"# {p}" for p in prov]
    yml = [f"# {p}" for p in prov] + ["transforms:"]
    urdf = ['<?xml version="1.0"?>', "<!--", *(f"  {p.replace('--', '- -')}" for p in prov), "-->",
            '<robot name="robcal_frames" xmlns:xacro="http://www.ros.org/wiki/xacro">']
    for f in frames:
        t = f.parent_from_child.translation_mm / 1000.0
        q = f.parent_from_child.quat_wxyz()
        tx, ty, tz = (_clean_zero(v) for v in t)
        qw, qx, qy, qz = (_clean_zero(v) for v in q)
        sh.append(f"# {f.what}")
        sh.append(f"ros2 run tf2_ros static_transform_publisher --x {_m(tx)} --y {_m(ty)} --z {_m(tz)} "
                  f"--qx {_unit(qx)} --qy {_unit(qy)} --qz {_unit(qz)} --qw {_unit(qw)} "
                  f"--frame-id {parent(f)} --child-frame-id {f.name} &")
        yml += [f"  # {f.what}",
                f"  - header: {{frame_id: {parent(f)}}}",
                f"    child_frame_id: {f.name}",
                "    transform:",
                f"      translation: {{x: {_m(tx)}, y: {_m(ty)}, z: {_m(tz)}}}",
                f"      rotation: {{x: {_unit(qx)}, y: {_unit(qy)}, z: {_unit(qz)}, w: {_unit(qw)}}}"]
        rr, pp, yy = urdf_rpy(f.parent_from_child)
        urdf += [f"  <!-- {f.what.replace('--', '- -')} -->",
                 f'  <link name="{f.name}"/>',
                 f'  <joint name="{parent(f)}_to_{f.name}" type="fixed">',
                 f'    <parent link="{parent(f)}"/>',
                 f'    <child link="{f.name}"/>',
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
    v = result.get("verification") or {}
    if not v.get("n_points"):
        return None, "not verified (no verification points)"
    ok = bool(v.get("passed"))
    return ok, (f"verification {'PASSED' if ok else 'FAILED'} on {v['n_points']} points: RMSE "
                f"{v['rmse_mm']:.4f} mm, max {v['max_error_mm']:.4f} mm "
                f"(tolerance {v.get('tolerance_mm')} mm)")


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

        lines.append(f"expanded uncertainty (k=2): base {fmt('translation_expanded_mm', '.3f')} mm, "
                     f"{fmt('rotation_expanded_arcsec', '.1f')} arcsec, "
                     f"TCP {fmt('tcp_expanded_mm', '.3f')} mm")
    lines.append("units and conventions: docs/exports.md, base frames assume robot base = world")
    return lines


def render(result: dict[str, Any], fmt: str, *, source: str = "result.json", sha256: str = "",
           options: ExportOptions | None = None, force: bool = False) -> dict[str, str]:
    """File name → text of the export in ``fmt``. Refuses a failed verification unless ``force``."""
    if fmt not in WRITERS:
        raise ConfigError(f"--format {fmt!r}: expected one of {', '.join(FORMATS)}")
    ok, text = verification_state(result)
    if ok is False and not force:
        raise ExportRefused(f"{source}: {text}; refusing to export a calibration that failed its "
                            "verification (--force exports it anyway)")
    prov = provenance_lines(result, source, sha256)
    if ok is False:
        prov.insert(0, "WARNING: exported with --force although the verification FAILED")
    return WRITERS[fmt](frames_of(result), prov, options or ExportOptions())


def load_result(path: str | Path) -> tuple[dict[str, Any], str, Path]:
    """A run folder or its result.json → (result, sha256, path)."""
    p = Path(path)
    if p.is_dir():
        p = p / "result.json"
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read the result: {exc.strerror or exc}") from exc
    try:
        res = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{p}: not JSON ({exc})") from exc
    for key in ("tracker_from_base", "tcp_mm"):
        if key not in res:
            raise InputFileError(f"{p}: no {key!r}: expected a robcal result.json")
    try:
        Pose.from_matrix(np.asarray(res["tracker_from_base"], dtype=float))
        if np.asarray(res["tcp_mm"], dtype=float).shape != (3,):
            raise ValueError("tcp_mm")
    except (ValueError, TypeError) as exc:
        raise InputFileError(f"{p}: tracker_from_base must be a 4×4 rigid transform and tcp_mm "
                             f"3 numbers ({exc})") from exc
    return res, hashlib.sha256(raw).hexdigest(), p


def export(run_dir: str | Path, fmt: str, out_dir: str | Path | None = None, *,
           options: ExportOptions | None = None, force: bool = False) -> list[Path]:
    res, sha, p = load_result(run_dir)
    files = render(res, fmt, source=str(p), sha256=sha, options=options, force=force)
    out = Path(out_dir) if out_dir is not None else p.parent / "export"
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in files.items():
        (out / name).write_text(text, encoding="utf-8")
        written.append(out / name)
    return written
