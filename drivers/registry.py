"""Drivers by short name (python-can's interface registry pattern).

``driver = "geocom"`` in a config resolves to a lazily imported ``module:Class``; names never
come from arbitrary dotted paths. Outside packages can add drivers through the entry-point
groups ``robcal.trackers`` and ``robcal.robots``. Each driver class is built with
``Class.from_options(options: dict, *, envelope=None, where="[tracker]")`` (declared on
:class:`~robcal.drivers.tracker.Tracker` and :class:`~robcal.drivers.robot.Robot`), which must
reject unknown keys with a :class:`~robcal.errors.ConfigError` naming ``where`` and the key.
The mock registry names the same devices; tests/test_registries.py keeps the two in step.

Adding a driver is one line here (docs/architecture.md, "How to add a driver"): the CLI's
``--dialect`` / ``--driver`` choices and the mock registry (:mod:`robcal.mocks.serve`) read
these tables, nothing else lists the names. A name in :data:`PLANNED_ROBOTS` is designed but not
implemented; implementing it moves the name from there into :data:`ROBOTS`.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import TYPE_CHECKING, Any, Literal

from robcal.errors import ConfigError

if TYPE_CHECKING:
    from robcal.drivers.robot import Robot
    from robcal.drivers.tracker import Tracker

Kind = Literal["tracker", "robot"]

TRACKERS: dict[str, str] = {
    "geocom": "robcal.drivers.geocom:GeoComTracker",
    "t2sa": "robcal.drivers.t2sa:T2saTracker",
}

ROBOTS: dict[str, str] = {
    "cia402-can": "robcal.drivers.cia402_can.driver:Cia402Robot",
    "kuka-rsi": "robcal.drivers.kuka_rsi:KukaRsiRobot",
    "modbus": "robcal.drivers.modbus.driver:ModbusRobot",
    "piper-can": "robcal.drivers.piper_can.driver:PiperRobot",
    "ur-rtde": "robcal.drivers.ur_rtde.driver:UrRtdeRobot",
}

#: Back-ends whose mapping onto the Robot interface is designed (docs/robots.md) but which are
#: not implemented yet: naming one is a clear error, not an import failure.
PLANNED_ROBOTS: tuple[str, ...] = ("kuka-kvp",)

_GROUPS = {"tracker": "robcal.trackers", "robot": "robcal.robots"}


def _table(kind: Kind) -> dict[str, str]:
    base = dict(TRACKERS if kind == "tracker" else ROBOTS)
    for ep in entry_points(group=_GROUPS[kind]):
        base.setdefault(ep.name, ep.value)
    return base


def names(kind: Kind) -> list[str]:
    """The implemented driver names of ``kind`` (built-in and entry points), sorted: the CLI's
    ``choices``."""
    return sorted(_table(kind))


def _interface(kind: Kind) -> type[Any]:
    if kind == "tracker":
        from robcal.drivers.tracker import Tracker

        return Tracker
    from robcal.drivers.robot import Robot

    return Robot


def resolve(kind: Kind, name: str) -> type[Any]:
    """The driver class registered as ``name`` for ``kind`` ("tracker" or "robot"); it is
    checked to be a :class:`~robcal.drivers.tracker.Tracker` / :class:`~robcal.drivers.robot.Robot`
    subclass."""
    if kind not in _GROUPS:
        raise ValueError(f"kind must be 'tracker' or 'robot', not {kind!r}")
    table = _table(kind)
    if kind == "robot" and name in PLANNED_ROBOTS and name not in table:
        raise ConfigError(f"robot driver {name!r} is designed (docs/robots.md) but not implemented "
                          f"in this version; available: {', '.join(sorted(table))}")
    if name not in table:
        raise ConfigError(f"unknown {kind} driver {name!r}; known: {', '.join(sorted(table))}")
    module_name, _, cls_name = table[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        raise ConfigError(f"{kind} driver {name!r} is not available in this installation "
                          f"({exc.name} missing)") from exc
    cls = getattr(module, cls_name, None)
    base = _interface(kind)
    if not (isinstance(cls, type) and issubclass(cls, base)):
        raise ConfigError(f"{kind} driver {name!r} is registered as {table[name]!r}, which is not a "
                          f"{base.__module__}.{base.__name__} subclass")
    return cls


def open_tracker(name: str, options: dict[str, Any], *, where: str = "[tracker]") -> Tracker:
    """Build (not connect) the tracker driver ``name`` from its option table."""
    tracker: Tracker = resolve("tracker", name).from_options(options, where=where)
    return tracker


def open_robot(name: str, options: dict[str, Any], *, envelope: Any = None,
               where: str = "[robot]") -> Robot:
    """Build (not connect) the robot driver ``name`` from its option table."""
    robot: Robot = resolve("robot", name).from_options(options, envelope=envelope, where=where)
    robot.check_arrival_tolerances(where)  # no tolerance below the declared resolution and noise
    return robot
