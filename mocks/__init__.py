"""robcal.mocks: the simulated cell and the mock devices that draw from it.

``from robcal.mocks import Cell`` works; the names are imported on first use, so importing
``robcal.mocks`` (or one mock server) stays light. :data:`_EXPORTS` is the one list of them.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Every name ``robcal.mocks`` offers, and the module it comes from.
_EXPORTS = {
    "Cell": "robcal.mocks.cell.world",
    "CellTruth": "robcal.mocks.cell.world",
    "Fault": "robcal.mocks.cell.world",
    "FaultInjector": "robcal.mocks.cell.world",
    "SimReading": "robcal.mocks.cell.world",
    "SimRobot": "robcal.mocks.cell.world",
    "SimTracker": "robcal.mocks.cell.world",
    "TrackerSystematics": "robcal.mocks.cell.world",
    "Weather": "robcal.mocks.cell.world",
    "polar_to_xyz": "robcal.geometry",
    "xyz_to_polar": "robcal.geometry",
    "SimClock": "robcal.mocks.cell.clock",
    "Kinematics": "robcal.kinematics",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    mod = _EXPORTS.get(name)
    if mod is None:
        raise AttributeError(f"module 'robcal.mocks' has no attribute {name!r}")
    value = getattr(importlib.import_module(mod), name)
    globals()[name] = value
    return value
