"""Target files ``robcal compensate`` reads and writes: the same format out as in.

Three formats, each a list of flange poses in the robot base frame (``base_from_flange``):

- **CSV** (``.csv``): a header line, then one target per line. The header is exactly
  ``name,x_mm,y_mm,z_mm,a_deg,b_deg,c_deg`` (KUKA A, B, C in degrees, R = Rz(A)·Ry(B)·Rx(C)) or
  ``name,x_mm,y_mm,z_mm,rx_rad,ry_rad,rz_rad`` (a rotation vector in radians). Lines starting
  with ``#`` and blank lines are comments, kept as they are.
- **KUKA** ``.dat``: ``DECL E6POS NAME={X 1.0,Y 2.0,Z 3.0,A 0.0,B 90.0,C 0.0,S 2,T 35,E1 0.0,...}``
  and likewise ``POS`` and ``FRAME`` (mm, degrees). Every other line (``DEFDAT``, ``E6AXIS``,
  ``FDAT``, comments) is kept as it is; in a rewritten declaration only X, Y, Z, A, B, C change
  (S, T, the external axes, the name and a trailing comment stay).
- **URScript** (``.script``, ``.urscript``): every ``p[x, y, z, rx, ry, rz]`` literal (metres, a
  rotation vector in radians) outside a ``#`` comment is a target, named by the variable it is
  assigned to (``wp1 = p[...]``) or ``line<N>`` (``line<N>.<k>`` for the k-th on a line).

Parsers are strict: a bad line is an :class:`~robcal.errors.InputFileError` naming the file, the
line, the field and what was expected; memory is the file's lines (O(n)).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from robcal.errors import InputFileError
from robcal.geometry import Pose
from robcal.geometry.conventions import matrix_to_rotvec, rotvec_to_matrix

CSV_KUKA = ("name", "x_mm", "y_mm", "z_mm", "a_deg", "b_deg", "c_deg")
CSV_ROTVEC = ("name", "x_mm", "y_mm", "z_mm", "rx_rad", "ry_rad", "rz_rad")
FORMATS = ("csv", "kuka_dat", "urscript")
_NUMBER = re.compile(r"[+-]?(?:\d+\.?\d*|\.\d+)(?:[eE][+-]?\d+)?")
_DECL = re.compile(r"^(?P<head>\s*DECL\s+(?P<type>E6POS|POS|FRAME)\s+(?P<name>[A-Za-z_$][\w$]*)\s*=\s*)"
                   r"\{(?P<body>[^{}]*)\}(?P<tail>\s*(?:;.*)?)$", re.IGNORECASE)
_DECL_START = re.compile(r"^\s*DECL\s+(E6POS|POS|FRAME)\b", re.IGNORECASE)
_KUKA_KEYS = {"FRAME": ("X", "Y", "Z", "A", "B", "C"),
              "POS": ("X", "Y", "Z", "A", "B", "C", "S", "T"),
              "E6POS": ("X", "Y", "Z", "A", "B", "C", "S", "T", "E1", "E2", "E3", "E4", "E5", "E6")}
_UR_P = re.compile(r"\bp\[(?P<body>[^\]]*)\]")
_UR_NAME = re.compile(r"(?:^|[\s,;(])(?:global\s+|local\s+)?(?P<name>[A-Za-z_]\w*)\s*=\s*$")


@dataclass(frozen=True)
class FileTarget:
    """One target: its name, 1-based line, the pose (``base_from_flange``, mm) and where its
    numbers sit in the line (for the rewrite)."""

    name: str
    line: int
    pose: Pose
    span: tuple[int, int]  # the characters of the line to replace
    kind: str = ""  # KUKA: E6POS/POS/FRAME
    turn: int | None = None  # KUKA T (bit i set: axis i + 1 below 0°), when given


@dataclass
class TargetFile:
    path: Path
    fmt: str  # one of FORMATS
    lines: list[str]
    targets: list[FileTarget] = field(default_factory=list)
    rotation: str = "kuka_abc_deg"  # CSV: "kuka_abc_deg" or "rotvec_rad"
    passed_through: list[str] = field(default_factory=list)  # e.g. E6AXIS declarations (joints)


def format_of(path: str | Path) -> str:
    suffix = Path(path).suffix.lower()
    if suffix == ".csv":
        return "csv"
    if suffix == ".dat":
        return "kuka_dat"
    if suffix in (".script", ".urscript"):
        return "urscript"
    raise InputFileError(f"{path}: unknown target file type {suffix!r}: expected .csv (poses in the base "
                         "frame), .dat (KUKA E6POS/POS/FRAME) or .script/.urscript (URScript p[...])")


def _number(text: str, where: str, what: str) -> float:
    t = text.strip()
    if not _NUMBER.fullmatch(t):
        raise InputFileError(f"{where}: {what}: expected a number, found {t!r:.40}")
    v = float(t)
    if not math.isfinite(v):
        raise InputFileError(f"{where}: {what}: expected a finite number, found {t!r:.40}")
    return v


def _read_lines(path: Path) -> list[str]:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputFileError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise InputFileError(f"{path}: not UTF-8 text (byte {exc.start})") from exc
    if "\x00" in text:
        raise InputFileError(f"{path}: a NUL byte: not a text file")
    return text.splitlines()


def read_targets(path: str | Path) -> TargetFile:
    """Parse a target file (its format from the suffix, see the module doc)."""
    p = Path(path)
    fmt = format_of(p)
    tf = TargetFile(p, fmt, _read_lines(p))
    {"csv": _parse_csv, "kuka_dat": _parse_dat, "urscript": _parse_ur}[fmt](tf)
    if not tf.targets:
        raise InputFileError(f"{p}: no targets found (expected {_expected(tf)})")
    seen: dict[str, int] = {}
    for t in tf.targets:
        if t.name.lower() in seen and fmt != "urscript":
            raise InputFileError(f"{p}:{t.line}: target name {t.name!r} already used on line "
                                 f"{seen[t.name.lower()]}")
        seen.setdefault(t.name.lower(), t.line)
    return tf


def _expected(tf: TargetFile) -> str:
    return {"csv": "a header " + ",".join(CSV_KUKA) + " or " + ",".join(CSV_ROTVEC) + " and rows",
            "kuka_dat": "DECL E6POS/POS/FRAME NAME={X ..,Y ..,Z ..,A ..,B ..,C ..} lines",
            "urscript": "p[x, y, z, rx, ry, rz] literals"}[tf.fmt]


def _parse_csv(tf: TargetFile) -> None:
    header: tuple[str, ...] | None = None
    for i, raw in enumerate(tf.lines, start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        where = f"{tf.path}:{i}"
        fields = [f.strip() for f in line.split(",")]
        if header is None:
            cols = tuple(f.lower() for f in fields)
            if cols not in (CSV_KUKA, CSV_ROTVEC):
                raise InputFileError(f"{where}: header {line!r:.80}: expected exactly "
                                     f"{','.join(CSV_KUKA)} (KUKA A, B, C in degrees) or "
                                     f"{','.join(CSV_ROTVEC)} (rotation vector, rad)")
            header = cols
            tf.rotation = "kuka_abc_deg" if cols == CSV_KUKA else "rotvec_rad"
            continue
        if len(fields) != 7:
            raise InputFileError(f"{where}: {len(fields)} fields, expected 7 ({','.join(header)})")
        if not fields[0]:
            raise InputFileError(f"{where}: column 'name': empty")
        v = [_number(f, where, f"column {header[k + 1]!r}") for k, f in enumerate(fields[1:])]
        tf.targets.append(FileTarget(fields[0], i, _pose(v, tf.rotation), (0, len(raw))))
    if header is None:
        raise InputFileError(f"{tf.path}: no header line (expected {','.join(CSV_KUKA)} or "
                             f"{','.join(CSV_ROTVEC)})")


def _pose(v: list[float], rotation: str) -> Pose:
    if rotation == "kuka_abc_deg":
        return Pose.from_kuka(*v)
    if rotation == "ur_m_rotvec":
        return Pose(rotvec_to_matrix(v[3:]), np.array(v[:3]) * 1000.0)
    return Pose(rotvec_to_matrix(v[3:]), np.array(v[:3]))


def _parse_dat(tf: TargetFile) -> None:
    for i, raw in enumerate(tf.lines, start=1):
        if not _DECL_START.match(raw):
            if re.match(r"^\s*DECL\s+E6AXIS\b", raw, re.IGNORECASE):
                tf.passed_through.append(f"line {i}: {raw.strip()[:60]} (joint target: not compensated)")
            continue
        where = f"{tf.path}:{i}"
        m = _DECL.match(raw)
        if m is None:
            raise InputFileError(f"{where}: expected DECL {{E6POS|POS|FRAME}} "
                                 "NAME={X x,Y y,Z z,A a,B b,C c,...} on one line, found "
                                 f"{raw.strip()!r:.80}")
        kind = m["type"].upper()
        allowed = _KUKA_KEYS[kind]
        values: dict[str, float] = {}
        for part in m["body"].split(","):
            kv = part.strip().split(None, 1)
            if len(kv) != 2:
                raise InputFileError(f"{where}: {m['name']}: field {part.strip()!r:.30}: expected "
                                     "'KEY value'")
            key = kv[0].upper()
            if key not in allowed:
                raise InputFileError(f"{where}: {m['name']}: field {kv[0]!r:.20}: not a {kind} component "
                                     f"(expected {', '.join(allowed)})")
            if key in values:
                raise InputFileError(f"{where}: {m['name']}: field {key} given twice")
            values[key] = _number(kv[1], where, f"{m['name']}.{key}")
            if key in ("S", "T") and not float(values[key]).is_integer():
                raise InputFileError(f"{where}: {m['name']}.{key}: expected an integer, found {kv[1]!r:.20}")
        missing = [k for k in "XYZABC" if k not in values]
        if missing:
            raise InputFileError(f"{where}: {m['name']}: missing {', '.join(missing)} (a target needs "
                                 "X, Y, Z, A, B, C)")
        pose = Pose.from_kuka(*(values[k] for k in "XYZABC"))
        turn = int(values["T"]) if "T" in values else None
        tf.targets.append(FileTarget(m["name"], i, pose, (m.start("body"), m.end("body")), kind, turn))


def _parse_ur(tf: TargetFile) -> None:
    for i, raw in enumerate(tf.lines, start=1):
        code = raw.split("#", 1)[0]
        found = list(_UR_P.finditer(code))
        if "p[" in code and not found:
            raise InputFileError(f"{tf.path}:{i}: a p[ without its closing ] (expected "
                                 "p[x, y, z, rx, ry, rz] on one line)")
        for k, m in enumerate(found):
            where = f"{tf.path}:{i}"
            parts = m["body"].split(",")
            if len(parts) != 6:
                raise InputFileError(f"{where}: p[...] with {len(parts)} values, expected 6 "
                                     "(x, y, z in m, rx, ry, rz rotation vector in rad)")
            v = [_number(f, where, f"p[...] value {j + 1} ({'x y z rx ry rz'.split()[j]})")
                 for j, f in enumerate(parts)]
            nm = _UR_NAME.search(code[:m.start()])
            name = nm["name"] if nm else (f"line{i}" if len(found) == 1 else f"line{i}.{k + 1}")
            tf.targets.append(FileTarget(name, i, _pose(v, "ur_m_rotvec"), (m.start(), m.end())))


def _fmt(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    return "0." + "0" * decimals if s.lstrip("-") == "0." + "0" * decimals else s


def _kuka_values(pose: Pose) -> dict[str, str]:
    x, y, z, a, b, c = pose.to_kuka()
    return {"X": _fmt(x, 4), "Y": _fmt(y, 4), "Z": _fmt(z, 4), "A": _fmt(a, 5), "B": _fmt(b, 5),
            "C": _fmt(c, 5)}


def render(tf: TargetFile, commands: list[Pose], header: list[str]) -> str:
    """The file with every target replaced by its command (``commands`` in target order) and
    ``header`` (provenance) as comment lines: CSV/URScript ``#`` at the top; KUKA ``;`` after
    the ``DEFDAT`` line (or at the top when there is none)."""
    if len(commands) != len(tf.targets):
        raise ValueError("one command per target")
    out = list(tf.lines)
    by_line: dict[int, list[tuple[FileTarget, Pose]]] = {}
    for t, c in zip(tf.targets, commands, strict=True):
        by_line.setdefault(t.line, []).append((t, c))
    for line, items in by_line.items():
        text = out[line - 1]
        for t, c in sorted(items, key=lambda tc: -tc[0].span[0]):  # right to left: spans stay valid
            a, b = t.span
            text = text[:a] + _replacement(tf, t, c, text[a:b]) + text[b:]
        out[line - 1] = text
    mark = "#" if tf.fmt != "kuka_dat" else ";"
    head = [f"{mark} {h}" if h else mark for h in header]
    at = 0
    if tf.fmt == "kuka_dat":
        at = next((i + 1 for i, s in enumerate(out) if re.match(r"^\s*DEFDAT\b", s, re.IGNORECASE)), 0)
    out[at:at] = head
    return "\n".join(out) + "\n"


def _replacement(tf: TargetFile, t: FileTarget, cmd: Pose, old: str) -> str:
    if tf.fmt == "csv":
        p = cmd.translation_mm
        if tf.rotation == "kuka_abc_deg":
            v = _kuka_values(cmd)
            rest = [v[k] for k in "XYZABC"]
        else:
            rest = [_fmt(p[0], 4), _fmt(p[1], 4), _fmt(p[2], 4),
                    *(_fmt(float(r), 9) for r in matrix_to_rotvec(cmd.rotation))]
        return ",".join([t.name, *rest])
    if tf.fmt == "kuka_dat":
        v = _kuka_values(cmd)
        parts = []
        for part in old.split(","):
            kv = part.strip().split(None, 1)
            key = kv[0].upper()
            if key in v:
                lead = part[:len(part) - len(part.lstrip())]
                parts.append(f"{lead}{kv[0]} {v[key]}")
            else:
                parts.append(part)
        return ",".join(parts)
    p = cmd.translation_mm / 1000.0
    r = matrix_to_rotvec(cmd.rotation)
    return "p[" + ", ".join([*(_fmt(float(x), 7) for x in p), *(_fmt(float(x), 7) for x in r)]) + "]"


__all__ = ["CSV_KUKA", "CSV_ROTVEC", "FORMATS", "FileTarget", "TargetFile", "format_of", "read_targets",
           "render"]
