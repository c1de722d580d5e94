"""robcal.mocks: the simulated cell and the mock devices that draw from it.

``from robcal.mocks import Cell`` works; the names are imported on first use, so importing
``robcal.mocks`` (or one mock server) stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

_EXPORTS = {
    "Cell": "robcal.mocks.cell",
    "CellTruth": "robcal.mocks.cell",
    "Fault": "robcal.mocks.cell",
    "FaultInjector": "robcal.mocks.cell",
    "SimReading": "robcal.mocks.cell",
    "SimRobot": "robcal.mocks.cell",
    "SimTracker": "robcal.mocks.cell",
    "TrackerSystematics": "robcal.mocks.cell",
    "Weather": "robcal.mocks.cell",
    "polar_to_xyz": "robcal.mocks.cell",
    "xyz_to_polar": "robcal.mocks.cell",
    "SimClock": "robcal.mocks.clock",
    "Kinematics": "robcal.mocks.kinematics",
}

__all__ = [
    "Cell",
    "CellTruth",
    "Fault",
    "FaultInjector",
    "Kinematics",
    "SimClock",
    "SimReading",
    "SimRobot",
    "SimTracker",
    "TrackerSystematics",
    "Weather",
    "polar_to_xyz",
    "xyz_to_polar",
]

if TYPE_CHECKING:
    from robcal.mocks.cell import (
        Cell,
        CellTruth,
        Fault,
        FaultInjector,
        SimReading,
        SimRobot,
        SimTracker,
        TrackerSystematics,
        Weather,
        polar_to_xyz,
        xyz_to_polar,
    )
    from robcal.mocks.clock import SimClock
    from robcal.mocks.kinematics import Kinematics


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'robcal.mocks' has no attribute {name!r}")
    import importlib

    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value
