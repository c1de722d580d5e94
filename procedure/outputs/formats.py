"""The file formats robcal reads and writes (docs/formats.md): its CSVs, and JSON.

``measurements.csv`` (a run's measured points; written by every run, read by
``robcal solve --measurements``) has one header, :data:`MEASUREMENT_COLUMNS`, for the writer
and the reader; the phases are the solver's (:data:`robcal.solver.calibrate.PHASES`). A pairs
file (``robcal solve --pairs``) has :data:`PAIR_COLUMNS`. Reading is strict: bad input raises
:class:`~robcal.errors.InputFileError` naming the file, the line and the column. JSON output goes
through :func:`json_ready` (numpy to lists, NaN/inf to null). A stored calibration (a
``result.json``) is read back by :func:`load_calibration`, validated before anything moves.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from robcal.errors import InputFileError
from robcal.geometry import Pose
from robcal.procedure.setup.steps import MeasuredPoint
from robcal.solver.calibrate import PHASES

PAIR_COLUMNS = ("robot_x", "robot_y", "robot_z", "tracker_x", "tracker_y", "tracker_z")
MEASUREMENT_COLUMNS = ("phase", "robot_x", "robot_y", "robot_z", "robot_qw", "robot_qx", "robot_qy",
                       "robot_qz", "tracker_x", "tracker_y", "tracker_z")
QUAT_TOL = 1e-5


# ---- reading -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Table:
    path: str
    columns: tuple[str, ...]
    lines: tuple[int, ...]  # file line number of each data row (1-based)
    numbers: np.ndarray  # (n, k) float, in the order of ``columns`` minus text columns
    text: tuple[tuple[str, ...], ...]  # text columns per row


_INT = re.compile(r"[-+]?\d+")


def _decimal_comma_hint(fields: list[str], n_header: int) -> str:
    """Why a row might have more fields than the header: decimal commas (``1555,4806``) or a
    thousands separator (``1,409.4``) split one number into two fields."""
    if len(fields) == 2 * n_header and all(_INT.fullmatch(f.strip()) for f in fields):
        return ("; the file looks like it uses decimal commas (e.g. "
                f"{fields[0].strip()},{fields[1].strip()} for {fields[0].strip()}.{fields[1].strip()}): "
                "robcal reads '.' as the decimal mark and ',' as the separator")
    for a, b in itertools.pairwise(fields):
        if _INT.fullmatch(a.strip()) and re.fullmatch(r"\d{3}(\.\d*)?", b.strip()):
            return (f"; {a.strip()},{b.strip()} looks like one number with a decimal comma or a "
                    "thousands separator: write numbers with '.' decimals and no separators")
    return ""


def read_table(path: str, numeric: Sequence[str], textual: Sequence[str] = (), *,
               other_format: dict[str, str] | None = None) -> Table:
    """Read a CSV with a header; '#' lines and blank lines are skipped; extra header columns are
    ignored, but every row must have as many fields as the header. ``other_format``: header
    columns that mark another robcal format → the advice to give when one is present."""
    p = Path(path)
    try:
        raw = p.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputFileError(f"{path}: cannot read: {exc}") from None
    rows: list[tuple[int, list[str]]] = []
    for lineno, line in enumerate(raw.splitlines(), start=1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        try:
            rows.append((lineno, next(csv.reader([line]))))
        except csv.Error as exc:
            raise InputFileError(f"{path}:{lineno}: not a CSV row ({exc})") from None
    if not rows:
        raise InputFileError(f"{path}: empty file (expected a header line)")
    header_line, header = rows[0]
    header = [h.strip().lower() for h in header]
    col_index: dict[str, int] = {}
    for i, h in enumerate(header):
        if h in col_index:
            raise InputFileError(f"{path}:{header_line}: column {h!r} appears twice in the header")
        col_index[h] = i
    for col, advice in (other_format or {}).items():
        if col in col_index:
            raise InputFileError(f"{path}:{header_line}: the header has {col!r}: {advice}")
    missing = [c for c in (*textual, *numeric) if c not in col_index]
    if missing:
        raise InputFileError(
            f"{path}:{header_line}: missing column(s) {', '.join(missing)}; the header must contain "
            f"{','.join((*textual, *numeric))}"
        )
    numbers = np.zeros((len(rows) - 1, len(numeric)))
    text: list[tuple[str, ...]] = []
    lines: list[int] = []
    for r, (lineno, fields) in enumerate(rows[1:]):
        if len(fields) < len(header):
            raise InputFileError(
                f"{path}:{lineno}: {len(fields)} field(s), the header has {len(header)} "
                f"(missing column {len(fields) + 1}, {header[len(fields)]!r})"
            )
        if len(fields) > len(header):
            raise InputFileError(
                f"{path}:{lineno}: {len(fields)} fields, the header has {len(header)}"
                + (_decimal_comma_hint(fields, len(header)) or
                   "; a decimal comma or a thousands separator in a number adds a field")
            )
        for k, name in enumerate(numeric):
            j = col_index[name]
            s = fields[j].strip()
            try:
                v = float(s)
            except ValueError:
                raise InputFileError(
                    f"{path}:{lineno}: column {j + 1} ({name}): {s!r} is not a number"
                ) from None
            if not math.isfinite(v):
                raise InputFileError(
                    f"{path}:{lineno}: column {j + 1} ({name}): {s!r} is not a finite number"
                )
            numbers[r, k] = v
        text.append(tuple(fields[col_index[name]].strip() for name in textual))
        lines.append(lineno)
    return Table(path, tuple(header), tuple(lines), numbers, tuple(text))


def read_pairs(path: str) -> tuple[np.ndarray, np.ndarray, tuple[int, ...]]:
    """(robot (n,3) mm in {B}, tracker (n,3) mm in {L}, file line of each row)."""
    advice = ("this is a measurements file (a run's measurements.csv); solve it with "
              "robcal solve --measurements")
    t = read_table(path, PAIR_COLUMNS, other_format={c: advice for c in ("phase", "robot_qw")})
    if t.numbers.shape[0] < 3:
        raise InputFileError(f"{path}: {t.numbers.shape[0]} point pair(s); a rigid fit needs at least 3")
    return t.numbers[:, :3], t.numbers[:, 3:6], t.lines


@dataclass(frozen=True)
class MeasurementFile:
    phases: tuple[str, ...]
    flange_mm: np.ndarray  # (n, 3) flange origin in {B}
    quat_wxyz: np.ndarray  # (n, 4) flange orientation in {B}, normalised
    tracker_mm: np.ndarray  # (n, 3)
    lines: tuple[int, ...]


def read_measurements(path: str) -> MeasurementFile:
    numeric = MEASUREMENT_COLUMNS[1:]
    try:
        t = read_table(path, numeric, textual=("phase",))
    except InputFileError as exc:
        if "missing column" in str(exc) and _has_header(path, PAIR_COLUMNS):
            raise InputFileError(f"{exc}; it looks like a point-pairs file: solve it with "
                                 "robcal solve --pairs") from None
        raise
    phase_col = t.columns.index("phase") + 1
    phases: list[str] = []
    for (ph,), line in zip(t.text, t.lines, strict=True):
        p = ph.lower()
        if p not in PHASES:
            raise InputFileError(
                f"{path}:{line}: column {phase_col} (phase): unknown phase {ph!r}; expected one of "
                f"{', '.join(PHASES)}"
            )
        phases.append(p)
    q = t.numbers[:, 3:7]
    qn = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(qn - 1.0) > QUAT_TOL)
    if bad.size:
        i = int(bad[0])
        col = t.columns.index("robot_qw") + 1
        raise InputFileError(
            f"{path}:{t.lines[i]}: columns {col}-{col + 3} (robot_qw..robot_qz): the quaternion has "
            f"norm {qn[i]:.9g}, expected a unit quaternion (|q| = 1 within {QUAT_TOL:g})"
        )
    if t.numbers.shape[0] == 0:
        raise InputFileError(f"{path}: no data rows")
    return MeasurementFile(tuple(phases), t.numbers[:, 0:3], q / qn[:, None], t.numbers[:, 7:10], t.lines)



def _has_header(path: str, columns: Sequence[str]) -> bool:
    try:
        with open(path, encoding="utf-8-sig") as fh:
            for line in fh:
                if line.strip() and not line.lstrip().startswith("#"):
                    return set(columns) <= {h.strip().lower() for h in line.split(",")}
    except (OSError, UnicodeDecodeError):
        return False
    return False


# ---- writing -------------------------------------------------------------------------------------


def write_measurements_csv(points: list[MeasuredPoint], path: str | Path) -> Path:
    """One row per measured point: the settled flange pose the controller reported (base frame,
    mm, unit quaternion w,x,y,z) and the reflector centre the tracker measured (tracker frame, mm)."""
    p = Path(path)
    with open(p, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(MEASUREMENT_COLUMNS)
        for pt in points:
            t = pt.base_from_flange.translation_mm
            q = pt.base_from_flange.quat_wxyz()
            w.writerow([pt.phase, *(f"{v:.6f}" for v in t), *(f"{v:.12f}" for v in q),
                        *(f"{v:.6f}" for v in pt.tracker_mm)])
    return p


def json_ready(o: Any) -> Any:
    """JSON-safe: numpy arrays and scalars to Python lists and numbers, NaN/inf to None, keys to
    strings."""
    if isinstance(o, dict):
        return {str(k): json_ready(v) for k, v in o.items()}
    if isinstance(o, list | tuple):
        return [json_ready(v) for v in o]
    if hasattr(o, "tolist"):
        return json_ready(o.tolist())
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def dumps_json(obj: Any) -> str:
    """``obj`` as indented JSON (via :func:`json_ready`)."""
    return json.dumps(json_ready(obj), indent=2, allow_nan=False)


def write_json(obj: Any, path: str | Path) -> Path:
    """``result.json`` and the like: :func:`dumps_json` and a final newline."""
    p = Path(path)
    p.write_text(dumps_json(obj) + "\n", encoding="utf-8")
    return p


def kuka_frame(pose: Pose) -> dict[str, float]:
    x, y, z, a, b, c = pose.to_kuka()
    return {"x_mm": x, "y_mm": y, "z_mm": z, "a_deg": a, "b_deg": b, "c_deg": c}


def load_calibration(path: str | Path) -> dict[str, Any]:
    """Read and validate a stored calibration (a robcal ``result.json``) before anything moves:
    ``tracker_from_base`` a finite 4×4 rigid transform (orthonormal rotation, det +1, last row
    0 0 0 1), ``tcp_mm`` three finite numbers. Each failure names the file and the key."""
    p = Path(path)
    try:
        raw = p.read_bytes()
        data = json.loads(raw.decode("utf-8"))
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read the calibration: {exc.strerror or exc}") from exc
    except UnicodeDecodeError:
        raise InputFileError(f"{p}: not UTF-8 text: expected a robcal result.json") from None
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{p}: line {exc.lineno}: not JSON ({exc.msg})") from None
    except RecursionError:
        raise InputFileError(f"{p}: JSON nested too deeply: expected a robcal result.json") from None
    if not isinstance(data, dict):
        raise InputFileError(f"{p}: expected a JSON object (a robcal result.json), found "
                             f"{type(data).__name__}")
    for key in ("tracker_from_base", "tcp_mm"):
        if key not in data:
            raise InputFileError(f"{p}: no {key!r}: expected a robcal result.json")
    m = _numbers(p, "tracker_from_base", data["tracker_from_base"], (4, 4))
    tcp = _numbers(p, "tcp_mm", data["tcp_mm"], (3,))
    if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputFileError(f"{p}: tracker_from_base[3] must be [0, 0, 0, 1], found {m[3].tolist()}")
    r = m[:3, :3]
    dev = float(np.abs(r.T @ r - np.eye(3)).max())
    if dev > RIGID_TOL or np.linalg.det(r) <= 0:
        raise InputFileError(f"{p}: tracker_from_base: the rotation part is not a rotation "
                             f"(|RᵀR − I| = {dev:.2g}, det {np.linalg.det(r):.6g}; expected "
                             f"orthonormal within {RIGID_TOL:g}, det +1)")
    data["tracker_from_base"], data["tcp_mm"] = m.tolist(), tcp.tolist()
    data["_sha256"] = hashlib.sha256(raw).hexdigest()
    data["_path"] = str(p)
    return data


#: How far from orthonormal a stored rotation may be (the JSON keeps 17 significant digits).
RIGID_TOL = 1e-6


def _numbers(p: Path, key: str, value: Any, shape: tuple[int, ...]) -> np.ndarray:
    """``value`` as a finite float array of ``shape``, or an error naming ``key[i][j]``."""
    want = "×".join(map(str, shape))

    def walk(v: Any, depth: int, where: str) -> None:
        if depth == len(shape):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise InputFileError(f"{p}: {where}: expected a finite number, found {v!r:.40}")
            return
        if not isinstance(v, list) or len(v) != shape[depth]:
            raise InputFileError(f"{p}: {where}: expected {want} numbers, found {v!r:.60}")
        for i, item in enumerate(v):
            walk(item, depth + 1, f"{where}[{i}]")

    walk(value, 0, key)
    return np.asarray(value, dtype=float)
