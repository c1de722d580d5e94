"""``robcal init``: commission a cell from the live devices (the command is src/robcal/commands/init.py).

:func:`commission` surveys the cell at the operator's home
(:mod:`~robcal.procedure.commission.survey`), refuses a home near a singularity, sets the safety
box, designs every target around home (:mod:`~robcal.procedure.commission.site`), checks the
written configuration with the config reader and the run's own pre-flight, predicts the
uncertainty (:mod:`~robcal.procedure.commission.predict`), optionally visits every target once
(``check_sight``: targets the tracker does not see are dropped and replaced), and returns the
configuration text with a summary. Its journal (every measurement, fsynced before the next move)
is ``<out>.init.jsonl``.
"""

from __future__ import annotations

import dataclasses
import math
import re
import time
import tomllib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from robcal.drivers.path_limits import PathLimiter
from robcal.drivers.robot import Robot, SafetyEnvelope
from robcal.drivers.tracker import Tracker
from robcal.errors import ConfigError, SafetyError
from robcal.geometry import Pose, matrix_to_fanuc_wpr_deg
from robcal.kinematics import nominal
from robcal.procedure.commission import kinposes
from robcal.procedure.commission.predict import predict
from robcal.procedure.commission.site import (
    Screen,
    default_box,
    design_targets,
    refuse_singular_home,
    sight_model,
)
from robcal.procedure.commission.survey import Ask, Declined, Survey, survey, visit
from robcal.procedure.commission.writer import Table, raw_tables, render
from robcal.procedure.design.generate import axis_targets
from robcal.procedure.design.targets import resolve_targets
from robcal.procedure.run.plans import full_calibration
from robcal.procedure.run.preflight import preflight, simulate
from robcal.procedure.setup.config import RunConfig, parse_config
from robcal.procedure.setup.journal import Journal
from robcal.procedure.setup.steps import pose_to_json


@dataclass
class Settings:
    """What the operator gave (or the defaults). ``base``: tables to start from (a dry-run's
    CONFIG, else robcal's defaults), ``base_why`` what to call their values; ``mock``: the
    simulated cell to copy into the written file (dry-run)."""

    tracker_driver: str
    tracker_options: dict[str, Any]
    robot_driver: str
    robot_options: dict[str, Any]
    model: str
    pose_convention: str
    tcp_guess_mm: np.ndarray
    tcp_why: str
    facing_flange: np.ndarray | None = None
    box: tuple[np.ndarray, np.ndarray] | None = None
    box_size_mm: float = 700.0
    speed_mm_s: float = 250.0
    max_linear_speed_mm_s: float = 500.0
    max_joint_speed_deg_s: float = 30.0
    max_step_mm: float | None = None
    low_speed_mm_s: float = 50.0
    locate_mm: float = 100.0
    acceptance_deg: float = 30.0
    range_m: tuple[float, float] = (0.5, 40.0)
    n_tcp: int = 10
    n_sample: int = 5
    n_verify: int = 10
    n_kinematics: int = 0   # poses for the kinematic identification (0: none; commission/kinposes.py)
    seed: int = 1
    check_sight: bool = False
    name: str = "site"
    asked: set[str] = field(default_factory=set)   # the settings the operator gave
    base: dict[str, Any] = field(default_factory=dict)
    base_why: str = "default"
    mock: dict[str, Any] | None = None
    source: str = "robcal init"


@dataclass
class Commissioned:
    text: str
    cfg: RunConfig
    predicted: dict[str, float]
    lines: list[str]


def _why(s: Settings, key: str, default: str = "default") -> str:
    return "asked" if key in s.asked else default


def pose_key(p: Pose) -> tuple[float, ...]:
    """A designed target's identity, the same before and after its values are written (rounded)."""
    return tuple(float(v) for v in np.round(p.translation_mm, 2))


def pose_values(p: Pose, convention: str) -> list[float]:
    x, y, z = (round(float(v), 4) for v in p.translation_mm)
    if convention == "ur_rotvec_mm_rad":
        return [x, y, z, *(round(float(v), 8) for v in p.rotvec())]
    if convention == "fanuc_wpr_deg":
        return [x, y, z, *(round(float(v), 6) for v in matrix_to_fanuc_wpr_deg(p.rotation))]
    if convention == "quat_wxyz":
        return [x, y, z, *(round(float(v), 9) for v in p.quat_wxyz())]
    return [x, y, z, *(round(float(v), 6) for v in p.to_kuka()[3:])]


def commission(s: Settings, tracker: Tracker, robot: Robot, ask: Ask, *, journal_path: str,
               out_name: str, say: Callable[[str], None] = print) -> Commissioned:
    kin = nominal(s.model)
    with Journal(journal_path) as journal, tracker, robot:
        journal.append({"type": "start", "command": "robcal init", "settings": {
            "tracker": s.tracker_driver, "robot": s.robot_driver, "model": s.model, "source": s.source}})
        holder: dict[str, Any] = {}

        def prepare(home: Pose, q: np.ndarray) -> None:
            refuse_singular_home(kin, q)  # before anything moves
            if s.box is not None:
                lo, hi, why = s.box[0], s.box[1], "asked"
            else:
                lo, hi, clipped = default_box(kin, home, q, s.box_size_mm)
                why = (f"designed: a {s.box_size_mm:g} mm cube around home"
                       + (f", clipped to what the nominal {s.model} reaches clear of singularities "
                          f"({', '.join(clipped)})" if clipped else ""))
            if np.any(home.translation_mm < lo) or np.any(home.translation_mm > hi):
                raise SafetyError("home lies outside the safety box given; give a box around home")
            holder["box"] = (lo, hi, why)
            env = SafetyEnvelope(box_min_mm=tuple(lo), box_max_mm=tuple(hi),
                                 max_linear_speed_mm_s=s.max_linear_speed_mm_s,
                                 max_joint_speed_rad_s=math.radians(s.max_joint_speed_deg_s),
                                 max_step_mm=s.max_step_mm or float(np.linalg.norm(hi - lo)))
            robot.envelope = env
            robot.path_limit = PathLimiter(kin, max_joint_speed_rad_s=env.max_joint_speed_rad_s,
                                           max_angular_speed_rad_s=env.max_angular_speed_rad_s,
                                           default_accel_mm_s2=1000.0, max_duration_s=120.0)

        sv = survey(tracker, robot, journal, ask, locate_mm=s.locate_mm, speed_mm_s=s.low_speed_mm_s,
                    prepare=prepare)
        lo, hi, box_why = holder["box"]
        tcp = s.tcp_guess_mm
        trk = sv.tracker_in_base_mm(tcp)
        sight = sight_model(trk, sv.home, tcp, s.acceptance_deg, s.range_m, s.facing_flange)
        say(f"home: flange {np.round(sv.home.translation_mm, 1).tolist()} mm, joints "
            f"{np.round(np.degrees(sv.joints_rad), 2).tolist()} deg; the tracker sees the reflector at "
            f"{sv.distance_mm / 1000:.3f} m and stands at {np.round(trk, 0).tolist()} mm in the base frame")
        screen = Screen(kin, sv.joints_rad, (lo, hi), sight)
        advice = (f"the reflector (acceptance ±{s.acceptance_deg:g}°, --acceptance-deg) should face the "
                  f"tracker at home and the tracker be within its range "
                  f"({s.range_m[0]:g}-{s.range_m[1]:g} m, --range-m) of the whole box; move the tracker "
                  "or turn the reflector, or choose a home where it faces the tracker")
        blocked: set[tuple[float, ...]] = set()
        screen.skip = lambda p: pose_key(p) in blocked
        visited: set[tuple[float, ...]] = set()
        seen_poses: list[Pose] = []
        unseen: list[Any] = []
        for _round in range(12):
            screen.tally.clear()
            designed = design_targets(sv.home, screen, n_tcp=s.n_tcp, n_sample=s.n_sample,
                                      n_verify=s.n_verify, seed=s.seed, tcp_guess_mm=tcp, advice=advice)
            kd = (_kinematics(s, sv, designed, (lo, hi, box_why), out_name, screen, advice)
                  if s.n_kinematics else None)
            text = render_config(s, sv, designed, (lo, hi, box_why), out_name, kd)
            cfg = parse_config(tomllib.loads(text), file=out_name, source=text)
            targets = resolve_targets(cfg.procedure)
            kin_keys = {pose_key(p) for p in kd.poses} if kd is not None else set()
            findings = _preflight(cfg, targets, blocked, say, kin_keys)
            if findings is None:
                continue  # a target whose move the pre-flight refused was dropped: design again
            for t in targets["axis"]:
                why = sight.why_not(t.pose)
                if why:
                    raise ConfigError(f"the tracker would not see the axis move {t.label} ({why}): {advice}")
            if not s.check_sight:
                break
            if not visited and not ask(f"visit all {sum(map(len, targets.values()))} targets at "
                                       f"{s.low_speed_mm_s:g} mm/s and measure each once (--check-sight)?"):
                raise Declined("robcal init: the operator declined the sight check; nothing written")
            lost = sight_tour(cfg, targets, tracker, robot, journal, s.low_speed_mm_s, visited,
                              sv.tracker_from_base(tcp), tcp, seen_poses)
            if not lost:
                break
            if any(t.phase == "home" or t.phase in "xyz" for t, _ in lost):
                raise ConfigError(f"the tracker does not see the axis moves ({lost[0][1]}): {advice}")
            blocked.update(pose_key(t.pose) for t, _ in lost)
            unseen += [t for t, _ in lost]
            if len(seen_poses) < len(unseen):
                phases = Counter(t.phase for t in unseen)
                raise ConfigError(
                    f"the tracker saw only {len(seen_poses)} of the {len(visited)} targets visited "
                    "(not seen: "
                    + ", ".join(f"{n} {ph}" for ph, n in phases.items())
                    + f"): the reflector may accept less than ±{s.acceptance_deg:g}° (give its real "
                    f"acceptance with --acceptance-deg), or the beam is blocked; {advice}")
            # the reflector accepts less than assumed when what was lost faced the tracker worse
            # than what was seen: design within the angle of the worst target seen from now on
            worst_seen = max(sight.off_deg(p) for p in seen_poses)
            if min(sight.off_deg(t.pose) for t, _ in lost) > worst_seen:
                sight = dataclasses.replace(sight, acceptance_deg=max(worst_seen, 2.0))
                screen.sight = sight
                say(f"sight check: designing within {sight.acceptance_deg:.1f}° of the beam from now on")
            say(f"sight check: {len(lost)} target(s) not seen ({lost[0][0].label}: {lost[0][1]}); "
                "replaced, visiting the new ones")
        else:
            raise ConfigError("the design kept losing targets (pre-flight or sight check) after 12 rounds: "
                              + advice)
        predicted = predict(cfg, targets, sv.tracker_from_base(tcp), tcp, sv.joints_rad)
        journal.append({"type": "designed", "predicted": predicted,
                        "counts": {k: len(v) for k, v in targets.items()}}
                       | ({"kinematics": kd.design.as_dict()} if kd is not None else {}))
    text = text.replace("# PREDICTED", predicted_line(predicted), 1)
    cfg = parse_config(tomllib.loads(text), file=out_name, source=text)
    lines = [f"designed: {len(targets['tcp'])} TCP poses, {len(designed.sample)} sample points, "
             f"{len(targets['verify'])} verification points, axis moves of {designed.axis_distance_mm:g} mm"
             + (f", {len(kd.poses)} poses for the kinematic identification" if kd is not None else "")
             + f"; the box {np.round(lo, 1).tolist()} .. {np.round(hi, 1).tolist()} mm",
             *(f"pre-flight: {f.message}" for f in findings),
             predicted_line(predicted).removeprefix("# "),
             *([f"kinematics: {kd.summary()}"] if kd is not None else []),
             *([kinposes.unchecked_facing(kd, sight)] if kd is not None and s.facing_flange is None
               and not s.check_sight else [])]
    return Commissioned(text, cfg, predicted, lines)


_MOVE = re.compile(r"move (?P<a>[^ ]+(?: [^→]*?)?) → (?P<b>[^:]+):")


def _preflight(cfg: RunConfig, targets: dict[str, list[Any]], blocked: set[tuple[float, ...]],
               say: Callable[[str], None], kin_keys: set[tuple[float, ...]]) -> list[Any] | None:
    """The run's pre-flight on the designed plan. A move it refuses whose end (or else start) is
    a designed target drops that target (None: design again); any other refusal is final."""
    try:
        return preflight(cfg, full_calibration(cfg, targets))
    except (SafetyError, ConfigError) as exc:
        m = _MOVE.search(str(exc))
        by_label = {t.label: t for ph in ("tcp", "sample", "verify") for t in targets[ph]}
        for label in (m.group("b"), m.group("a")) if m else ():
            if label.strip() in by_label:
                key = pose_key(by_label[label.strip()].pose)
                blocked.add(key)
                what = " (an identification pose)" if key in kin_keys else ""
                say(f"pre-flight: dropped {label.strip()}{what} ({str(exc).split(': ', 1)[-1]}); "
                    "designing again")
                return None
        raise type(exc)(f"the designed procedure fails its pre-flight: {exc}") from exc


def predicted_line(p: dict[str, float]) -> str:
    return (f"# predicted 1σ (root of the three axes): base {p['translation_mm'] * 1000:.1f} µm, "
            f"{p['rotation_arcsec']:.2f}″; TCP {p['tcp_mm'] * 1000:.1f} µm")


def sight_tour(cfg: RunConfig, targets: dict[str, list[Any]], tracker: Tracker, robot: Robot,
               journal: Journal, speed: float, visited: set[tuple[float, ...]],
               tracker_from_base: Pose, tcp_mm: np.ndarray, seen: list[Pose]) -> list[tuple[Any, str]]:
    """Visit the plan's targets not visited yet, in the plan's order (the pre-flight checked its
    steps), at ``speed``; measure each once. Returns the targets the tracker did not see. A
    fault or an interrupt stops the robot."""
    by_label = {t.label: t for ts in targets.values() for t in ts}
    lost = []
    try:
        for m in simulate(full_calibration(cfg, targets)).moves:
            t = by_label.get(m.label)
            key = pose_key(m.target)
            if t is None or key in visited:
                robot.move_linear(m.target, speed_mm_s=speed, timeout_s=cfg.robot.move_timeout_s)
                continue
            visited.add(key)
            try:
                r = visit(tracker, robot, m.target, speed_mm_s=speed,
                          measure_s=cfg.tracker.measure_duration_s, timeout_s=cfg.tracker.timeout_s,
                          move_timeout_s=cfg.robot.move_timeout_s, where=f"at {t.label}",
                          near_mm=tracker_from_base.apply(m.target.apply(tcp_mm)))
                journal.append({"type": "sight", "label": t.label, "seen": True, "tracker": r.to_json(),
                                "base_from_flange": pose_to_json(m.target)})
                seen.append(m.target)
            except ConfigError as exc:
                journal.append({"type": "sight", "label": t.label, "seen": False,
                                "reason": str(exc.__cause__), "base_from_flange": pose_to_json(m.target)})
                lost.append((t, str(exc.__cause__)))
        robot.move_linear(targets["axis"][0].pose, speed_mm_s=speed, timeout_s=cfg.robot.move_timeout_s)
    except BaseException:
        robot.stop()
        raise
    return lost


def _base(s: Settings, table: str) -> dict[str, Any]:
    v: Any = s.base
    for part in table.split("."):
        v = v.get(part, {}) if isinstance(v, dict) else {}
    return dict(v) if isinstance(v, dict) else {}


def _kinematics(s: Settings, sv: Survey, d: Any, box: tuple[Any, Any, str], out_name: str,
                screen: Screen, advice: str) -> kinposes.Designed:
    """The identification's poses around home (``--kinematics N``), designed with the config's own
    ``[procedure.kinematics]`` reading (region, reach, prior and point σ from the rest of it)."""
    table = kinposes.design_table(s.n_kinematics, _base(s, "procedure.kinematics"), s.base_why)
    text = render_config(s, sv, d, box, out_name, table)
    cfg = parse_config(tomllib.loads(text), file=out_name, source=text)
    pr = cfg.procedure
    assert pr.kinematics is not None
    common = [t.pose for t in axis_targets(pr.home, pr.axis_distance_mm)]
    common += [*pr.tcp_poses, *pr.sample_poses]
    return kinposes.design(pr.kinematics, pr.home, sv.joints_rad, screen, common, s.tcp_guess_mm, advice)


def render_config(s: Settings, sv: Survey, d: Any, box: tuple[Any, Any, str], out_name: str,
                  kinematics: kinposes.Designed | Table | None = None) -> str:
    lo, hi, box_why = box
    bw = s.base_why
    conv = s.pose_convention
    tables: list[Table] = []
    run = Table("run").add("name", s.name, _why(s, "name")).add("seed", s.seed, _why(s, "seed"))
    tables.append(run)
    tb = _base(s, "tracker")
    tr = Table("tracker").add("driver", s.tracker_driver, "asked")
    for k in ("measure_duration_s", "max_retries", "timeout_s"):
        dflt = {"measure_duration_s": 1.0, "max_retries": 3, "timeout_s": 30.0}[k]
        tr.add(k, tb.get(k, dflt), bw if k in tb else "default")
    tables.append(tr)
    tables.append(raw_tables("tracker.options", s.tracker_options, "the tracker's driver options (asked)")[0])
    refl = _base(s, "tracker.reflector")
    tables += raw_tables("tracker.reflector", refl or {"name": "RRR1.5", "constant_mm": 0.0},
                         f"the reflector ({bw if refl else 'default'})")
    env = Table("tracker.environment")
    if sv.environment is not None:
        e = sv.environment
        env.comment = "measured by the tracker's weather station at home"
        env.add("temperature_c", round(e.temperature_c, 2), "measured")
        env.add("pressure_hpa", round(e.pressure_hpa, 2), "measured")
        env.add("humidity_pct", round(e.humidity_pct, 1), "measured")
    else:
        eb = _base(s, "tracker.environment")
        env.comment = ("the tracker reported no weather: " + (f"{bw}" if eb else
                       "default values, set the cell's air (a station or a thermometer and barometer)"))
        env.add("temperature_c", eb.get("temperature_c", 20.0), bw if eb else "default").add(
            "pressure_hpa", eb.get("pressure_hpa", 1013.25), bw if eb else "default").add(
            "humidity_pct", eb.get("humidity_pct", 50.0), bw if eb else "default")
    tables.append(env)
    rb = _base(s, "robot")
    robot = Table("robot").add("driver", s.robot_driver, "asked").add("model", s.model, _why(s, "model", bw))
    robot.add("speed_mm_s", s.speed_mm_s, _why(s, "speed", bw)).add(
        "move_timeout_s", rb.get("move_timeout_s", 120.0), bw if "move_timeout_s" in rb else "default")
    if "accel_mm_s2" in rb:
        robot.add("accel_mm_s2", rb["accel_mm_s2"], bw)
    tables.append(robot)
    tables.append(raw_tables("robot.options", s.robot_options, "the robot's driver options (asked)")[0])
    sf = Table("safety").add("box_min_mm", [round(float(v), 1) for v in lo], box_why).add(
        "box_max_mm", [round(float(v), 1) for v in hi], box_why)
    sf.add("max_linear_speed_mm_s", s.max_linear_speed_mm_s, _why(s, "max_linear_speed", bw))
    sf.add("max_step_mm", s.max_step_mm or float(math.ceil(np.linalg.norm(np.asarray(hi) - np.asarray(lo)))),
           _why(s, "max_step") if s.max_step_mm else "designed: the box's diagonal")
    sf.add("max_joint_speed_deg_s", round(s.max_joint_speed_deg_s, 6), _why(s, "max_joint_speed", bw))
    tables.append(sf)
    q = ", ".join(f"{v:.3f}" for v in np.degrees(sv.joints_rad))
    pr = Table("procedure", "the targets are flange poses in the base frame, designed around home")
    pr.add("pose_convention", conv, _why(s, "pose_convention", bw))
    pr.add("home", pose_values(sv.home, conv), f"read from the robot (joints {q} deg)")
    pr.add("axis_distance_mm", d.axis_distance_mm, "designed: as long as the box allows, at most 300 mm")
    pr.add("tcp_poses", [pose_values(p, conv) for p in d.tcp],
           f"designed: turns about the reflector's axis, tilts up to {d.tcp_tilt_deg:g}°, within "
           f"{d.tcp_spread_mm:g} mm of home")
    pr.add("sample_poses", [pose_values(p, conv) for p in d.sample],
           "designed: spread over the box, home orientation")
    if d.verify:
        pr.add("verify_poses", [pose_values(p, conv) for p in d.verify],
               f"designed: spread over the box's inner {d.verify_share:g} around home, home orientation")
    tables.append(pr)
    if isinstance(kinematics, Table):  # the design's own reading of the table (kinposes.design_table)
        tables.append(kinematics)
    elif kinematics is not None:
        tables.append(kinposes.poses_table(kinematics, [pose_values(p, conv) for p in kinematics.poses],
                                           bw, _base(s, "procedure.kinematics")))
    st = _base(s, "procedure.settle")
    tables += raw_tables("procedure.settle", st or {"dwell_s": 0.5, "timeout_s": 30.0, "n_avg": 10},
                         f"settling before each measurement ({bw if st else 'default'})")
    so = _base(s, "solver")
    sv_t = {k: v for k, v in so.items() if not isinstance(v, dict)} or {
        "method": "optimal", "tolerance_mm": 0.5, "monte_carlo": 0}
    tables += raw_tables("solver", sv_t, f"the solver ({bw if so else 'default'})")
    from robcal.kinematics import REPEATABILITY_MM

    rep = round(REPEATABILITY_MM.get(s.model, 0.05) / 3.62, 4)
    noise = so.get("noise") or {"range_sigma_mm": 0.006, "angle_sigma_urad": 5.0,
                                "repeatability_sigma_mm": rep}
    source = bw if so.get("noise") else "default: an AT500-class tracker, the maker's RP / 3.62"
    tables += raw_tables("solver.noise", noise,
                         f"the tracker's noise (1σ) and the arm's repeatability ({source})")
    errors = so.get("robot_errors") or {"joint_offset_sigma_deg": 0.01, "link_error_sigma_mm": 0.1}
    tables += raw_tables("solver.robot_errors", errors, "the uncalibrated arm's geometry, type-B prior (1σ) "
                         f"({bw if so.get('robot_errors') else 'default'})")
    if s.mock is not None:
        tables += raw_tables("mock", s.mock, f"the simulated cell, copied from {s.source} (dry-run only)")
    header = [f"robcal site configuration for {out_name}, written by `robcal init` on "
              f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} from {s.source}.",
              "Every value says where it came from: read (from the robot), measured (by the tracker),",
              "designed (by robcal init around home), default (robcal's), asked (given to robcal init, or",
              f"taken from its --dry-run config). The tracker stood {sv.distance_mm / 1000:.3f} m from the "
              "reflector at home.",
              f"The design took the reflector at {np.round(s.tcp_guess_mm, 1).tolist()} mm on the flange "
              f"({s.tcp_why}) with its axis "
              + (f"along {np.round(s.facing_flange, 3).tolist()} (asked)" if s.facing_flange is not None
                 else "towards the tracker at home (default)") + "; every target was checked for",
              "reach, joint limits and speeds, the box, and the tracker's range and line of sight.",
              *(["Every target was visited once at low speed and seen by the tracker (--check-sight)."]
                if s.check_sight else []),
              *(kinposes.gain_comment(kinematics) if isinstance(kinematics, kinposes.Designed) else []),
              "PREDICTED"]
    return render(header, tables)


__all__ = ["Commissioned", "Settings", "commission", "pose_values", "predicted_line"]
