"""One calibration run, start to finish: devices, pre-flight, plan, journal, outputs.

``execute`` is what ``robcal run`` and ``robcal dry-run`` share: it connects the configured
drivers, identifies them, checks the plan before any motion, runs it through the
:class:`~robcal.procedure.run.runner.Runner` (journaling every step), and writes the run's outputs.
A resume (``resume=True``) reads ``RUN_DIR/journal.jsonl``, refuses a changed configuration or
different devices, replays the journal up to its last checkpoint and continues live.
"""

from __future__ import annotations

import logging
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from robcal.drivers.path_limits import PathLimiter
from robcal.drivers.registry import open_robot, open_tracker
from robcal.drivers.robot import Robot, check_tolerance
from robcal.drivers.tracker import Tracker
from robcal.errors import ConfigError, SafetyError
from robcal.procedure.design.generate import iso9283_poses
from robcal.procedure.design.reach import ArmReach, arm_reach
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.design.tour import tour_of
from robcal.procedure.run.plans import Plan, check_plan, check_targets, full_calibration
from robcal.procedure.run.preflight import check_correction_range, preflight_with
from robcal.procedure.run.runner import Progress, Runner, Subscriber
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.journal import Journal, JournalState, read_journal, start_record
from robcal.procedure.setup.monuments import monument_handler
from robcal.procedure.setup.steps import MeasuredPoint, MeasureFixed

log = logging.getLogger(__name__)

JOURNAL = "journal.jsonl"


@dataclass(frozen=True)
class RunOutcome:
    out_dir: Path
    points: list[MeasuredPoint]
    devices: dict[str, Any]
    findings: list[Any]
    #: the arm's reach the run was designed and checked with (design.reach.arm_reach): the nominal
    #: arm, the filter of generated poses and the joint-speed limiter, handed on to the result
    reach: ArmReach
    targets: dict[str, Any] | None = None
    designs: dict[str, Any] | None = None  # the pose designs resolve_targets made (e.g. "kinematics")


def build_devices(cfg: RunConfig) -> tuple[Tracker, Robot]:
    tracker = open_tracker(cfg.tracker.driver, dict(cfg.tracker.options),
                           where=f"{cfg.path}: [tracker.options]")
    robot = open_robot(cfg.robot.driver, dict(cfg.robot.options), envelope=cfg.safety,
                       where=f"{cfg.path}: [robot.options]")
    return tracker, robot


def refuse_devices(cfg: RunConfig, robot: Robot | None = None) -> Robot:
    """Build the configured drivers (building connects nothing; or take ``robot``) and refuse what
    no device address can mend: bad driver options, a profile with an error, a robot whose
    readings are unfit for a calibration, settle tolerances below its resolution. Called first,
    before targets are designed, the pre-flight runs or a dry-run's mocks start, so a bad config
    is refused before anything starts; and again on the devices the run uses, before any opens.
    Returns the robot it checked (built, not connected)."""
    if robot is None:
        _, robot = build_devices(cfg)
    refusal = robot.capabilities.calibration_refusal
    if refusal:
        raise ConfigError(f"{cfg.path}: [robot]: {refusal}")
    # [procedure.settle] tolerances below the driver's declared resolution and standstill noise
    # (Capabilities.min_pos_tol_mm): the arm at rest would never read within them, every settle
    # would time out
    st, caps = cfg.procedure.settle, robot.capabilities
    try:
        check_tolerance(caps, robot.name, "[procedure.settle].pos_tol_mm", st.pos_tol_mm)
        check_tolerance(caps, robot.name, "[procedure.settle].ang_tol_deg", st.ang_tol_rad, angle=True,
                        unit="deg")
    except ConfigError as exc:
        raise ConfigError(f"{cfg.path}: {exc}") from exc
    return robot


@runtime_checkable
class StartsEarly(Protocol):
    """A ``devices_config`` of :func:`execute` whose devices can be started before it is called
    (a dry-run's mocks, :class:`~robcal.procedure.run.dryrun.MockedDevices`): ``start`` runs once
    the drivers are refused, so the devices come up while the plan is designed and checked."""

    def start(self) -> None: ...


@dataclass(frozen=True)
class DriverProbe:
    """The configured drivers as a session first sees them: the robot built (nothing connected)
    and refused (:func:`refuse_devices`), and the ``joint_paths`` argument of
    :func:`~robcal.procedure.run.preflight.preflight` for it: its joint-path acceleration, jerk
    and speed cap (:meth:`~robcal.drivers.robot.Robot.joint_path_dynamics`) when it takes joint
    paths with the configured arm's kinematics (``[robot].model``), else None."""

    robot: Robot
    joint_paths: tuple[float, float, float | None] | None


def probe_drivers(cfg: RunConfig, robot: Robot | None = None) -> DriverProbe:
    """Build and refuse the configured drivers (or take ``robot``, refused later, on the devices
    the run uses) and say whether the robot takes joint paths (:class:`DriverProbe`)."""
    probe = refuse_devices(cfg) if robot is None else robot
    c = probe.capabilities
    takes = cfg.robot.model is not None and (c.joint_moves or c.joint_path_moves)
    return DriverProbe(probe, probe.joint_path_dynamics() if takes else None)


def refuse_beyond_range(cfg: RunConfig, plan: Plan, robot: Robot) -> None:
    """A robot moved by streamed corrections (``Capabilities.correction_range``): every target of
    ``plan`` within that range of where the session starts, read once connected and before any
    move, or refused (the devices stop when the caller's ``with`` block ends)."""
    rng = robot.capabilities.correction_range
    if rng is None:
        return
    try:
        check_correction_range(plan, rng, robot.read_pose().base_from_flange)
    except SafetyError as exc:
        raise SafetyError(f"{cfg.path}: {exc}") from exc


def identify(tracker: Tracker, robot: Robot) -> dict[str, Any]:
    ident = tracker.connect()
    robot_ident = robot.connect()
    caps = robot.capabilities
    return {
        "tracker": {"dialect": ident.dialect, "model": ident.model, "serial": ident.serial,
                    "firmware": ident.firmware},
        "robot": {k: str(v) for k, v in dict(robot_ident).items()},
        # the quantum of the robot's readings: its rounding enters the solver's noise model
        "robot_resolution": {"pose_mm": caps.pose_resolution_mm, "angle_rad": caps.angle_resolution_rad,
                             "joint_rad": caps.joint_resolution_rad},
    }


def check_resume(state: JournalState, cfg: RunConfig, devices: dict[str, Any], journal: Path) -> None:
    """Refuse to resume a journal written for another configuration or other devices."""
    if state.completed:
        raise ConfigError(f"{journal}: this run is already complete; nothing to resume")
    if state.start.get("config_sha256") != cfg.sha256:
        raise ConfigError(f"{journal}: was written for a different configuration "
                          f"(sha256 {str(state.start.get('config_sha256'))[:12]}…, now "
                          f"{cfg.sha256[:12]}…); resume refused")
    old = state.start.get("devices", {})
    for kind in ("tracker", "robot"):
        if _identity(old.get(kind)) != _identity(devices.get(kind)):
            raise ConfigError(f"{journal}: the {kind} differs from the one the run started with "
                              f"(was {old.get(kind)}, now {devices.get(kind)}); resume refused")


# keys of a device identity that describe this session, not the device (addresses, the pose the
# robot happened to start from); a resume compares the rest
SESSION_KEYS = frozenset({"url", "listen", "peer", "address", "port", "start_pose_kuka",
                          "start_joints", "start_joints_deg"})


def _identity(ident: Any) -> dict[str, Any]:
    return {k: v for k, v in dict(ident or {}).items() if k not in SESSION_KEYS}


def execute(cfg: RunConfig, out_dir: str | Path, *, resume: bool = False, quiet: bool = False,
            tracker: Tracker | None = None, robot: Robot | None = None,
            extra_provenance: dict[str, Any] | None = None, check: bool = False,
            devices_config: Callable[[], tuple[RunConfig, dict[str, Any]]] | None = None,
            resume_hint: str | None = None, subscribers: Sequence[Subscriber] = (),
            calibration: dict[str, Any] | None = None) -> RunOutcome:
    """Run (or resume) the full procedure and journal it into ``out_dir``.

    ``check=True``: the recalibration check instead (home and the verification points only).
    ``devices_config``: called after the pre-flight, before any device is opened; returns the
    configuration whose driver options to use and provenance to journal (a dry-run points the
    drivers at its mocks this way). One that :class:`StartsEarly` is started once the drivers are
    refused, so the devices start while the targets are designed and checked.
    ``resume_hint``: the command line that resumes this run, for the stop messages.
    ``subscribers``: more receivers of the runner's records (after the journal and the log), e.g.
    the history database's (:class:`robcal.procedure.history.history.StopRecorder`).
    ``calibration``: for a check, the stored result (its TCP and ``cell_from_base`` aim the
    tracker at the monuments).
    """
    out = Path(out_dir)
    jpath = out / JOURNAL
    if resume and not jpath.exists():
        raise ConfigError(f"{out}: no {JOURNAL} to resume from")
    if not resume and jpath.exists():
        raise ConfigError(f"{out}: already holds a run ({JOURNAL}); use --resume to continue it "
                          "or choose another --out folder")
    # the drivers are built (nothing connects) and refused before any target is designed (and
    # before the journal's folder); the robot says whether it takes joint paths: then the targets
    # are visited in a short tour of joint-path time
    probe = probe_drivers(cfg, robot if tracker is not None and robot is not None else None)
    joint_paths = probe.joint_paths
    out.mkdir(parents=True, exist_ok=True)
    if isinstance(devices_config, StartsEarly):
        devices_config.start()  # a dry-run's mocks start now, refused drivers first, while the plan is made

    designs: dict[str, Any] = {}
    # the arm's reach, derived once: the nominal arm the tour and the identification's design
    # use, the targets' filter, and the joint-speed limiter (on that arm) the pre-flight and the
    # robot (path_limit) use
    reach = arm_reach(cfg)
    limiter = reach.limiter
    tour = tour_of(reach.arm, cfg.safety, joint_paths)
    targets = resolve_targets(cfg.procedure, accept=reach.accept, designs=designs, tour=tour, arm=reach.arm)
    iso_poses = iso9283_poses(cfg) if check else []  # the check's ISO 9283 cube, designed here too
    if check:
        targets = check_targets(targets)
        if not targets["verify"]:
            raise ConfigError(f"{cfg.path}: [procedure]: a check needs verification points "
                              "(verify_poses or [procedure.verify_generate])")

    def plan() -> Plan:
        return (check_plan(cfg, targets, calibration, iso_poses=iso_poses) if check
                else full_calibration(cfg, targets))

    try:
        # raises before any device is touched
        findings = preflight_with(cfg, plan(), limiter, tcp=not check, joint_paths=joint_paths)
    except (SafetyError, ConfigError) as exc:
        if str(exc).startswith(str(cfg.path)):
            raise
        raise type(exc)(f"{cfg.path}: pre-flight: {exc}") from exc
    for f in findings:
        log.warning("pre-flight: %s", f.message)
    if "kinematics" in designs and not check:  # the identification's design: what it will give,
        # the predicted gain included, printed before anything moves (the log with --quiet)
        line = "pre-flight: " + designs["kinematics"].summary()
        if quiet:
            log.info(line)
        else:
            print(line, file=sys.stderr, flush=True)

    if devices_config is not None:
        cfg, more = devices_config()
        extra_provenance = {**(extra_provenance or {}), **more}
    if tracker is None or robot is None:
        tracker, robot = build_devices(cfg)
    refuse_devices(cfg, robot)  # before any device is opened, so nothing moves
    if getattr(robot, "path_limit", None) is None:
        robot.path_limit = limiter  # joint speed along every straight-line move
    with tracker, robot:
        devices = identify(tracker, robot)
        refuse_beyond_range(cfg, plan(), robot)
        state = None
        if resume:
            state = read_journal(jpath)
            check_resume(state, cfg, devices, jpath)
        with Journal(jpath) as journal:
            # the absolute config path, so `robcal run --resume RUN_DIR` works from any folder
            rec = start_record("resume" if resume else "start", str(Path(cfg.path).resolve()),
                               cfg.sha256, devices)
            rec["preflight"] = [f.to_json() for f in findings]
            if extra_provenance:
                rec["provenance"] = extra_provenance
            journal.append(rec)
            n_points = sum(len(v) for v in targets.values()) * cfg.procedure.repeats
            if check and cfg.check.iso9283 is not None:
                n_points += 5 * cfg.check.iso9283.cycles
            runner = Runner(cfg, tracker, robot, journal, replay=state,
                            progress=Progress(n_points, quiet=quiet),
                            subscribers=subscribers,
                            resume_hint=resume_hint or f"robcal run --resume {out}")
            runner.handle(MeasureFixed, monument_handler(runner))
            points = runner.run(plan())
    return RunOutcome(out_dir=out, points=points, devices=devices, findings=findings, reach=reach,
                      targets=targets, designs=designs)


def run_plan(cfg: RunConfig, plan_of: Callable[[], Plan], out_dir: str | Path,
             limiter: PathLimiter | None, *,
             devices_config: Callable[[], tuple[RunConfig, dict[str, Any]]] | None = None,
             quiet: bool = False, n_points: int = 0) -> list[MeasuredPoint]:
    """Run one more plan (``plan_of()`` makes it afresh) on the configured devices, journaled into
    ``out_dir/journal.jsonl``: for a plan made after a run (the dry-run's closed loop), already
    checked by the caller's pre-flight with ``limiter`` (the run's joint-speed limiter, which the
    robot is handed here); the correction range is checked here once connected."""
    out = Path(out_dir)
    jpath = out / JOURNAL
    if jpath.exists():
        raise ConfigError(f"{out}: already holds a journal; choose another folder")
    more: dict[str, Any] = {}
    if devices_config is not None:
        cfg, more = devices_config()
    tracker, robot = build_devices(cfg)
    robot.path_limit = limiter
    out.mkdir(parents=True, exist_ok=True)
    with tracker, robot:
        devices = identify(tracker, robot)
        refuse_beyond_range(cfg, plan_of(), robot)
        with Journal(jpath) as journal:
            rec = start_record("start", str(Path(cfg.path).resolve()), cfg.sha256, devices)
            if more:
                rec["provenance"] = more
            journal.append(rec)
            runner = Runner(cfg, tracker, robot, journal, progress=Progress(n_points, quiet=quiet),
                            resume_hint="(not resumable: run it again)")
            return runner.run(plan_of())
