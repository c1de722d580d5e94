"""Reading the run configuration: one strict TOML file per setup, loaded into the frozen
dataclasses of :mod:`robcal.procedure.setup.settings` (imported here too: callers take
``RunConfig`` and its parts from this module or that one alike).

Sections: ``[run]``, ``[tracker]``, ``[robot]``, ``[safety]``, ``[procedure]``, ``[solver]`` and,
for a dry-run, ``[mock]`` (the simulated cell, validated by :mod:`robcal.mocks.cell.world`). Unknown
keys and bad values raise :class:`~robcal.errors.ConfigError` naming the file, the key and what
was expected. The configuration's hash (SHA-256 of a canonical JSON dump of the parsed tables,
so comments and layout do not matter) goes into the journal; a resume against a changed
configuration is refused. Poses in ``[procedure]`` are flange poses in the robot base frame in
the convention named by ``pose_convention`` (default KUKA: X, Y, Z mm, A, B, C degrees).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from robcal.drivers.robot import SafetyEnvelope
from robcal.drivers.tracker import Environment, Reflector
from robcal.errors import ConfigError
from robcal.geometry import Pose, fanuc_wpr_deg_to_matrix, quat_wxyz_to_matrix
from robcal.procedure.setup.settings import (
    CheckConfig,
    GenerateConfig,
    Iso9283Config,
    KinematicsConfig,
    NoiseConfig,
    ProcedureConfig,
    RobotConfig,
    RobotErrorPrior,
    RunConfig,
    SettleConfig,
    SolverConfig,
    TrackerConfig,
)
from robcal.tomlcheck import Reader, read_toml, remember_source

POSE_CONVENTIONS = ("kuka_abc_deg", "fanuc_wpr_deg", "ur_rotvec_mm_rad", "quat_wxyz")


#: the tracker distance (mm) at which the pose design turns an angular σ into a point σ
DESIGN_TRACKER_DISTANCE_MM = 4000.0


def _point_sigma_mm(noise: NoiseConfig | None) -> float:
    """An isotropic per-axis point σ (mm) for the pose design, from ``[solver.noise]``: the
    repeatability with the isotropic σ, or with the polar model's range σ and its angular σ at
    :data:`DESIGN_TRACKER_DISTANCE_MM` (two transverse axes), averaged over the three axes."""
    if noise is None:
        return 0.02
    if noise.sigma_mm is not None:
        tr2 = noise.sigma_mm ** 2
    else:
        rng, ang = noise.range_sigma_mm or 0.0, (noise.angle_sigma_rad or 0.0) * DESIGN_TRACKER_DISTANCE_MM
        tr2 = (rng ** 2 + 2.0 * ang ** 2) / 3.0
    return float(math.sqrt(tr2 + noise.repeatability_sigma_mm ** 2)) or 0.02


def _pose(t: Reader, key: str, convention: str, value: Any) -> Pose:
    """One flange pose in ``convention`` (6 numbers, or 7 for quat_wxyz)."""
    n = 7 if convention == "quat_wxyz" else 6
    ok = (isinstance(value, list) and len(value) == n
          and all(isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
                  for x in value))
    if not ok:
        raise t.error(key, f"expected a list of {n} finite numbers (a {convention} pose), got {value!r}")
    vals = [float(x) for x in value]
    xyz = np.array(vals[:3])
    try:
        if convention == "kuka_abc_deg":
            return Pose.from_kuka(*vals)
        if convention == "fanuc_wpr_deg":
            return Pose(fanuc_wpr_deg_to_matrix(*vals[3:]), xyz)
        if convention == "ur_rotvec_mm_rad":
            return Pose.from_ur([*(xyz / 1000.0), *vals[3:]])
        return Pose(quat_wxyz_to_matrix(vals[3:]), xyz)
    except ValueError as exc:
        raise t.error(key, f"not a valid {convention} pose: {exc}") from exc


def _poses(t: Reader, key: str, convention: str) -> tuple[Pose, ...]:
    v = t.raw(key, [])
    if not isinstance(v, list):
        raise t.error(key, f"expected a list of poses, got {v!r}")
    return tuple(_pose(t, f"{key}[{i}]", convention, item) for i, item in enumerate(v))


def _vec3(t: Reader, key: str, default: Any = None) -> tuple[float, float, float]:
    v = t.vector(key, 3, default)
    if v is None:
        raise t.error(key, "missing (a list of 3 numbers is required)")
    return (float(v[0]), float(v[1]), float(v[2]))


def _generate(t: Reader, key: str, seed: int) -> GenerateConfig | None:
    g = t.sub(key)
    if g is None:
        return None
    out = GenerateConfig(
        count=g.integer("count", 0, min=1) if g.has("count") else _missing(g, "count"),
        region_min_mm=_vec3(g, "region_min_mm"),
        region_max_mm=_vec3(g, "region_max_mm"),
        tilt_deg=g.number("tilt_deg", 0.0, min=0.0, max=90.0),
        seed=g.integer("seed", seed),
        spin_deg=g.number("spin_deg", 90.0, min=0.0, max=180.0),
        criterion=g.choice("criterion", "tcp", ("tcp", "paper")) if key == "tcp_generate" else "tcp",
    )
    g.done()
    if any(a >= b for a, b in zip(out.region_min_mm, out.region_max_mm, strict=True)):
        raise g.error("region_min_mm", "expected each component below region_max_mm")
    return out


def _missing(t: Reader, key: str) -> Any:
    raise t.error(key, "missing (required)")


def _canonical_hash(data: dict[str, Any]) -> str:
    """SHA-256 of the parsed tables. ``[[mock.faults]]`` (the simulated world's scheduled
    events, a test harness setting) is left out, so a dry-run stopped by an injected fault can
    be resumed with the fault removed; everything else counts."""
    data = copy.deepcopy(data)
    if isinstance(data.get("mock"), dict):
        data["mock"].pop("faults", None)
    blob = json.dumps(data, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def load_config(path: str | Path) -> RunConfig:
    """Read and validate a run configuration file."""
    file = str(Path(path))
    data, source = read_toml(file, "the run configuration")
    remember_source(file, source)  # the key's line in every error about this file
    return parse_config(data, file=file, source=source)


def parse_config(data: dict[str, Any], *, file: str = "<config>",
                 source: str | None = None) -> RunConfig:
    top = Reader(data, "", file, source)

    run = top.sub("run") or Reader({}, "[run]", file)
    name = run.string("name", Path(file).stem)
    run_seed = run.integer("seed", 0, min=0)
    run.done()

    tr = top.sub("tracker", required=True)
    assert tr is not None
    refl = tr.sub("reflector") or Reader({}, "[tracker.reflector]", file)
    reflector = Reflector(name=refl.string("name", "RRR1.5"),
                          constant_mm=refl.number("constant_mm", 0.0),
                          diameter_mm=refl.number("diameter_mm", 38.1, min=0.0, min_open=True))
    refl.done()
    environment = None
    env = tr.sub("environment")
    if env is not None:
        environment = Environment(temperature_c=env.number("temperature_c", 20.0, min=-30, max=60),
                                  pressure_hpa=env.number("pressure_hpa", 1013.25, min=500, max=1200),
                                  humidity_pct=env.number("humidity_pct", 50.0, min=0, max=100))
        env.done()
    if not tr.has("driver"):
        raise tr.error("driver", "missing (a tracker driver name such as \"geocom\" is required)")
    tracker = TrackerConfig(
        driver=tr.string("driver", ""),
        options=(tr.sub("options") or Reader({}, "[tracker.options]", file)).rest(),
        reflector=reflector,
        environment=environment,
        measure_duration_s=tr.number("measure_duration_s", 1.0, min=0.0),
        max_retries=tr.integer("max_retries", 3, min=0),
        timeout_s=tr.number("timeout_s", 30.0, min=0.0, min_open=True),
    )
    tr.done()

    rb = top.sub("robot", required=True)
    assert rb is not None
    if not rb.has("driver"):
        raise rb.error("driver", "missing (a robot driver name such as \"kuka-rsi\" is required)")
    model = rb.string("model", "") or None
    robot = RobotConfig(
        driver=rb.string("driver", ""),
        options=(rb.sub("options") or Reader({}, "[robot.options]", file)).rest(),
        model=model,
        speed_mm_s=rb.number("speed_mm_s", 100.0, min=0.0, min_open=True),
        accel_mm_s2=(rb.number("accel_mm_s2", None, min=0.0, min_open=True) if rb.has("accel_mm_s2")
                     else None),
        move_timeout_s=rb.number("move_timeout_s", 120.0, min=0.0, min_open=True),
    )
    rb.known("accel_mm_s2")
    rb.done()

    sf = top.sub("safety", required=True)
    assert sf is not None
    limits = None
    if sf.has("joint_limits_deg"):
        limits = tuple((math.radians(a), math.radians(b))
                       for a, b in sf.vector_list("joint_limits_deg", 2))
    safety = SafetyEnvelope(
        box_min_mm=_vec3(sf, "box_min_mm"),
        box_max_mm=_vec3(sf, "box_max_mm"),
        max_linear_speed_mm_s=sf.number("max_linear_speed_mm_s", None, min=0.0, min_open=True),
        max_angular_speed_rad_s=math.radians(sf.number("max_angular_speed_deg_s", 30.0, min=0.0,
                                                       min_open=True)),
        max_joint_speed_rad_s=math.radians(sf.number("max_joint_speed_deg_s", 30.0, min=0.0,
                                                     min_open=True)),
        max_step_mm=sf.number("max_step_mm", 2000.0, min=0.0, min_open=True),
        joint_limits_rad=limits,
        max_joint_accel_rad_s2=(math.radians(sf.number("max_joint_accel_deg_s2", None, min=0.0,
                                                       min_open=True))
                                if sf.has("max_joint_accel_deg_s2") else None),
    )
    sf.known("joint_limits_deg", "max_joint_accel_deg_s2")
    sf.done()
    if any(a >= b for a, b in zip(safety.box_min_mm, safety.box_max_mm, strict=True)):
        raise sf.error("box_min_mm", "expected each component below box_max_mm")
    if robot.speed_mm_s > safety.max_linear_speed_mm_s:
        raise ConfigError(f"{file}: [robot].speed_mm_s: expected <= [safety].max_linear_speed_mm_s "
                          f"({safety.max_linear_speed_mm_s:g}), got {robot.speed_mm_s:g}")

    pr = top.sub("procedure", required=True)
    assert pr is not None
    conv = pr.choice("pose_convention", "kuka_abc_deg", POSE_CONVENTIONS)
    if not pr.has("home"):
        raise pr.error("home", "missing (the home flange pose is required)")
    home = _pose(pr, "home", conv, pr.raw("home"))
    st = pr.sub("settle") or Reader({}, "[procedure.settle]", file)
    settle = SettleConfig(dwell_s=st.number("dwell_s", 0.5, min=0.0),
                          timeout_s=st.number("timeout_s", 30.0, min=0.0, min_open=True),
                          pos_tol_mm=st.number("pos_tol_mm", 0.01, min=0.0, min_open=True),
                          ang_tol_rad=math.radians(st.number("ang_tol_deg", 0.001, min=0.0,
                                                             min_open=True)),
                          n_avg=st.integer("n_avg", 10, min=1))
    st.done()
    kinematics = None
    kn = pr.sub("kinematics")
    if kn is not None:
        # poses: the identification's poses as designed (robcal init writes them out); then
        # nothing is designed at run time, so the design's own keys do not apply
        kposes = _poses(kn, "poses", conv) if kn.has("poses") else ()
        if kn.has("poses"):
            if not kposes:
                raise kn.error("poses", "expected at least one pose (or leave it out and give count)")
            for key in ("count", "region_min_mm", "region_max_mm", "tilt_deg", "turn_deg", "seed",
                        "target_base_mm", "target_base_arcsec", "target_gain"):
                if kn.has(key):
                    raise kn.error(key, "give either poses (designed already) or the design's keys "
                                        "(count, region, tilt, turn, seed, targets), not both")
        count = len(kposes) if kposes else kn.integer("count", 24, min=0)
        # default region: the safety box (every candidate is also checked against it and the reach)
        region = [_vec3(kn, "region_min_mm") if kn.has("region_min_mm") else safety.box_min_mm,
                  _vec3(kn, "region_max_mm") if kn.has("region_max_mm") else safety.box_max_mm]
        if count > 0 and any(a >= b for a, b in zip(region[0], region[1], strict=True)):
            raise kn.error("region_min_mm", "expected each component below region_max_mm")
        kinematics = KinematicsConfig(
            info_threshold=kn.number("info_threshold", 10.0, min=0.0, min_open=True), count=count,
            region_min_mm=region[0], region_max_mm=region[1],
            tilt_deg=kn.number("tilt_deg", 20.0, min=0.0, max=90.0),
            turn_deg=kn.number("turn_deg", 60.0, min=0.0, max=180.0),
            seed=kn.integer("seed", run_seed + 3),
            target_base_mm=kn.number("target_base_mm", None, min=0.0, min_open=True)
            if kn.has("target_base_mm") else None,
            target_base_arcsec=kn.number("target_base_arcsec", None, min=0.0, min_open=True)
            if kn.has("target_base_arcsec") else None,
            target_gain=kn.number("target_gain", None, min=1.0, min_open=True)
            if kn.has("target_gain") else None, poses=kposes)
        kn.known("poses", "region_min_mm", "region_max_mm", "target_base_mm", "target_base_arcsec",
                 "target_gain")
        kn.done()
    procedure = ProcedureConfig(
        pose_convention=conv,
        home=home,
        axis_distance_mm=pr.number("axis_distance_mm", 300.0, min=0.0, min_open=True),
        tcp_poses=_poses(pr, "tcp_poses", conv),
        tcp_generate=_generate(pr, "tcp_generate", run_seed),
        sample_poses=_poses(pr, "sample_poses", conv),
        sample_generate=_generate(pr, "sample_generate", run_seed + 1),
        verify_poses=_poses(pr, "verify_poses", conv),
        verify_generate=_generate(pr, "verify_generate", run_seed + 2),
        repeats=pr.integer("repeats", 1, min=1),
        settle=settle,
        kinematics=kinematics,
    )
    pr.done()
    for what, given, gen in (("tcp_poses", procedure.tcp_poses, procedure.tcp_generate),
                             ("sample_poses", procedure.sample_poses, procedure.sample_generate)):
        if given and gen:
            raise ConfigError(f"{file}: [procedure]: give either {what} or "
                              f"{what.replace('poses', 'generate')}, not both")
        if not given and not gen:
            raise ConfigError(f"{file}: [procedure]: {what} (a list of poses) or "
                              f"{what.replace('poses', 'generate')} (a table) is required")

    so = top.sub("solver") or Reader({}, "[solver]", file)
    noise = None
    nz = so.sub("noise")
    if nz is not None:
        rep = nz.number("repeatability_sigma_mm", 0.0, min=0.0)
        if nz.has("sigma_mm"):
            noise = NoiseConfig(sigma_mm=nz.number("sigma_mm", None, min=0.0, min_open=True),
                                repeatability_sigma_mm=rep)
        else:
            noise = NoiseConfig(
                range_sigma_mm=nz.number("range_sigma_mm", None, min=0.0, min_open=True),
                angle_sigma_rad=nz.number("angle_sigma_urad", None, min=0.0, min_open=True) * 1e-6,
                repeatability_sigma_mm=rep)
        nz.done()
    robot_errors = None
    re_ = so.sub("robot_errors")
    if re_ is not None:
        robot_errors = RobotErrorPrior(
            joint_offset_sigma_deg=re_.number("joint_offset_sigma_deg", None, min=0.0),
            link_error_sigma_mm=re_.number("link_error_sigma_mm", None, min=0.0),
            axis_tilt_sigma_deg=re_.number("axis_tilt_sigma_deg", 0.0, min=0.0))
        re_.done()
    solver = SolverConfig(
        method=so.choice("method", "optimal", ("optimal", "cayley", "kabsch")),
        noise=noise,
        reject_outliers=so.boolean("reject_outliers", False),
        tolerance_mm=so.number("tolerance_mm", 0.5, min=0.0, min_open=True),
        monte_carlo=so.integer("monte_carlo", 0, min=0),
        seed=so.integer("seed", run_seed, min=0),
        robot_errors=robot_errors,
    )
    so.done()
    if robot_errors is not None and robot.model is None:
        raise ConfigError(f"{file}: [solver.robot_errors] needs [robot].model (the nominal kinematic "
                          "model the errors perturb)")
    if kinematics is not None and robot_errors is None:
        raise ConfigError(f"{file}: [procedure.kinematics] needs [solver.robot_errors] (the prior σ of "
                          "the arm's errors scales the identifiability test and the fixed parameters' "
                          "budget) and [robot].model")
    if kinematics is not None and robot_errors is not None:
        kinematics = dataclasses.replace(kinematics, model=str(robot.model),
                                         radius_mm=safety.max_step_mm / 2.0, prior=(
            robot_errors.joint_offset_sigma_deg, robot_errors.link_error_sigma_mm,
            robot_errors.axis_tilt_sigma_deg), point_sigma_mm=_point_sigma_mm(noise))
        procedure = dataclasses.replace(procedure, kinematics=kinematics)

    check = _check_config(top.sub("check"), conv)
    cell = None
    if top.has("cell"):
        from robcal.procedure.setup.monuments import parse_monuments

        cell_table = top.raw("cell")

        def cell_pose(v: Any) -> Pose:
            return _pose(Reader(cell_table, "[cell]", file), "base_in_cell_approx", conv, v)

        cell = parse_monuments(cell_table, file=file, pose_of=cell_pose)

    mock = None
    if top.has("mock"):
        mock = copy.deepcopy(top.raw("mock"))
        if not isinstance(mock, dict):
            raise top.error("mock", "expected a table (the simulated cell)")
    top.known("cell", "mock")
    top.done()

    return RunConfig(path=file, name=name, tracker=tracker, robot=robot, safety=safety,
                     procedure=procedure, solver=solver, mock=mock, raw=data,
                     sha256=_canonical_hash(data), check=check, cell=cell)


def _check_config(ck: Reader | None, conv: str) -> CheckConfig:
    if ck is None:
        return CheckConfig()
    iso = None
    it = ck.sub("iso9283")
    if it is not None:
        iso = Iso9283Config(
            cycles=it.integer("cycles", 30, min=2),
            cube_side_mm=it.number("cube_side_mm", 400.0, min=0.0, min_open=True),
            centre=_pose(it, "centre", conv, it.raw("centre")) if it.has("centre") else None)
        it.known("centre")
        it.done()
    out = CheckConfig(alpha=ck.number("alpha", 0.01, min=0.0, max=0.5, min_open=True), iso9283=iso)
    ck.done()
    return out


#: The mark a shipped template puts on every line the user must fill in for their cell.
PLACEHOLDER_MARK = "FILL IN"


def placeholders(path: str | Path) -> list[str]:
    """The lines of a configuration file still marked ``FILL IN``, as ``line N [table].key``."""
    out = []
    table = ""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError):
        return out  # load_config reports an unreadable file
    for n, line in enumerate(lines, 1):
        code = line.split("#", 1)[0].strip()
        if code.startswith("["):
            table = code.strip("[]").strip()
        if PLACEHOLDER_MARK in line and code and "=" in code:  # a setting, not a prose comment
            key = code.partition("=")[0].strip()
            out.append(f"line {n} " + (f"[{table}].{key}" if table else key))
    return out


def refuse_placeholders(cfg: RunConfig) -> None:
    """Real devices: refuse a configuration that still holds template placeholders (the
    shipped site template's safety box and addresses are examples, not this cell's)."""
    marks = placeholders(cfg.path)
    if marks:
        raise ConfigError(f"{cfg.path}: still has {len(marks)} placeholder(s) marked {PLACEHOLDER_MARK}: "
                          f"{', '.join(marks)}; check each value for this cell, then delete its "
                          f"{PLACEHOLDER_MARK} mark")


__all__ = ["PLACEHOLDER_MARK", "POSE_CONVENTIONS", "CheckConfig", "GenerateConfig", "Iso9283Config",
           "KinematicsConfig", "NoiseConfig", "ProcedureConfig", "RobotConfig", "RobotErrorPrior",
           "RunConfig", "SettleConfig", "SolverConfig", "TrackerConfig", "load_config", "parse_config",
           "placeholders", "refuse_placeholders"]
