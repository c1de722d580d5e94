"""A calibration in the form a robot controller or ROS takes (``robcal export``).

What is exported, from a run's ``result.json``:

- the **base frame**: the tracker frame (or, with monuments, the cell frame) expressed in the
  robot base, ``base_from_tracker``: loaded as a KUKA ``BASE_DATA``, a UR feature, an ABB
  ``wobjdata`` user frame, a FANUC ``UFRAME``, or a ROS ``base_link → tracker`` transform, it
  lets the robot move in tracker (cell) coordinates;
- the **tool**: the reflector centre in the flange frame, ``flange_from_reflector`` (the optical
  TCP; orientation that of the flange).

The files themselves, one writer per controller with its units and angle conventions, are
:mod:`robcal.procedure.outputs.controller_files`; this module reads the result, chooses and
checks the frames and numbers, and writes the files all or none.

Every file starts with a provenance comment: robcal version, the result file and its SHA-256,
the run name and time, the configuration hash, the devices, the verification verdict and the
expanded uncertainty. A result whose verification failed is refused unless ``force=True``.
"""

from __future__ import annotations

import math
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from robcal import __version__
from robcal.errors import ConfigError, InputFileError
from robcal.geometry import Pose
from robcal.procedure.outputs.controller_files import (
    FORMATS,
    WRITERS,
    ExportOptions,
    Frame,
    abb_pose_literal,
    fanuc_xyzwpr,
    kuka_frame_literal,
    ur_pose_literal,
    urdf_rpy,
)


class ExportRefused(ConfigError):
    """The result is not fit to be loaded into a controller (failed verification)."""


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


__all__ = ["FORMATS", "NUMBER_RANGES", "ROS_BASE", "WRITERS", "ExportOptions", "ExportRefused", "Frame",
           "abb_pose_literal", "check_options", "coverage_factor", "coverage_text", "export",
           "fanuc_xyzwpr", "frames_of", "kuka_frame_literal", "load_result", "provenance_lines",
           "render", "robot_family", "ros_base_frames", "ur_pose_literal", "urdf_rpy",
           "verification_state"]
