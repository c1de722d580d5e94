"""Drivers by short name (python-can's interface registry pattern).

``driver = "geocom"`` in a config resolves to a lazily imported ``module:Class``; names never
come from arbitrary dotted paths. Outside packages can add drivers through the entry-point
groups ``robcal.trackers`` and ``robcal.robots``. Each driver class is built with
``Class.from_options(options: dict, *, envelope=None, where="[tracker]")``, which must reject
unknown keys with a :class:`~robcal.errors.ConfigError` naming ``where`` and the key.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any

from robcal.errors import ConfigError

TRACKERS: dict[str, str] = {
    "geocom": "robcal.drivers.geocom:GeoComTracker",
    "t2sa": "robcal.drivers.t2sa:T2saTracker",
}

ROBOTS: dict[str, str] = {
    "kuka-rsi": "robcal.drivers.kuka_rsi:KukaRsiRobot",
}

#: Back-ends whose mapping onto the Robot interface is designed (docs/robots.md) but which are
#: not implemented yet: naming one is a clear error, not an import failure.
PLANNED_ROBOTS = ("kuka-kvp", "modbus", "ur-rtde", "piper-can", "cia402-can")


def _table(kind: str) -> dict[str, str]:
    base = dict(TRACKERS if kind == "tracker" else ROBOTS)
    group = "robcal.trackers" if kind == "tracker" else "robcal.robots"
    for ep in entry_points(group=group):
        base.setdefault(ep.name, ep.value)
    return base


def resolve(kind: str, name: str) -> type[Any]:
    """The driver class registered as ``name`` for ``kind`` ("tracker" or "robot")."""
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
    return getattr(module, cls_name)  # type: ignore[no-any-return]


def open_tracker(name: str, options: dict[str, Any], *, where: str = "[tracker]") -> Any:
    """Build (not connect) the tracker driver ``name`` from its option table."""
    return resolve("tracker", name).from_options(options, where=where)


def open_robot(name: str, options: dict[str, Any], *, envelope: Any = None,
               where: str = "[robot]") -> Any:
    """Build (not connect) the robot driver ``name`` from its option table."""
    return resolve("robot", name).from_options(options, envelope=envelope, where=where)
