"""The laser-tracker interface every tracker dialect implements.

Template method (python-can's ``recv`` / ``_recv_internal``): the public methods here do the
bookkeeping (open-state checks, timeouts, logging, error translation); a dialect implements the
``_*_internal`` hooks and does the device I/O. Units: mm and radians; the tracker frame is the
instrument's own (origin at the tracker head), right-handed, z up.
"""

from __future__ import annotations

import abc
import enum
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np
from numpy.typing import NDArray

from robcal.drivers.device import Device
from robcal.errors import ConfigError

log = logging.getLogger(__name__)


class LockState(enum.Enum):
    """Beam lock: LOCKED (tracking the reflector), PREDICTION (briefly lost, extrapolating),
    NONE (no reflector), UNKNOWN (the dialect cannot tell)."""

    LOCKED = "locked"
    PREDICTION = "prediction"
    NONE = "none"
    UNKNOWN = "unknown"


@dataclass(frozen=True)
class Environment:
    """Weather used for the refractive index. °C, hPa, % relative humidity."""

    temperature_c: float = 20.0
    pressure_hpa: float = 1013.25
    humidity_pct: float = 50.0


@dataclass(frozen=True)
class Reflector:
    """The reflector the instrument is set up for. ``constant_mm`` is the prism/SMR additive
    constant (0 for a 1.5" SMR on a tracker); ``diameter_mm`` is informative."""

    name: str = "RRR1.5"
    constant_mm: float = 0.0
    diameter_mm: float = 38.1


@dataclass(frozen=True)
class Measurement:
    """One stationary reflector measurement.

    ``xyz_mm``: reflector centre in the tracker frame (mm). ``hz_rad``, ``v_rad``,
    ``distance_mm``: the raw polar values (horizontal angle clockwise from the instrument's zero
    direction, zenith angle, slope distance) as the instrument gave them, converted to mm/rad.
    ``sigma_xyz_mm``: the instrument's own 1σ estimate per axis if it reports one, else None.
    ``warnings``: dialect-level flags carried with an accepted point (e.g. GeoCOM 1283/1284).
    Timestamps: ``t_host_s`` is ``time.time()`` (UTC epoch s) when the reply arrived,
    ``t_monotonic_s`` host monotonic, ``t_device_s`` the instrument's clock if it has one.
    """

    xyz_mm: NDArray[np.float64]
    hz_rad: float | None = None
    v_rad: float | None = None
    distance_mm: float | None = None
    sigma_xyz_mm: NDArray[np.float64] | None = None
    face: int = 1
    duration_s: float | None = 0.0  # the measurement time used; None: the instrument's own, unknown
    t_host_s: float = field(default_factory=time.time)
    t_monotonic_s: float = field(default_factory=time.monotonic)
    t_device_s: float | None = None
    environment: Environment | None = None
    lock: LockState = LockState.UNKNOWN
    status: str = "ok"
    warnings: tuple[str, ...] = ()

    def to_json(self) -> dict[str, object]:
        """A JSON-ready dict with explicit units in the key names."""
        return {
            "x_mm": float(self.xyz_mm[0]),
            "y_mm": float(self.xyz_mm[1]),
            "z_mm": float(self.xyz_mm[2]),
            "hz_rad": self.hz_rad,
            "v_rad": self.v_rad,
            "distance_mm": self.distance_mm,
            "sigma_xyz_mm": None if self.sigma_xyz_mm is None else [float(s) for s in self.sigma_xyz_mm],
            "face": self.face,
            "duration_s": self.duration_s,
            "t_host_s": self.t_host_s,
            "t_device_s": self.t_device_s,
            "environment": None if self.environment is None else vars(self.environment),
            "lock": self.lock.value,
            "status": self.status,
            "warnings": list(self.warnings),
        }


@dataclass(frozen=True)
class TrackerCapabilities:
    """What a tracker driver can do (like the robot's :class:`~robcal.drivers.robot.Capabilities`).

    ``set_environment`` / ``set_reflector``: the instrument takes the weather / the reflector
    from robcal (else it is left as set up on the instrument, and the run journals a note);
    ``point_to`` / ``search``: it can turn its head / search for the reflector (the runner's
    re-acquisition after a beam break); ``lock_state``: it reports its beam lock;
    ``search_needs_guess``: a search needs a point to search near. The default is read from
    which hooks a driver overrides; a driver whose abilities depend on the instrument (a
    data-driven dialect) overrides :attr:`Tracker.capabilities`.
    """

    set_environment: bool = False
    set_reflector: bool = False
    point_to: bool = False
    search: bool = False
    lock_state: bool = False
    search_needs_guess: bool = False


@dataclass(frozen=True)
class TrackerIdentity:
    """What the instrument says it is; goes into the run's provenance."""

    dialect: str
    model: str = ""
    serial: str = ""
    firmware: str = ""
    url: str = ""


class Tracker(Device[TrackerIdentity]):
    """A laser tracker (or a GeoCOM total station used as one).

    Use as a context manager; :meth:`close` may be called any number of times. Errors are raised,
    never returned: :class:`~robcal.errors.NoTargetError`, :class:`~robcal.errors.BeamBrokenError`,
    :class:`~robcal.errors.BusyError`, :class:`~robcal.errors.NotReadyError`,
    :class:`~robcal.errors.DeviceTimeoutError`, :class:`~robcal.errors.ProtocolError`, ...
    """

    dialect: str = "abstract"
    device_kind = "tracker"

    @classmethod
    def from_options(cls, options: dict[str, Any], *, where: str = "[tracker]") -> Self:
        """Build (not connect) the driver from its option table (``[tracker.options]``): an
        unknown key or a bad value is a :class:`~robcal.errors.ConfigError` naming ``where`` and
        the key (:func:`robcal.drivers.options.options_from_table`). The registry
        (:func:`robcal.drivers.registry.open_tracker`) builds every tracker this way; each
        registered driver implements it."""
        raise NotImplementedError(f"{cls.__name__} is not built from an option table")

    @property
    def device_name(self) -> str:
        return self.dialect

    @property
    def capabilities(self) -> TrackerCapabilities:
        """What this driver can do (default: the hooks its class overrides)."""
        cls = type(self)

        def has(hook: str) -> bool:
            return getattr(cls, hook) is not getattr(Tracker, hook)

        return TrackerCapabilities(
            set_environment=has("_set_environment_internal"),
            set_reflector=has("_set_reflector_internal"), point_to=has("_point_to_internal"),
            search=has("_search_internal"), lock_state=has("_lock_state_internal"))

    # ---- set-up ---------------------------------------------------------------------------
    def set_environment(self, env: Environment) -> None:
        self._require_open()
        self._set_environment_internal(env)

    def set_reflector(self, reflector: Reflector) -> None:
        self._require_open()
        self._set_reflector_internal(reflector)

    # ---- pointing and lock ----------------------------------------------------------------
    def point_to(self, xyz_mm: NDArray[np.float64]) -> None:
        """Turn the head towards a point in the tracker frame (mm)."""
        self._require_open()
        self._point_to_internal(np.asarray(xyz_mm, dtype=np.float64).reshape(3))

    def search(self, near_xyz_mm: NDArray[np.float64] | None = None, radius_mm: float = 50.0) -> None:
        """Search for and lock onto a reflector, optionally near a point (tracker frame, mm)."""
        self._require_open()
        near = None if near_xyz_mm is None else np.asarray(near_xyz_mm, np.float64).reshape(3)
        self._search_internal(near, radius_mm)

    def lock_state(self) -> LockState:
        self._require_open()
        return self._lock_state_internal()

    # ---- measuring ------------------------------------------------------------------------
    def measure(self, *, duration_s: float = 1.0, timeout_s: float = 30.0) -> Measurement:
        """One stationary measurement averaged over ``duration_s`` (instrument permitting).

        Raises a typed error when no valid point was taken; never returns a point without
        a distance.
        """
        self._require_open()
        if not (math.isfinite(duration_s) and duration_s >= 0 and math.isfinite(timeout_s)
                and timeout_s > 0):
            raise ConfigError(f"{self.dialect}: measure(duration_s={duration_s!r}, timeout_s={timeout_s!r}): "
                              "expected duration_s >= 0 and timeout_s > 0 seconds")
        m = self._measure_internal(duration_s, timeout_s)
        log.debug("tracker measurement %s", m.xyz_mm)
        return m

    def abort(self) -> None:
        """Abort a running operation (best effort)."""
        if self._open:
            self._abort_internal()

    # ---- hooks ----------------------------------------------------------------------------
    @abc.abstractmethod
    def _measure_internal(self, duration_s: float, timeout_s: float) -> Measurement: ...

    def _set_environment_internal(self, env: Environment) -> None:
        raise NotImplementedError(f"{self.dialect}: set_environment not supported")

    def _set_reflector_internal(self, reflector: Reflector) -> None:
        raise NotImplementedError(f"{self.dialect}: set_reflector not supported")

    def _point_to_internal(self, xyz_mm: NDArray[np.float64]) -> None:
        raise NotImplementedError(f"{self.dialect}: point_to not supported")

    def _search_internal(self, near_xyz_mm: NDArray[np.float64] | None, radius_mm: float) -> None:
        raise NotImplementedError(f"{self.dialect}: search not supported")

    def _lock_state_internal(self) -> LockState:
        return LockState.UNKNOWN

    def _abort_internal(self) -> None:
        return None
