"""The run configuration's shape: the frozen dataclasses a config file is read into.

What a :class:`RunConfig` holds, section by section (``[tracker]``, ``[robot]``, ``[procedure]``,
``[solver]``, ``[check]``), with units in the field names (mm, rad, s); poses are flange poses in
the robot base frame. Reading and checking the TOML file is :mod:`robcal.procedure.setup.config`
(which every caller loads through); this module only says what the result is.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from robcal.drivers.robot import SafetyEnvelope
from robcal.drivers.tracker import Environment, Reflector
from robcal.geometry import Pose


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
    #: TCP poses only: "tcp", the ``count`` poses that minimise the predicted TCP variance;
    #: "paper", the fewest (at most ``count``) that reach the paper-style procedure's predicted
    #: uncertainty on every reported parameter (procedure/design/design.py)
    criterion: str = "tcp"


@dataclass(frozen=True)
class KinematicsConfig:
    """``[procedure.kinematics]``: identify the arm's geometric errors with the base and the TCP
    from every measured pose (procedure/outputs/kinematics.py, solver/identify.py)."""

    info_threshold: float = 10.0   # a parameter's information in prior units below this: fixed
    #: extra poses chosen for the identification (procedure/design/kindesign.py), measured after the
    #: sample points; 0 identifies from the other phases' poses alone
    count: int = 24
    region_min_mm: tuple[float, float, float] | None = None   # default: the [safety] box
    region_max_mm: tuple[float, float, float] | None = None
    tilt_deg: float = 20.0   # the flange axis within this of home's (the reflector keeps facing the tracker)
    turn_deg: float = 60.0   # the flange orientation within this of home's
    seed: int = 0
    #: candidates within this of home (mm): half of [safety].max_step_mm, so that any two of them,
    #: and home, are one allowed step apart
    radius_mm: float = float("inf")
    model: str = ""                                  # [robot].model
    prior: tuple[float, float, float] = (0.0, 0.0, 0.0)  # [solver.robot_errors]: deg, mm, deg
    #: stop adding poses once the predicted 1σ of the base translation (largest tracker axis, mm)
    #: and rotation (largest axis, arcsec) are reached; ``count`` is then the most poses allowed
    target_base_mm: float | None = None
    target_base_arcsec: float | None = None
    #: stop adding poses once the expected (median) gain over the base + TCP fit, translation and
    #: rotation, is reached (procedure/design/kingain.py)
    target_gain: float | None = None
    #: the isotropic point σ (mm per axis) the design predicts with: from [solver.noise]
    point_sigma_mm: float = 0.02
    #: the identification's poses as given (``poses``: robcal init writes the ones it designed and
    #: checked); empty: ``count`` poses are designed at run time
    poses: tuple[Pose, ...] = ()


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
    kinematics: KinematicsConfig | None = None


@dataclass(frozen=True)
class NoiseConfig:
    """Tracker noise for the fit: isotropic ``sigma_mm`` or range + angle σ (1σ)."""

    sigma_mm: float | None = None
    range_sigma_mm: float | None = None
    angle_sigma_rad: float | None = None
    repeatability_sigma_mm: float = 0.0  # the robot's pose repeatability, isotropic, per axis


@dataclass(frozen=True)
class RobotErrorPrior:
    """The robot's kinematic errors for the uncertainty budget (1σ; see procedure/outputs/budget.py)."""

    joint_offset_sigma_deg: float
    link_error_sigma_mm: float
    axis_tilt_sigma_deg: float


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
class Iso9283Config:
    """ISO 9283 pose accuracy and repeatability: the cube's five poses, ``cycles`` times."""

    cycles: int = 30
    cube_side_mm: float = 400.0
    centre: Pose | None = None     # flange pose at P1 (the cube's centre); default [procedure].home


@dataclass(frozen=True)
class CheckConfig:
    """``[check]``: what a recalibration check does besides the verification points."""

    alpha: float = 0.01             # level of the drift test
    iso9283: Iso9283Config | None = None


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
    check: CheckConfig = field(default_factory=CheckConfig)
    cell: Any = None                # MonumentsConfig (procedure/setup/monuments.py) from [cell], or None

    def with_addresses(self, tracker_options: dict[str, Any],
                       robot_options: dict[str, Any]) -> RunConfig:
        """A copy whose driver options are updated (the dry-run points them at the mocks).
        The hash stays the one of the file, so a dry-run can be resumed against new mocks."""
        t = TrackerConfig(**{**vars(self.tracker), "options": {**self.tracker.options,
                                                                **tracker_options}})
        r = RobotConfig(**{**vars(self.robot), "options": {**self.robot.options, **robot_options}})
        return RunConfig(**{**{k: getattr(self, k) for k in self.__dataclass_fields__},
                            "tracker": t, "robot": r})
