"""The run configuration: one strict TOML file per setup, loaded into frozen dataclasses.

Sections: ``[run]``, ``[tracker]``, ``[robot]``, ``[safety]``, ``[procedure]``, ``[solver]`` and,
for a dry-run, ``[mock]`` (the simulated cell, validated by :mod:`robcal.mocks.cell`). Unknown
keys and bad values raise :class:`~robcal.errors.ConfigError` naming the file, the key and what
was expected. The configuration's hash (SHA-256 of a canonical JSON dump of the parsed tables,
so comments and layout do not matter) goes into the journal; a resume against a changed
configuration is refused. Poses in ``[procedure]`` are flange poses in the robot base frame in
the convention named by ``pose_convention`` (default KUKA: X, Y, Z mm, A, B, C degrees).
"""

from __future__ import annotations

import copy
import hashlib
import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from robcal.drivers.robot import SafetyEnvelope
from robcal.drivers.tracker import Environment, Reflector
from robcal.errors import ConfigError
from robcal.solver.poses import Pose, fanuc_wpr_deg_to_matrix, quat_wxyz_to_matrix

POSE_CONVENTIONS = ("kuka_abc_deg", "fanuc_wpr_deg", "ur_rotvec_mm_rad", "quat_wxyz")


class _Table:
    """A strict view on one TOML table: every key must be taken, leftovers are errors."""

    def __init__(self, data: Any, where: str, file: str) -> None:
        if not isinstance(data, dict):
            raise ConfigError(f"{file}: {where} must be a table, got {type(data).__name__}")
        self.data = dict(data)
        self.where = where
        self.file = file
        self.taken: set[str] = set()

    def err(self, key: str, expected: str, got: Any = None) -> ConfigError:
        got_s = "" if got is None else f", got {got!r}"
        return ConfigError(f"{self.file}: {self.where}.{key}: expected {expected}{got_s}")

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = None) -> Any:
        self.taken.add(key)
        return self.data.get(key, default)

    def str(self, key: str, default: str | None = None, choices: tuple[str, ...] | None = None) -> str:
        v = self.raw(key, default)
        if v is None:
            raise self.err(key, "a string (required)")
        if not isinstance(v, str):
            raise self.err(key, "a string", v)
        if choices is not None and v not in choices:
            raise self.err(key, f"one of {', '.join(choices)}", v)
        return v

    def num(self, key: str, default: float | None = None, *, lo: float | None = None,
            hi: float | None = None, lo_open: bool = False) -> float:
        v = self.raw(key, default)
        if v is None:
            raise self.err(key, "a number (required)")
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(key, "a finite number", v)
        if lo is not None and (v < lo or (lo_open and v == lo)):
            raise self.err(key, f"a number {'>' if lo_open else '>='} {lo:g}", v)
        if hi is not None and v > hi:
            raise self.err(key, f"a number <= {hi:g}", v)
        return float(v)

    def int(self, key: str, default: int | None = None, *, lo: int | None = None) -> int:
        v = self.raw(key, default)
        if v is None:
            raise self.err(key, "an integer (required)")
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, "an integer", v)
        if lo is not None and v < lo:
            raise self.err(key, f"an integer >= {lo}", v)
        return v

    def bool(self, key: str, default: bool | None = None) -> bool:
        v = self.raw(key, default)
        if not isinstance(v, bool):
            raise self.err(key, "true or false", v)
        return v

    def vec(self, key: str, n: int, default: Any = None) -> tuple[float, ...]:
        v = self.raw(key, default)
        if v is None:
            raise self.err(key, f"a list of {n} numbers (required)")
        return self._vec(key, v, n)

    def _vec(self, key: str, v: Any, n: int) -> tuple[float, ...]:
        if (not isinstance(v, list) or len(v) != n
                or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in v)
                or not all(math.isfinite(x) for x in v)):
            raise self.err(key, f"a list of {n} finite numbers", v)
        return tuple(float(x) for x in v)

    def vec_list(self, key: str, n: int) -> list[tuple[float, ...]]:
        v = self.raw(key, [])
        if not isinstance(v, list):
            raise self.err(key, f"a list of [{n} numbers] entries", v)
        out = []
        for i, item in enumerate(v):
            if (not isinstance(item, list) or len(item) != n
                    or not all(isinstance(x, int | float) and not isinstance(x, bool) for x in item)):
                raise self.err(f"{key}[{i}]", f"a list of {n} numbers", item)
            out.append(tuple(float(x) for x in item))
        return out

    def sub(self, key: str, default: dict[str, Any] | None = None) -> _Table:
        self.taken.add(key)
        if key not in self.data:
            if default is None:
                raise ConfigError(f"{self.file}: missing table {self.where}.{key}")
            return _Table(default, f"{self.where}.{key}", self.file)
        return _Table(self.data[key], f"{self.where}.{key}", self.file)

    def rest(self) -> dict[str, Any]:
        """All not-yet-taken keys (for option tables forwarded to a driver)."""
        out = {k: v for k, v in self.data.items() if k not in self.taken}
        self.taken.update(out)
        return out

    def done(self) -> None:
        extra = sorted(set(self.data) - self.taken)
        if extra:
            known = ", ".join(sorted(self.taken)) or "(none)"
            raise ConfigError(f"{self.file}: {self.where}: unknown key(s) {', '.join(extra)}; "
                              f"known keys here: {known}")


@dataclass(frozen=True)
class TrackerConfig:
    driver: str
    options: dict[str, Any]
    reflector: Reflector
    environment: Environment | None
    measure_duration_s: float
    max_retries: int
    timeout_s: float


@dataclass(frozen=True)
class RobotConfig:
    driver: str
    options: dict[str, Any]
    model: str | None
    speed_mm_s: float
    accel_mm_s2: float | None
    move_timeout_s: float


@dataclass(frozen=True)
class SettleConfig:
    dwell_s: float
    timeout_s: float
    pos_tol_mm: float
    ang_tol_rad: float
    n_avg: int


@dataclass(frozen=True)
class GenerateConfig:
    """A request to generate poses: ``count`` targets inside ``region_min_mm``..``region_max_mm``
    (base frame) with flange tilts up to ``tilt_deg`` from the home orientation and, for TCP
    poses, turns up to ``spin_deg`` about the flange axis."""

    count: int
    region_min_mm: tuple[float, float, float]
    region_max_mm: tuple[float, float, float]
    tilt_deg: float
    seed: int
    spin_deg: float = 90.0


@dataclass(frozen=True)
class ProcedureConfig:
    pose_convention: str
    home: Pose
    axis_distance_mm: float
    tcp_poses: tuple[Pose, ...]
    tcp_generate: GenerateConfig | None
    sample_poses: tuple[Pose, ...]
    sample_generate: GenerateConfig | None
    verify_poses: tuple[Pose, ...]
    verify_generate: GenerateConfig | None
    repeats: int
    settle: SettleConfig
    pause_between_s: float


@dataclass(frozen=True)
class NoiseConfig:
    """Tracker noise for the fit: isotropic ``sigma_mm`` or range + angle σ (1σ)."""

    sigma_mm: float | None = None
    range_sigma_mm: float | None = None
    angle_sigma_rad: float | None = None
    repeatability_sigma_mm: float = 0.0  # the robot's pose repeatability, isotropic, per axis


@dataclass(frozen=True)
class RobotErrorPrior:
    """The robot's kinematic errors for the uncertainty budget (1σ; see procedure/budget.py)."""

    joint_offset_sigma_deg: float
    link_error_sigma_mm: float
    axis_tilt_sigma_deg: float
    draws: int


@dataclass(frozen=True)
class SolverConfig:
    method: str
    noise: NoiseConfig | None
    reject_outliers: bool
    tolerance_mm: float
    monte_carlo: int
    seed: int
    robot_errors: RobotErrorPrior | None = None


@dataclass(frozen=True)
class RunConfig:
    path: str
    name: str
    tracker: TrackerConfig
    robot: RobotConfig
    safety: SafetyEnvelope
    procedure: ProcedureConfig
    solver: SolverConfig
    mock: dict[str, Any] | None
    raw: dict[str, Any] = field(repr=False)
    sha256: str = ""

    def with_addresses(self, tracker_options: dict[str, Any],
                       robot_options: dict[str, Any]) -> RunConfig:
        """A copy whose driver options are updated (the dry-run points them at the mocks).
        The hash stays the one of the file, so a dry-run can be resumed against new mocks."""
        t = TrackerConfig(**{**vars(self.tracker), "options": {**self.tracker.options,
                                                                **tracker_options}})
        r = RobotConfig(**{**vars(self.robot), "options": {**self.robot.options, **robot_options}})
        return RunConfig(**{**{k: getattr(self, k) for k in self.__dataclass_fields__},
                            "tracker": t, "robot": r})


def _pose_parser(convention: str, t: _Table) -> Callable[[str, Any], Pose]:
    def parse(key: str, v: Any) -> Pose:
        n = 7 if convention == "quat_wxyz" else 6
        vals = t._vec(key, v, n)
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
            raise t.err(key, f"a pose in {convention}: {exc}", v) from exc

    return parse


def _poses(t: _Table, key: str, parse: Callable[[str, Any], Pose]) -> tuple[Pose, ...]:
    v = t.raw(key, [])
    if not isinstance(v, list):
        raise t.err(key, "a list of poses", v)
    return tuple(parse(f"{key}[{i}]", item) for i, item in enumerate(v))


def _generate(t: _Table, key: str, seed: int) -> GenerateConfig | None:
    if not t.has(key):
        return None
    g = t.sub(key)
    out = GenerateConfig(
        count=g.int("count", lo=1),
        region_min_mm=g.vec("region_min_mm", 3),  # type: ignore[arg-type]
        region_max_mm=g.vec("region_max_mm", 3),  # type: ignore[arg-type]
        tilt_deg=g.num("tilt_deg", 0.0, lo=0.0, hi=90.0),
        seed=g.int("seed", seed),
        spin_deg=g.num("spin_deg", 90.0, lo=0.0, hi=180.0),
    )
    g.done()
    if any(a >= b for a, b in zip(out.region_min_mm, out.region_max_mm, strict=True)):
        raise g.err("region_min_mm", "each component below region_max_mm")
    return out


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
    p = Path(path)
    file = str(p)
    try:
        text = p.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{file}: cannot read: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{file}: not valid TOML: {exc}") from exc
    return parse_config(data, file=file)


def parse_config(data: dict[str, Any], *, file: str = "<config>") -> RunConfig:
    top = _Table(data, "top level", file)

    run = top.sub("run", {})
    run.where = "[run]"
    name = run.str("name", Path(file).stem)
    run_seed = run.int("seed", 0, lo=0)
    run.done()

    tr = top.sub("tracker")
    tr.where = "[tracker]"
    refl = tr.sub("reflector", {})
    reflector = Reflector(name=refl.str("name", "RRR1.5"),
                          constant_mm=refl.num("constant_mm", 0.0),
                          diameter_mm=refl.num("diameter_mm", 38.1, lo=0.0, lo_open=True))
    refl.done()
    environment = None
    if tr.has("environment"):
        env = tr.sub("environment")
        environment = Environment(temperature_c=env.num("temperature_c", 20.0, lo=-30, hi=60),
                                  pressure_hpa=env.num("pressure_hpa", 1013.25, lo=500, hi=1200),
                                  humidity_pct=env.num("humidity_pct", 50.0, lo=0, hi=100))
        env.done()
    tracker = TrackerConfig(
        driver=tr.str("driver"),
        options=dict(tr.sub("options", {}).rest()),
        reflector=reflector,
        environment=environment,
        measure_duration_s=tr.num("measure_duration_s", 1.0, lo=0.0),
        max_retries=tr.int("max_retries", 3, lo=0),
        timeout_s=tr.num("timeout_s", 30.0, lo=0.0, lo_open=True),
    )
    tr.done()

    rb = top.sub("robot")
    rb.where = "[robot]"
    robot = RobotConfig(
        driver=rb.str("driver"),
        options=dict(rb.sub("options", {}).rest()),
        model=rb.raw("model", None),
        speed_mm_s=rb.num("speed_mm_s", 100.0, lo=0.0, lo_open=True),
        accel_mm_s2=(rb.num("accel_mm_s2", lo=0.0, lo_open=True) if rb.has("accel_mm_s2")
                     else None),
        move_timeout_s=rb.num("move_timeout_s", 120.0, lo=0.0, lo_open=True),
    )
    if robot.model is not None and not isinstance(robot.model, str):
        raise rb.err("model", "a robot model name such as \"kr16_2\"", robot.model)
    rb.done()

    sf = top.sub("safety")
    sf.where = "[safety]"
    limits = None
    if sf.has("joint_limits_deg"):
        lim = sf.vec_list("joint_limits_deg", 2)
        limits = tuple((math.radians(a), math.radians(b)) for a, b in lim)
    safety = SafetyEnvelope(
        box_min_mm=sf.vec("box_min_mm", 3),  # type: ignore[arg-type]
        box_max_mm=sf.vec("box_max_mm", 3),  # type: ignore[arg-type]
        max_linear_speed_mm_s=sf.num("max_linear_speed_mm_s", lo=0.0, lo_open=True),
        max_angular_speed_rad_s=math.radians(sf.num("max_angular_speed_deg_s", 30.0, lo=0.0,
                                                    lo_open=True)),
        max_joint_speed_rad_s=math.radians(sf.num("max_joint_speed_deg_s", 30.0, lo=0.0,
                                                  lo_open=True)),
        max_step_mm=sf.num("max_step_mm", 2000.0, lo=0.0, lo_open=True),
        joint_limits_rad=limits,
    )
    sf.done()
    if any(a >= b for a, b in zip(safety.box_min_mm, safety.box_max_mm, strict=True)):
        raise ConfigError(f"{file}: [safety].box_min_mm: expected each component below box_max_mm")
    if robot.speed_mm_s > safety.max_linear_speed_mm_s:
        raise ConfigError(f"{file}: [robot].speed_mm_s: expected <= [safety].max_linear_speed_mm_s "
                          f"({safety.max_linear_speed_mm_s:g}), got {robot.speed_mm_s:g}")

    pr = top.sub("procedure")
    pr.where = "[procedure]"
    conv = pr.str("pose_convention", "kuka_abc_deg", POSE_CONVENTIONS)
    parse = _pose_parser(conv, pr)
    if not pr.has("home"):
        raise pr.err("home", "the home flange pose (required)")
    home = parse("home", pr.raw("home"))
    st = pr.sub("settle", {})
    settle = SettleConfig(dwell_s=st.num("dwell_s", 0.5, lo=0.0),
                          timeout_s=st.num("timeout_s", 30.0, lo=0.0, lo_open=True),
                          pos_tol_mm=st.num("pos_tol_mm", 0.01, lo=0.0, lo_open=True),
                          ang_tol_rad=math.radians(st.num("ang_tol_deg", 0.001, lo=0.0, lo_open=True)),
                          n_avg=st.int("n_avg", 10, lo=1))
    st.done()
    procedure = ProcedureConfig(
        pose_convention=conv,
        home=home,
        axis_distance_mm=pr.num("axis_distance_mm", 300.0, lo=0.0, lo_open=True),
        tcp_poses=_poses(pr, "tcp_poses", parse),
        tcp_generate=_generate(pr, "tcp_generate", run_seed),
        sample_poses=_poses(pr, "sample_poses", parse),
        sample_generate=_generate(pr, "sample_generate", run_seed + 1),
        verify_poses=_poses(pr, "verify_poses", parse),
        verify_generate=_generate(pr, "verify_generate", run_seed + 2),
        repeats=pr.int("repeats", 1, lo=1),
        settle=settle,
        pause_between_s=pr.num("pause_between_s", 0.0, lo=0.0),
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

    so = top.sub("solver", {})
    so.where = "[solver]"
    noise = None
    if so.has("noise"):
        nz = so.sub("noise")
        rep = nz.num("repeatability_sigma_mm", 0.0, lo=0.0)
        if nz.has("sigma_mm"):
            noise = NoiseConfig(sigma_mm=nz.num("sigma_mm", lo=0.0, lo_open=True),
                                repeatability_sigma_mm=rep)
        else:
            noise = NoiseConfig(range_sigma_mm=nz.num("range_sigma_mm", lo=0.0, lo_open=True),
                                angle_sigma_rad=nz.num("angle_sigma_urad", lo=0.0, lo_open=True) * 1e-6,
                                repeatability_sigma_mm=rep)
        nz.done()
    robot_errors = None
    if so.has("robot_errors"):
        re_ = so.sub("robot_errors")
        robot_errors = RobotErrorPrior(
            joint_offset_sigma_deg=re_.num("joint_offset_sigma_deg", lo=0.0),
            link_error_sigma_mm=re_.num("link_error_sigma_mm", lo=0.0),
            axis_tilt_sigma_deg=re_.num("axis_tilt_sigma_deg", 0.0, lo=0.0),
            draws=re_.int("draws", 300, lo=20))
        re_.done()
    solver = SolverConfig(
        method=so.str("method", "optimal", ("optimal", "cayley", "kabsch")),
        noise=noise,
        reject_outliers=so.bool("reject_outliers", False),
        tolerance_mm=so.num("tolerance_mm", 0.5, lo=0.0, lo_open=True),
        monte_carlo=so.int("monte_carlo", 0, lo=0),
        seed=so.int("seed", run_seed, lo=0),
        robot_errors=robot_errors,
    )
    so.done()
    if robot_errors is not None and robot.model is None:
        raise ConfigError(f"{file}: [solver.robot_errors] needs [robot].model (the nominal kinematic "
                          "model the errors perturb)")

    mock = None
    if top.has("mock"):
        mock = copy.deepcopy(top.raw("mock"))
        if not isinstance(mock, dict):
            raise ConfigError(f"{file}: [mock] must be a table")
    top.done()

    return RunConfig(path=file, name=name, tracker=tracker, robot=robot, safety=safety,
                     procedure=procedure, solver=solver, mock=mock, raw=data,
                     sha256=_canonical_hash(data))
