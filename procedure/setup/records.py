"""The records a run emits, typed: what the runner hands its subscribers and the journal writes.

Each record is a frozen dataclass with a ``type`` (the journal line's ``"type"``) and
:meth:`RunRecord.to_json`, the journal line itself: ``t_host_s`` first (the host clock,
``time.time()`` in seconds, stamped by the runner when it emits the record), then ``type``, then
the fields in the order written here, optional ones only when set. The journal's format is the
one these records had as plain dicts; :func:`robcal.procedure.setup.journal.read_journal` reads
old and new journals alike (as dicts: a resume needs no classes). ``journaled = False`` records
(a step replayed from the journal on resume, the end of a run) are for the subscribers only.

Frames and units: ``seq`` numbers the plan's steps from 0; a step's and a response's poses and
points are in the frames their own classes name (:mod:`robcal.procedure.setup.steps`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, ClassVar

JSON = dict[str, Any]


def to_json_value(value: Any) -> Any:
    """A response as the journal holds it: its ``to_json()`` where it has one, else as it is
    (None, or JSON already)."""
    to_json = getattr(value, "to_json", None)
    return to_json() if callable(to_json) else value


@dataclass(frozen=True, kw_only=True)
class RunRecord:
    """The part every record shares: the host time it was emitted at (s since the epoch)."""

    t_host_s: float | None = None
    type: ClassVar[str] = ""
    journaled: ClassVar[bool] = True

    def body(self) -> JSON:
        """The record's own fields, in journal order."""
        return {}

    def to_json(self) -> JSON:
        head: JSON = {} if self.t_host_s is None else {"t_host_s": self.t_host_s}
        return {**head, "type": self.type, **self.body()}

    def stamped(self, t_host_s: float) -> RunRecord:
        return dataclasses.replace(self, t_host_s=t_host_s)


@dataclass(frozen=True)
class StepRecord(RunRecord):
    """A step's intent, written before it is executed (``step`` is a steps.* step)."""

    seq: int
    step: Any
    type: ClassVar[str] = "step"

    def body(self) -> JSON:
        return {"seq": self.seq, "step": self.step.to_json()}


@dataclass(frozen=True)
class DoneRecord(RunRecord):
    """A step's response, written before the next step: None, or a steps.SettledReading,
    steps.MeasuredPoint, steps.FixedReading (or JSON already, from a handler of another step).
    ``path``: "joint" for a move that went along a joint path (steps.Move; a line has none)."""

    seq: int
    response: Any = None
    path: str | None = None
    type: ClassVar[str] = "done"

    def body(self) -> JSON:
        out = {"seq": self.seq, "response": to_json_value(self.response)}
        if self.path is not None:
            out["path"] = self.path
        return out


@dataclass(frozen=True)
class CheckpointRecord(RunRecord):
    """Everything up to ``seq`` is on disk; a resume restarts after it."""

    seq: int
    name: str
    type: ClassVar[str] = "checkpoint"

    def body(self) -> JSON:
        return {"seq": self.seq, "name": self.name}


@dataclass(frozen=True)
class NoteRecord(RunRecord):
    """Free text from the runner (not a plan's Note step, which is a step record)."""

    text: str
    type: ClassVar[str] = "note"

    def body(self) -> JSON:
        return {"text": self.text}


@dataclass(frozen=True)
class FaultRecord(RunRecord):
    """An error met at step ``seq`` while ``during`` ("move", "settle", "measure"); ``attempt``
    (from 1) when the step is retried."""

    seq: int
    during: str
    error: str          # the exception's class name
    message: str
    attempt: int | None = None
    type: ClassVar[str] = "fault"

    def body(self) -> JSON:
        out: JSON = {"seq": self.seq, "during": self.during}
        if self.attempt is not None:
            out["attempt"] = self.attempt
        return {**out, "error": self.error, "message": self.message}


@dataclass(frozen=True)
class StopRecord(RunRecord):
    """Why the run ended: ``completed``, ``stopped`` (a fault), ``interrupted`` (a signal; the
    robot was told to stop) or ``aborted`` (a second signal); ``signal`` its name (SIGINT...),
    ``exit_code`` the process's."""

    reason: str
    signal: str | None = None
    exit_code: int | None = None
    message: str | None = None
    type: ClassVar[str] = "stop"

    def body(self) -> JSON:
        out: JSON = {"reason": self.reason}
        for key in ("signal", "exit_code", "message"):
            if getattr(self, key) is not None:
                out[key] = getattr(self, key)
        return out


@dataclass(frozen=True)
class LinkStatsRecord(RunRecord):
    """The robot link's statistics at the end of a session (``Robot.link_stats()``, JSON)."""

    robot: JSON
    type: ClassVar[str] = "link_stats"

    def body(self) -> JSON:
        return {"robot": self.robot}


@dataclass(frozen=True)
class ReplayedRecord(RunRecord):
    """A measurement taken from the journal on resume (subscribers only)."""

    seq: int
    label: str
    type: ClassVar[str] = "replayed"
    journaled: ClassVar[bool] = False

    def body(self) -> JSON:
        return {"seq": self.seq, "label": self.label}


@dataclass(frozen=True)
class EndRecord(RunRecord):
    """The runner is done (subscribers only)."""

    type: ClassVar[str] = "end"
    journaled: ClassVar[bool] = False
