"""The calibration and check history: one database, many cells (``robcal history``).

Every calibration (``result.json``) and every check (``check.json``) becomes one row of
``records`` with its provenance (configuration hash, device identities, robcal version, the
calibration it was checked against) and its figures (verification RMSE and maximum, mean
error, base and TCP change, ISO 9283 AP/RP). A row's ``uid`` is the SHA-256 of the file it came
from, so recording the same file twice (a retry, a re-import) stores it once.

The rows are kept by :mod:`robcal.procedure.history.store` (SQLite or PostgreSQL; its names are
imported here, so callers use this module for both). This module makes the rows: from a run's
``result.json``, a ``check.json``, the CSV drift log of earlier checks, and a run that stopped
(:class:`StopRecorder`, a subscriber to the runner's records); and the EWMA control chart over
them.
"""

from __future__ import annotations

import csv
import hashlib
import itertools
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from robcal import __version__
from robcal.errors import ConfigError, InputFileError, RobcalError
from robcal.procedure.history.store import (
    DEFAULT_NAME,
    ENV_URL,
    SCHEMA_VERSION,
    History,
    HistoryError,
    check_url,
    default_url,
    describe_url,
    parse_url,
)
from robcal.procedure.setup.records import FaultRecord, RunRecord, StopRecord


# ---- records from robcal's files -----------------------------------------------------------------
def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _mean_xyz(errors: Any) -> list[float | None]:
    if not errors:
        return [None, None, None]
    n = len(errors)
    return [sum(float(e[k]) for e in errors) / n for k in range(3)]


def record_from_result(path: str | Path, *, cell: str | None = None) -> dict[str, Any]:
    """The history record of a calibration's ``result.json``."""
    p = Path(path)
    res = _load_json(p)
    v = res.get("verification") or {}
    prov = res.get("provenance") or {}
    dx, dy, dz = _mean_xyz(v.get("errors_xyz_mm"))
    keep = ("tracker_from_base", "tcp_mm", "covariance", "uncertainty", "cell_from_base",
            "tracker_from_base_kuka", "dry_run")
    summary = {k: res[k] for k in keep if k in res}
    summary["verification"] = {k: val for k, val in v.items() if k != "errors_xyz_mm"}
    cf = res.get("cell_frame")
    if isinstance(cf, dict):
        keys = ("located", "cell_from_base", "cell_from_base_covariance", "warnings")
        summary["cell_frame"] = {k: cf.get(k) for k in keys}
    return {
        "uid": "calibration:" + _sha256(p), "kind": "calibration", "source": "run",
        "cell": cell or (res.get("cell") if isinstance(res.get("cell"), str) else None) or res.get("name")
        or p.parent.name,
        "utc": res.get("created_utc") or _utc_now(), "robcal_version": res.get("robcal_version"),
        "config_path": prov.get("config_path"), "config_sha256": prov.get("config_sha256"),
        "calibration_sha256": _sha256(p), "run_dir": str(p.parent.resolve()),
        "devices": prov.get("devices") or res.get("devices"), "simulated": "dry_run" in res,
        "passed": v.get("passed") if v.get("n_points") else None,
        "verdict": ("verification " + ("passed" if v.get("passed") else "failed")) if v.get("n_points")
        else "not verified",
        "n_points": v.get("n_points"), "rmse_mm": v.get("rmse_mm"), "max_error_mm": v.get("max_error_mm"),
        "mean_dx_mm": dx, "mean_dy_mm": dy, "mean_dz_mm": dz, "tolerance_mm": v.get("tolerance_mm"),
        "data": summary, "exit_code": 0,
    }


def record_from_check(path: str | Path, *, cell: str | None = None) -> dict[str, Any]:
    """The history record of a check's ``check.json``."""
    p = Path(path)
    res = _load_json(p)
    c = res.get("check") or {}
    if not c:
        raise InputFileError(f"{p}: no 'check': expected a robcal check.json")
    mean = c.get("mean_error_xyz_mm") or [None, None, None]
    drift = res.get("drift") or {}
    iso = res.get("iso9283") or {}
    data = {k: res[k] for k in ("drift", "iso9283", "tracker_location") if k in res}
    data["check"] = {k: v for k, v in c.items() if k not in ("errors_xyz_mm", "labels")}
    return {
        "uid": "check:" + _sha256(p), "kind": "check", "source": "check",
        "cell": cell or res.get("cell") or res.get("name") or Path(res.get("config", "check")).stem,
        "utc": res.get("utc") or _utc_now(), "robcal_version": res.get("robcal_version"),
        "config_path": res.get("config"), "config_sha256": res.get("config_sha256"),
        "calibration_sha256": c.get("calibration_sha256"), "run_dir": str(p.parent.resolve()),
        "devices": res.get("devices"), "simulated": bool(res.get("simulated")),
        "passed": c.get("passed"), "verdict": res.get("verdict") or c.get("verdict"),
        "n_points": c.get("n_points"), "rmse_mm": c.get("rmse_mm"), "max_error_mm": c.get("max_error_mm"),
        "mean_dx_mm": mean[0], "mean_dy_mm": mean[1], "mean_dz_mm": mean[2],
        "tolerance_mm": c.get("tolerance_mm"),
        "moved": drift.get("verdict_short"), "base_shift_mm": drift.get("translation_mm"),
        "base_rot_arcsec": drift.get("rotation_arcsec"), "tcp_shift_mm": drift.get("tcp_change_mm"),
        "ap_mm": iso.get("ap_mm"), "rp_mm": iso.get("rp_mm"), "exit_code": res.get("exit_code"),
        "data": data,
    }


def record_from_file(path: str | Path, *, cell: str | None = None) -> dict[str, Any]:
    """A run folder (its check.json or result.json) or either file."""
    p = Path(path)
    if p.is_dir():
        for name, fn in (("check.json", record_from_check), ("result.json", record_from_result)):
            if (p / name).exists():
                return fn(p / name, cell=cell)
        raise InputFileError(f"{p}: neither check.json nor result.json in this folder")
    if p.name == "check.json" or "check" in _load_json(p):
        return record_from_check(p, cell=cell)
    return record_from_result(p, cell=cell)


def _load_json(p: Path) -> dict[str, Any]:
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    except json.JSONDecodeError as exc:
        raise InputFileError(f"{p}: line {exc.lineno}: not JSON ({exc.msg})") from exc
    if not isinstance(data, dict):
        raise InputFileError(f"{p}: expected a JSON object")
    return data


def _utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


# ---- the CSV drift log of earlier checks ---------------------------------------------------------
CSV_HEADER = ("utc", "config", "calibration_sha256", "n_points", "rmse_mm", "max_error_mm",
              "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm", "passed")


def records_from_csv(path: str | Path, *, cell: str | None = None) -> list[dict[str, Any]]:
    """The rows of a ``robcal check --history FILE.csv`` drift log as records (uid: the file
    line's hash, so importing the same log twice adds nothing)."""
    p = Path(path)
    try:
        fh = open(p, newline="", encoding="utf-8")
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read: {exc.strerror or exc}") from exc
    out = []
    try:
        with fh:
            out = _csv_rows(p, fh, cell)
    except UnicodeDecodeError as exc:
        raise InputFileError(f"{p}: not UTF-8 text (byte {exc.start}): expected a robcal check "
                             "--history drift log") from None
    return out


_CSV_NUMBERS = ("rmse_mm", "max_error_mm", "mean_dx_mm", "mean_dy_mm", "mean_dz_mm", "tolerance_mm")
_CSV_NONNEGATIVE = ("rmse_mm", "max_error_mm", "tolerance_mm")


def _csv_rows(p: Path, fh: Any, cell: str | None) -> list[dict[str, Any]]:
    out = []
    reader = csv.reader(fh)
    head = next(reader, None)
    if head is None or tuple(h.strip() for h in head) != CSV_HEADER:
        raise InputFileError(f"{p}: line 1: expected the header {','.join(CSV_HEADER)}")
    for line_no, row in enumerate(reader, start=2):
        if not row:
            continue
        if len(row) != len(CSV_HEADER):
            raise InputFileError(f"{p}: line {line_no}: expected {len(CSV_HEADER)} fields, "
                                 f"got {len(row)}")
        d = dict(zip(CSV_HEADER, row, strict=True))
        nums = {}
        for k in _CSV_NUMBERS:
            try:
                nums[k] = float(d[k])
            except ValueError:
                raise InputFileError(f"{p}: line {line_no}: not a number (column {k}: "
                                     f"{d[k]!r:.40})") from None
            if not math.isfinite(nums[k]) or (k in _CSV_NONNEGATIVE and nums[k] < 0):
                raise InputFileError(f"{p}: line {line_no}: column {k}: expected a finite"
                                     f"{' non-negative' if k in _CSV_NONNEGATIVE else ''} number, "
                                     f"got {d[k]!r:.40}")
        try:
            n_points = int(d["n_points"])
        except ValueError:
            raise InputFileError(f"{p}: line {line_no}: column n_points: expected a whole number, "
                                 f"got {d['n_points']!r:.40}") from None
        if n_points < 0:
            raise InputFileError(f"{p}: line {line_no}: column n_points: expected a count (0 or "
                                 f"more), got {n_points}")
        if d["passed"] not in ("yes", "no"):
            raise InputFileError(f"{p}: line {line_no}: column passed: expected yes or no, "
                                 f"got {d['passed']!r}")
        utc = d["utc"].strip()
        try:
            time.strptime(utc, "%Y-%m-%dT%H:%M:%SZ")
        except ValueError as exc:
            raise InputFileError(f"{p}: line {line_no}: column utc: expected "
                                 f"YYYY-MM-DDTHH:MM:SSZ, got {utc!r}") from exc
        passed = d["passed"] == "yes"
        out.append({
            "uid": "csv:" + hashlib.sha256(",".join(row).encode()).hexdigest(), "kind": "check",
            "source": f"csv-import {p.name}", "cell": cell or Path(d["config"]).stem, "utc": utc,
            "config_path": d["config"], "calibration_sha256": d["calibration_sha256"],
            "n_points": n_points, "passed": passed, **nums,
            "verdict": "holds" if passed else "recalibrate", "exit_code": 0 if passed else 4,
        })
    return out


def record_quietly(url: str, path: str | Path, *, cell: str | None = None) -> tuple[bool, str]:
    """Record a finished run or check; a database problem is reported, never fatal (the run's
    files are already written). Returns (stored, message)."""
    try:
        rec = record_from_file(path, cell=cell)
        with History(url) as db:
            new = db.add(rec)
        return True, (f"history: {'recorded in' if new else 'already in'} {describe_url(url)}")
    except RobcalError as exc:
        return False, f"history: not recorded: {exc}"


def normalise_since(s: str) -> str:
    """``--since`` DATE (YYYY-MM-DD) or DATE-TIME (…THH:MM[:SS][Z]) → the stored UTC form."""
    t = s.strip()
    full = "%Y-%m-%dT%H:%M:%SZ"
    for fmt, out in (("%Y-%m-%d", "%Y-%m-%dT00:00:00Z"), ("%Y-%m-%dT%H:%M", "%Y-%m-%dT%H:%M:00Z"),
                     ("%Y-%m-%dT%H:%M:%S", full), (full, full)):
        try:
            return time.strftime(out, time.strptime(t, fmt))
        except ValueError:
            continue
    raise ConfigError(f"--since {s!r}: expected YYYY-MM-DD or YYYY-MM-DDTHH:MM[:SS] (UTC)")


# ---- control chart ----------------------------------------------------------------------------
EWMA_LAMBDA = 0.2
EWMA_L = 3.0
EWMA_BASELINE = 10


@dataclass(frozen=True)
class Ewma:
    """An EWMA control chart of a series (Montgomery, *Introduction to Statistical Quality
    Control*, ch. 9): ``z_i = λ x_i + (1 − λ) z_{i−1}``, ``z_0 = μ0``, limits
    ``μ0 ± L σ √(λ/(2−λ) · (1 − (1−λ)^{2i}))``. μ0 and σ (mean moving range / 1.128) come from the
    first ``baseline`` values (the period after the calibration, taken as in control). σ = 0
    (identical baseline values, e.g. a cell whose checks repeat to the printed digit) gives no
    control limits (NaN) and nothing out of control, and ``note`` says so: a zero-width band
    would mark every later rounding difference."""

    z: list[float]
    lower: list[float]
    upper: list[float]
    center: float
    sigma: float
    out_of_control: list[bool]
    #: why there are no limits (a zero spread), else ""
    note: str = ""


def ewma(x: Sequence[float], *, lam: float = EWMA_LAMBDA, L: float = EWMA_L,
         baseline: int = EWMA_BASELINE) -> Ewma:
    vals = [float(v) for v in x]
    if not vals:
        return Ewma([], [], [], float("nan"), float("nan"), [])
    base = vals[:max(2, min(baseline, len(vals)))]
    mu = sum(base) / len(base)
    mr = [abs(b - a) for a, b in itertools.pairwise(base)]
    sigma = (sum(mr) / len(mr)) / 1.128 if mr else 0.0
    if not sigma > 0.0:  # identical baseline values (or one): no spread, so no control limits
        z, prev = [], mu
        for v in vals:
            prev = lam * v + (1 - lam) * prev
            z.append(prev)
        nan = float("nan")
        why = ("no control limits: the baseline checks have no spread (σ = 0)" if mr else
               "no control limits: one check gives no spread")
        return Ewma(z, [nan] * len(vals), [nan] * len(vals), mu, 0.0, [False] * len(vals), why)
    z, lo, hi, out = [], [], [], []
    prev = mu
    for i, v in enumerate(vals, start=1):
        prev = lam * v + (1 - lam) * prev
        w = L * sigma * (lam / (2 - lam) * (1 - (1 - lam) ** (2 * i))) ** 0.5
        z.append(prev)
        lo.append(mu - w)
        hi.append(mu + w)
        out.append(not (mu - w <= prev <= mu + w))
    return Ewma(z, lo, hi, mu, sigma, out)


# ---- a run that stopped: a subscriber to the runner's records ------------------------------------
class StopRecorder:
    """Records a run or check that a device fault (or the operator) stopped, so an unattended
    check that never finished still shows in the history (exit code 3 for a device fault, 130 /
    143 when SIGINT / SIGTERM interrupted it).

    A subscriber to the runner's records (``execute(..., subscribers=[StopRecorder(...)])``): it
    counts the faults (beam breaks, retries) and, on a ``stop`` record that is not ``completed``,
    writes one record with the journal's provenance. A finished run is recorded from its output
    file instead (:func:`record_quietly`), which also carries the figures."""

    def __init__(self, url: str, *, kind: str, cell: str, out_dir: str | Path) -> None:
        self.url, self.kind, self.cell, self.out_dir = url, kind, cell, Path(out_dir)
        self.faults: list[dict[str, Any]] = []
        self.message: str | None = None
        self.stored = False

    def __call__(self, record: RunRecord) -> None:
        if isinstance(record, FaultRecord):
            self.faults.append({"seq": record.seq, "during": record.during, "error": record.error,
                                "message": record.message})
        elif isinstance(record, StopRecord) and record.reason in ("stopped", "interrupted", "aborted"):
            self.stored, self.message = self.store(record.to_json())

    def store(self, stop: dict[str, Any]) -> tuple[bool, str]:
        start: dict[str, Any] = {}
        jpath = self.out_dir / "journal.jsonl"
        try:
            from robcal.procedure.setup.journal import read_journal

            start = dict(read_journal(jpath).start or {})
        except (RobcalError, OSError):
            pass
        reason = stop.get("reason")
        interrupted = reason in ("interrupted", "aborted")
        sig = str(stop.get("signal") or "SIGINT")
        exit_code = int(stop.get("exit_code") or 130) if interrupted else 3
        utc = _utc_now()
        msg = str(stop.get("message") or reason)
        if reason == "interrupted":
            verdict = f"interrupted ({sig}): the robot was stopped; resumable"
        elif reason == "aborted":
            verdict = f"aborted ({sig} twice): stopped at once; resumable"
        else:
            verdict = f"device fault: {msg}"
        rec = {
            "uid": "stop:" + hashlib.sha256(f"{self.out_dir.resolve()}|{utc}|{msg}".encode()).hexdigest(),
            "kind": self.kind, "cell": self.cell, "utc": utc, "source": "stopped",
            "robcal_version": __version__, "config_path": start.get("config_path"),
            "config_sha256": start.get("config_sha256"), "run_dir": str(self.out_dir.resolve()),
            "devices": start.get("devices"), "passed": None, "exit_code": exit_code,
            "verdict": verdict[:500],
            "data": {"stop": {k: stop.get(k) for k in ("reason", "signal", "message")},
                     "faults": self.faults[-50:],
                     "resumable": True},
        }
        try:
            with History(self.url) as db:
                db.add(rec)
        except RobcalError as exc:
            return False, f"history: the stop was not recorded: {exc}"
        return True, f"history: the stop was recorded in {describe_url(self.url)}"


__all__ = ["CSV_HEADER", "DEFAULT_NAME", "ENV_URL", "EWMA_BASELINE", "EWMA_L", "EWMA_LAMBDA",
           "SCHEMA_VERSION", "Ewma", "History", "HistoryError", "StopRecorder", "check_url", "default_url",
           "describe_url", "ewma", "normalise_since", "parse_url", "record_from_check", "record_from_file",
           "record_from_result", "record_quietly", "records_from_csv"]
