"""The runner: the only code that executes plan steps against the drivers.

Steps are dispatched through a table keyed by step type (:meth:`Runner.handle` adds or replaces an
entry; a handler takes the step's sequence number and the step and returns the response the plan
receives). The runner knows no procedure: what a step needs travels with it (a Measure carries the
settled reading it pairs with and where to search for the reflector; the plan works those out,
procedure/run/plans.py), and what the tracker can do is read from its ``capabilities``. The runner
*emits records* (typed, :mod:`robcal.procedure.setup.records`; docs/procedure.md lists them) to
its subscribers, in the spirit of bluesky's callbacks: the journal is always the first subscriber
and is called synchronously, so every record (the step's intent before it executes, its response
after) is fsynced before the next step can start and nothing measured is lost; the progress bar
and the log are two more subscribers, and a history database or a UI is one more (``Runner(...,
subscribers=[...])``), not an edit of the runner. A subscriber other than the journal that raises
is logged and kept out of the run. ``replayed`` and ``end`` records (a step taken from the journal
on resume; the runner is done) are for the subscribers only and are not journaled. A resume
replays the journal up to its last checkpoint (``Runner(..., replay=state)``). Faults:

- a beam break or lost target while measuring: search (where the Measure step says), re-measure,
  at most ``[tracker].max_retries`` times; each attempt is journaled;
- a robot fault or timeout while moving or settling: command the stop, journal it, raise
  :class:`RunStopped` (the journal stays resumable); the driver's error says whether the stop
  arrived (Modbus: "stopped, confirmed", "stop sent, not confirmed" or "could not send the stop");
- Ctrl-C (SIGINT) or SIGTERM: the first stops the robot and ends the run cleanly at once
  (:class:`RunInterrupted`: a ``stop`` record with reason ``interrupted`` and the signal, exit
  130 / 143, resumable); a second one while stopping aborts immediately (reason ``aborted``).
"""

from __future__ import annotations

import functools
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from types import FrameType
from typing import Any, TypeVar

import numpy as np

from robcal.drivers.robot import Robot
from robcal.drivers.tracker import Measurement, Tracker
from robcal.errors import BeamBrokenError, ConfigError, NoTargetError, RobcalError, Terminated
from robcal.procedure.run.plans import Plan
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.journal import Journal, JournalState
from robcal.procedure.setup.records import (
    CheckpointRecord,
    DoneRecord,
    EndRecord,
    FaultRecord,
    LinkStatsRecord,
    NoteRecord,
    ReplayedRecord,
    RunRecord,
    StepRecord,
    StopRecord,
)
from robcal.procedure.setup.steps import (
    Checkpoint,
    Measure,
    MeasuredPoint,
    Move,
    Note,
    Settle,
    SettledReading,
    Step,
)

log = logging.getLogger(__name__)


class RunStopped(RobcalError):
    """The run stopped before completing; the journal is resumable (the message says with which
    command: ``robcal run --resume``, ``robcal dry-run ... --resume`` or ``robcal check ... --resume``)."""

    exit_code = 3


class RunInterrupted(RunStopped):
    """The operator (SIGINT, Ctrl-C) or the system (SIGTERM) interrupted the run: the robot was
    told to stop, the journal is resumable; exit 128 + the signal (130, 143)."""

    def __init__(self, message: str, signum: int = signal.SIGINT) -> None:
        super().__init__(message)
        self.signum = int(signum)
        self.signal_name = signal.Signals(signum).name
        self.exit_code = 128 + self.signum


Subscriber = Callable[[RunRecord], None]
StepT = TypeVar("StepT", bound=Step)
Handler = Callable[[int, Any], Any]


class JournalSubscriber:
    """The first subscriber: appends every journaled record (``record.journaled``) to the journal
    as its JSON line, fsynced before it returns."""

    def __init__(self, journal: Journal) -> None:
        self.journal = journal

    def __call__(self, record: RunRecord) -> None:
        if record.journaled:
            self.journal.append(record.to_json())


def _measured(record: RunRecord) -> MeasuredPoint | None:
    """The measured point of a ``done`` record (None for other records)."""
    if isinstance(record, DoneRecord) and isinstance(record.response, MeasuredPoint):
        return record.response
    return None


class Progress:
    """A one-line progress display on stderr (only on a terminal, unless quiet); a subscriber."""

    def __init__(self, total: int, *, quiet: bool = False, stream: Any = None) -> None:
        self.stream = stream or sys.stderr
        self.enabled = not quiet and hasattr(self.stream, "isatty") and self.stream.isatty()
        self.total = max(total, 1)
        self.done = 0

    def __call__(self, record: RunRecord) -> None:
        if isinstance(record, StepRecord) and isinstance(record.step, Move | Measure):
            verb = "moving to" if isinstance(record.step, Move) else "measuring"
            self.update(f"{verb} {record.step.label}")
        elif isinstance(record, ReplayedRecord):
            self.update(f"replayed {record.label}", 1)
        elif (point := _measured(record)) is not None:
            self.update(f"measured {point.label}", 1)
        elif isinstance(record, EndRecord):
            self.close()

    def update(self, text: str, advance: int = 0) -> None:
        self.done += advance
        if self.enabled:
            width = 30
            filled = int(width * min(self.done, self.total) / self.total)
            bar = "#" * filled + "-" * (width - filled)
            self.stream.write(f"\r[{bar}] {self.done}/{self.total} {text[:50]:<50}")
            self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()


def log_records(record: RunRecord) -> None:
    """The log subscriber: the plan's notes and each measured point, at INFO."""
    if isinstance(record, StepRecord) and isinstance(record.step, Note):
        log.info("%s", record.step.text)
    elif (point := _measured(record)) is not None:
        t = point.tracker
        log.info("measured %s: tracker (%.3f, %.3f, %.3f) mm", point.label, t["x_mm"], t["y_mm"],
                 t["z_mm"])


class Runner:
    """Executes a plan. Every record goes to the journal, then the log, then ``subscribers`` (a
    history database, a UI); ``progress`` is the shorthand for adding a :class:`Progress` bar."""

    def __init__(self, cfg: RunConfig, tracker: Tracker, robot: Robot, journal: Journal, *,
                 replay: JournalState | None = None, progress: Progress | None = None,
                 subscribers: Iterable[Subscriber] = (),
                 sleep: Callable[[float], None] = time.sleep,
                 resume_hint: str = "robcal run --resume RUN_DIR") -> None:
        self.cfg = cfg
        self.tracker = tracker
        self.robot = robot
        self.replay = replay
        # records reach the journal only through emit(), as the first subscriber
        self.subscribers: list[Subscriber] = [JournalSubscriber(journal), log_records, *subscribers]
        if progress is not None:
            self.subscribers.append(progress)
        self.sleep = sleep
        self.resume_hint = resume_hint  # the command that continues this run, for stop messages
        self.seq = 0
        self.points: list[MeasuredPoint] = []
        self._interrupts = 0
        self._signum = int(signal.SIGINT)  # the signal that interrupted the run
        self._acquired = False
        self._handlers: dict[type, Handler] = {}
        self.handle(Note, self._note)
        self.handle(Checkpoint, self._checkpoint)
        self.handle(Move, self._move)
        self.handle(Settle, self._settle)
        self.handle(Measure, self._measure_step)

    def handle(self, kind: type[StepT], handler: Callable[[int, StepT], Any]) -> None:
        """Execute steps of type ``kind`` with ``handler(seq, step) -> response``."""
        self._handlers[kind] = handler

    def subscribe(self, subscriber: Subscriber) -> None:
        """Add a subscriber (called after the journal with every later record)."""
        self.subscribers.append(subscriber)

    def emit(self, record: RunRecord) -> None:
        """Stamp ``record`` with the host time and hand it to every subscriber, the journal first
        (its failure stops the run: nothing unrecorded may happen)."""
        rec = record.stamped(time.time())
        journal, *others = self.subscribers
        journal(rec)
        for sub in others:
            try:
                sub(rec)
            except Exception:
                log.exception("run record subscriber %r failed; the run goes on without it", sub)
                self.subscribers.remove(sub)

    # ---- signal handling ------------------------------------------------------------------
    def _on_sigint(self, signum: int, frame: FrameType | None) -> None:
        """SIGINT and SIGTERM: stop the robot, end the run at the next step (resumable)."""
        self._interrupts += 1
        if self._interrupts == 1:
            self._signum = int(signum)
        if self._interrupts >= 2:
            raise Terminated if signum == signal.SIGTERM else KeyboardInterrupt
        log.warning("%s: stopping the robot; press Ctrl-C again to abort at once",
                    signal.Signals(signum).name)
        try:
            self.robot.stop()
        except Exception:
            log.exception("robot stop failed")

    def _interrupted(self) -> RunInterrupted:
        who = "the operator" if self._signum == signal.SIGINT else "the system"
        return RunInterrupted(f"interrupted by {who} ({signal.Signals(self._signum).name}); the robot "
                              f"was told to stop; resume with {self.resume_hint}", self._signum)

    def _check_interrupt(self) -> None:
        if self._interrupts:
            raise self._interrupted()

    # ---- main loop ------------------------------------------------------------------------
    def run(self, plan: Plan) -> list[MeasuredPoint]:
        """Set the tracker up, execute the plan, journal the robot link's statistics at the end
        (also when the run stops)."""
        self._prepare_tracker()
        prev: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            prev = {sig: signal.signal(sig, self._on_sigint) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            return self._run(plan)
        except RunInterrupted as exc:
            self.emit(StopRecord("interrupted", signal=exc.signal_name, exit_code=exc.exit_code,
                                 message=str(exc)))
            raise
        except RunStopped as exc:
            self.emit(StopRecord("stopped", message=str(exc)))
            raise
        except KeyboardInterrupt as exc:
            self._safe_stop()
            name = getattr(exc, "signal_name", signal.Signals(self._signum).name)
            self.emit(StopRecord("aborted", signal=name, exit_code=getattr(exc, "exit_code", 130)))
            raise
        finally:
            for sig, handler in prev.items():
                signal.signal(sig, handler)
            self._journal_link_stats()
            self.emit(EndRecord())

    def _prepare_tracker(self) -> None:
        """Tell the tracker the configured reflector and weather, where it can take them."""
        caps = self.tracker.capabilities
        tc = self.cfg.tracker
        setups: list[tuple[str, bool, Callable[[], None] | None]] = [
            ("reflector", caps.set_reflector,
             None if tc.reflector is None else functools.partial(self.tracker.set_reflector, tc.reflector)),
            ("environment", caps.set_environment,
             None if tc.environment is None else functools.partial(self.tracker.set_environment,
                                                                   tc.environment))]
        for what, able, apply in setups:
            if apply is None:
                continue
            if not able:
                self.emit(NoteRecord(f"tracker cannot set its {what}; left as configured on the "
                                     "instrument"))
                continue
            try:
                apply()
            except RobcalError as exc:
                raise ConfigError(f"[tracker].{what}: the tracker refused it: {exc}") from exc

    def _journal_link_stats(self) -> None:
        """Streaming back-ends (RSI) report link statistics: keep them with the run."""
        try:
            data = self.robot.link_stats()
        except Exception as exc:
            data = {"error": str(exc)}
        if data is not None:
            self.emit(LinkStatsRecord(data))

    def _run(self, plan: Plan) -> list[MeasuredPoint]:
        response: Any = None
        while True:
            try:
                step = plan.send(response)
            except StopIteration as stop:
                self.emit(StopRecord("completed"))
                return list(stop.value or self.points)
            response = self._execute(step)
            self.seq += 1

    def _replaying(self) -> bool:
        return self.replay is not None and self.seq <= self.replay.last_checkpoint

    def _execute(self, step: Step) -> Any:
        seq = self.seq
        if self._replaying():
            return self._replay(seq, step)
        self._check_interrupt()
        self.emit(StepRecord(seq, step))
        handler = self._handlers.get(type(step))
        if handler is None:
            raise RunStopped(f"step {seq}: unknown step {step!r}")
        return handler(seq, step)

    def _replay(self, seq: int, step: Step) -> Any:
        """A step before the resumed journal's last checkpoint: its journaled response."""
        assert self.replay is not None
        journaled = self.replay.steps.get(seq)
        if journaled is not None and journaled.get("kind") != step.to_json().get("kind"):
            raise RunStopped(f"journal step {seq} is {journaled.get('kind')!r} but the plan now "
                             f"asks for {step.to_json().get('kind')!r}: the plan changed")
        if not isinstance(step, Measure):
            # a step type that declares it replays its response (e.g. steps.MeasureFixed) gets it,
            # rebuilt by its response_from_json where it has one
            if not getattr(step, "replays_response", False):
                return None
            resp = self.replay.responses.get(seq)
            rebuild = getattr(step, "response_from_json", None)
            return rebuild(resp) if rebuild is not None and isinstance(resp, dict) else resp
        point = MeasuredPoint.from_json(self.replay.responses[seq])
        self.points.append(point)
        self.emit(ReplayedRecord(seq, step.label))
        return point

    # ---- the step handlers ---------------------------------------------------------------
    def _note(self, seq: int, step: Note) -> None:
        self.emit(DoneRecord(seq))

    def _checkpoint(self, seq: int, step: Checkpoint) -> None:
        self.emit(CheckpointRecord(seq, step.name))

    def _move(self, seq: int, step: Move) -> None:
        rc = self.cfg.robot
        speed = step.speed_mm_s or rc.speed_mm_s
        if step.path == "joint":  # a joint path where the robot takes one, else a line
            path = self._guard(seq, "move", lambda: self.robot.move_joint_path(
                step.target, line_speed_mm_s=speed, accel_mm_s2=rc.accel_mm_s2,
                timeout_s=rc.move_timeout_s))
        else:
            path = "line"
            self._guard(seq, "move", lambda: self.robot.move_linear(
                step.target, speed_mm_s=speed, accel_mm_s2=rc.accel_mm_s2, timeout_s=rc.move_timeout_s))
        self.emit(DoneRecord(seq, path=path if path == "joint" else None))  # a line: as before

    def _settle(self, seq: int, step: Settle) -> SettledReading:
        st = self.cfg.procedure.settle
        s = self._guard(seq, "settle", lambda: self.robot.wait_settled(
            timeout_s=st.timeout_s, pos_tol_mm=st.pos_tol_mm, ang_tol_rad=st.ang_tol_rad,
            dwell_s=st.dwell_s, n_avg=st.n_avg))
        settled = SettledReading(s, measured=self.robot.capabilities.measured_pose)
        self.emit(DoneRecord(seq, settled))
        return settled

    def _measure_step(self, seq: int, step: Measure) -> MeasuredPoint:
        if step.settled is None:
            raise RunStopped(f"step {seq}: measure without a settled robot reading (the plan "
                             "passes its Settle's response on the Measure step)")
        m = self._measure(seq, step)
        # rebuilt from its JSON form, as on resume, so a live and a replayed run feed the same
        point = MeasuredPoint.from_json({"phase": step.phase, "index": step.index, "label": step.label,
                                         "repeat": step.repeat, "robot": step.settled.to_json(),
                                         "tracker": m.to_json()})
        self.emit(DoneRecord(seq, point))
        self.points.append(point)
        return point

    def _guard(self, seq: int, what: str, fn: Callable[[], Any]) -> Any:
        """Run a robot action; on any robot-side error stop the robot and stop the run."""
        try:
            return fn()
        except RobcalError as exc:
            self._safe_stop()
            self.emit(FaultRecord(seq, what, type(exc).__name__, str(exc)))
            if self._interrupts:
                raise self._interrupted() from exc
            # the driver's error says whether its stop arrived; the runner only commanded one
            raise RunStopped(f"robot {what} failed at step {seq}: {exc}; a stop was commanded and "
                             f"the journal is resumable ({self.resume_hint})") from exc

    def _safe_stop(self) -> None:
        try:
            self.robot.stop()
        except Exception:
            log.exception("robot stop failed")

    def _measure(self, seq: int, step: Measure) -> Measurement:
        tc = self.cfg.tracker
        if not self._acquired:  # first live measurement: find and lock the reflector first
            self._acquired = True
            self.emit(NoteRecord("acquiring the reflector"))
            self._reacquire(step)
        attempts = tc.max_retries + 1
        for attempt in range(attempts):
            self._check_interrupt()
            try:
                return self.tracker.measure(duration_s=tc.measure_duration_s, timeout_s=tc.timeout_s)
            except (BeamBrokenError, NoTargetError) as exc:
                self.emit(FaultRecord(seq, "measure", type(exc).__name__, str(exc), attempt=attempt + 1))
                log.warning("%s at %s (attempt %d/%d): re-acquiring", type(exc).__name__,
                            step.label, attempt + 1, attempts)
                if attempt + 1 == attempts:
                    raise RunStopped(f"no valid measurement at {step.label} after {attempts} attempts "
                                     f"({exc}); the journal is resumable ({self.resume_hint})") from exc
                self._reacquire(step)
            except RobcalError as exc:
                self.emit(FaultRecord(seq, "measure", type(exc).__name__, str(exc)))
                raise RunStopped(f"tracker failed at {step.label}: {exc}") from exc
        raise AssertionError("unreachable")

    def _reacquire(self, step: Measure) -> None:
        """Search for the reflector where the step says it should be (a tracker that cannot
        search, or needs a point to search near and has none: wait half a second instead)."""
        caps = self.tracker.capabilities
        near = None if step.near_tracker_mm is None else np.asarray(step.near_tracker_mm, dtype=float)
        if not caps.search or (near is None and caps.search_needs_guess):
            self.sleep(0.5)
            return
        try:
            self.tracker.search(near, step.search_radius_mm)
        except RobcalError as exc:
            log.warning("search failed: %s", exc)
