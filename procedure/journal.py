"""The run's journal: an append-only JSON-lines file, fsynced record by record.

Record types (field ``type``):

- ``start`` / ``resume``: robcal version, config path and SHA-256, device identities, time.
- ``step``: a step's intent, written *before* it is executed (``seq`` numbers steps from 0).
- ``done``: the step's response (a measurement's full raw record), written before the next step.
- ``checkpoint``: everything up to ``seq`` is complete; a resume restarts after it.
- ``fault``: an error met at a step (beam break, robot fault), with what was done about it.
- ``note``: free text. ``stop``: why the run ended (completed, interrupted, fault).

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
        lines = p.read_text(encoding="utf-8").split("\n")
    except OSError as exc:
        raise InputFileError(f"{p}: cannot read journal: {exc.strerror or exc}") from exc
    records: list[dict[str, Any]] = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError as exc:
            if i == len(lines) - 1:  # truncated final line: the crash happened while writing it
                break
            raise InputFileError(f"{p}: line {i + 1}: not a JSON record ({exc.msg})") from exc
        if not isinstance(rec, dict) or "type" not in rec:
            raise InputFileError(f"{p}: line {i + 1}: expected an object with a 'type' field")
        records.append(rec)
    if not records or records[0]["type"] != "start":
        raise InputFileError(f"{p}: line 1: a journal must begin with a 'start' record")
    st = JournalState(start=records[0], records=records)
    for rec in records:
        t = rec["type"]
        if t == "step":
            st.steps[int(rec["seq"])] = rec["step"]
        elif t == "done":
            st.responses[int(rec["seq"])] = rec.get("response")
        elif t == "checkpoint":
            st.last_checkpoint = max(st.last_checkpoint, int(rec["seq"]))
        elif t == "fault":
            st.faults.append(rec)
        elif t == "stop":
            st.stops.append(rec)
    return st
