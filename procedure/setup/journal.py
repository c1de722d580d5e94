"""The run's journal: an append-only JSON-lines file, fsynced record by record.

Record types (field ``type``):

- ``start`` / ``resume``: robcal version, config path and SHA-256, device identities, time.
- ``step``: a step's intent, written *before* it is executed (``seq`` numbers steps from 0).
- ``done``: the step's response (a measurement's full raw record), written before the next step.
- ``checkpoint``: everything up to ``seq`` is complete; a resume restarts after it.
- ``fault``: an error met at a step (beam break, robot fault), with what was done about it.
- ``note``: free text. ``stop``: why the run ended (completed, interrupted, fault).
- ``link_stats``: the robot link's statistics at the end of a session (``Robot.link_stats()``;
  only from back-ends that keep them).

The records are the runner's (:mod:`robcal.procedure.run.runner`), typed in
:mod:`robcal.procedure.setup.records` (a line is a record's ``to_json()``): the journal is its
first subscriber and fsyncs each one before the runner goes on. Reading gives the lines as dicts.

A SIGKILL can leave the last line truncated; :func:`read_journal` ignores an incomplete last
line (and only that: a malformed line elsewhere is an error naming the line).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from robcal import __version__
from robcal.errors import InputFileError


class Journal:
    """Append records to ``path``; each record is flushed and fsynced before ``append`` returns."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._repair_tail()
        self._fh = open(self.path, "a", encoding="utf-8")

    def _repair_tail(self) -> None:
        """Cut a truncated last line left by a crash, so appends start on a fresh line."""
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        if data and not data.endswith(b"\n"):
            cut = data.rfind(b"\n") + 1
            with open(self.path, "r+b") as fh:
                fh.truncate(cut)

    def append(self, record: dict[str, Any]) -> None:
        rec = {"t_host_s": time.time(), **record}
        self._fh.write(json.dumps(rec, separators=(",", ":"), allow_nan=False) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())

    def close(self) -> None:
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class JournalState:
    """What a journal says: the first start record, responses by step, the last checkpoint."""

    start: dict[str, Any]
    steps: dict[int, dict[str, Any]] = field(default_factory=dict)
    responses: dict[int, Any] = field(default_factory=dict)
    last_checkpoint: int = -1
    faults: list[dict[str, Any]] = field(default_factory=list)
    stops: list[dict[str, Any]] = field(default_factory=list)
    records: list[dict[str, Any]] = field(default_factory=list)

    @property
    def completed(self) -> bool:
        return bool(self.stops) and self.stops[-1].get("reason") == "completed"


def start_record(kind: str, config_path: str, config_sha256: str,
                 devices: dict[str, Any]) -> dict[str, Any]:
    return {"type": kind, "robcal_version": __version__, "config_path": config_path,
            "config_sha256": config_sha256, "devices": devices,
            "utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def read_journal(path: str | Path) -> JournalState:
    p = Path(path)
    try:
        lines = p.read_bytes().split(b"\n")
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read journal: {exc.strerror or exc}") from exc
    records: list[dict[str, Any]] = []
    for i, raw in enumerate(lines):
        if not raw.strip():
            continue
        try:
            rec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
            if i == len(lines) - 1:  # truncated final line: the crash happened while writing it
                break
            what = ("not UTF-8 text" if isinstance(exc, UnicodeDecodeError) else
                    "nested too deeply" if isinstance(exc, RecursionError) else exc.msg)
            raise InputFileError(f"{p}: line {i + 1}: not a JSON record ({what})") from None
        if not isinstance(rec, dict) or not isinstance(rec.get("type"), str):
            raise InputFileError(f"{p}: line {i + 1}: expected an object with a 'type' field")
        _check_record(p, i + 1, rec)
        records.append(rec)
    if not records or records[0]["type"] != "start":
        raise InputFileError(f"{p}: line 1: a journal must begin with a 'start' record")
    st = JournalState(start=records[0], records=records)
    for rec in records:
        t = rec["type"]
        if t == "step":
            st.steps[rec["seq"]] = rec["step"]
        elif t == "done":
            st.responses[rec["seq"]] = rec.get("response")
        elif t == "checkpoint":
            st.last_checkpoint = max(st.last_checkpoint, rec["seq"])
        elif t == "fault":
            st.faults.append(rec)
        elif t == "stop":
            st.stops.append(rec)
    return st


#: The fields a record type must carry, and their JSON types (a resume relies on them).
_REQUIRED: dict[str, dict[str, type | tuple[type, ...]]] = {
    "start": {"devices": dict}, "resume": {},
    "step": {"seq": int, "step": dict}, "done": {"seq": int}, "checkpoint": {"seq": int},
    "stop": {}, "fault": {}, "note": {},
}


def _check_record(p: Path, line: int, rec: dict[str, Any]) -> None:
    for key, kind in _REQUIRED.get(rec["type"], {}).items():
        v = rec.get(key)
        if key == "devices" and v is None:
            continue  # a journal from before devices were recorded
        if not isinstance(v, kind) or isinstance(v, bool):
            want = kind.__name__ if isinstance(kind, type) else "/".join(k.__name__ for k in kind)
            raise InputFileError(f"{p}: line {line}: a {rec['type']!r} record needs {key!r} "
                                 f"({'integer' if kind is int else want}), found {v!r:.40}")
    if rec["type"] in ("step", "done", "checkpoint") and rec["seq"] < 0:
        raise InputFileError(f"{p}: line {line}: 'seq' must be >= 0, found {rec['seq']}")
    if "stop" == rec["type"] and not isinstance(rec.get("reason", ""), str):
        raise InputFileError(f"{p}: line {line}: a 'stop' record's 'reason' must be text")


def journal_kind(state: JournalState) -> str:
    """Which command wrote the journal: ``"run"``, ``"dry-run"`` or ``"check"`` (from the start
    record's provenance; a check against the mocks is a ``"check"`` with ``dry_run`` set)."""
    prov = state.start.get("provenance")
    prov = prov if isinstance(prov, dict) else {}
    if prov.get("check"):
        return "check"
    return "dry-run" if prov.get("dry_run") else "run"


def resume_command(kind: str, run_dir: str | Path, *, config: str | None = None,
                   calibration: str | None = None, dry_run: bool = False) -> str:
    """The command line that continues a run of ``kind`` in ``run_dir``."""
    cfg = config or "CONFIG"
    if kind == "dry-run":
        return f"robcal dry-run {cfg} --out {run_dir} --resume"
    if kind == "check":
        return (f"robcal check {cfg} --calibration {calibration or 'RESULT_JSON'} --out {run_dir} --resume"
                + (" --dry-run" if dry_run else ""))
    return f"robcal run --resume {run_dir}"


def refuse_foreign_resume(path: str | Path, command: str, config_sha256: str, *,
                          dry_run: bool = False) -> JournalState:
    """Read the journal a resume would continue and refuse, before any device is opened, a
    completed run, a journal another command wrote (a dry-run resumed as a real run, a check as a
    calibration, ...) or one written for another configuration."""
    p = Path(path)
    if not p.exists():
        raise InputFileError(f"{p.parent}: no {p.name} to resume from")
    state = read_journal(p)
    kind = journal_kind(state)
    prov = state.start.get("provenance")
    prov = prov if isinstance(prov, dict) else {}
    hint = resume_command(kind, p.parent, config=state.start.get("config_path"),
                          calibration=prov.get("calibration"), dry_run=bool(prov.get("dry_run")))
    if state.completed:
        raise InputFileError(f"{p}: this {kind} is already complete; nothing to resume "
                             "(robcal report re-solves it)")
    if kind != command or (kind == "check" and bool(prov.get("dry_run")) != dry_run):
        was = f"robcal {kind}" + (" --dry-run" if kind == "check" and prov.get("dry_run") else "")
        now = f"robcal {command}" + (" --dry-run" if command == "check" and dry_run else "")
        raise InputFileError(f"{p}: was written by {was}, not {now}; resume it with: {hint}")
    if state.start.get("config_sha256") != config_sha256:
        raise InputFileError(f"{p}: was written for a different configuration (sha256 "
                             f"{str(state.start.get('config_sha256'))[:12]}…, now {config_sha256[:12]}…); "
                             "resume refused")
    return state
