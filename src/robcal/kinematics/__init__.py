"""Robot kinematic models production code and the mocks share (mm, rad).

The nominal arms robcal knows, by short name (``[robot].model``, ``[mock.robot].model``):
forward kinematics (``fk`` → ``base_from_flange``), the geometric Jacobian, joint limits, maximum
joint speeds, the data sheets' repeatability, and inverse kinematics nearest a seed (closed form
where the arm has one, with the numeric polish near the wrist singularity). The pre-flight, the
uncertainty budget and the simulated cell all use these; the simulated cell adds only what is
simulated (an arm with drawn geometric errors, :mod:`robcal.mocks.cell.kinematics`).

A new robot model: one module here with a ``name() -> Kinematics`` constructor (and, if the arm
has one, its :data:`~robcal.kinematics.chain.ClosedForm` IK), plus a line in :data:`MODELS` and
:data:`REPEATABILITY_MM`. Imports numpy, :mod:`robcal.geometry` and :mod:`robcal.errors` only.
"""

from __future__ import annotations

from collections.abc import Callable

from robcal.kinematics.chain import IK_TOL_MM, IK_TOL_RAD, ClosedForm, Kinematics
from robcal.kinematics.kr16 import kr16_2
from robcal.kinematics.piper import piper
from robcal.kinematics.ur import ur5e

#: Constructors of the nominal arms by short name.
MODELS: dict[str, Callable[[], Kinematics]] = {"kr16_2": kr16_2, "piper": piper, "ur5e": ur5e}

#: ISO 9283 pose repeatability RP of the real arms (data sheets), mm.
REPEATABILITY_MM = {"kr16_2": 0.04, "piper": 0.1, "ur5e": 0.03}


def nominal(model: str) -> Kinematics:
    """The nominal arm by short name ("kr16_2", "ur5e"); ValueError naming the known ones."""
    try:
        return MODELS[model]()
    except KeyError:
        raise ValueError(f"unknown robot model {model!r}; known: {', '.join(sorted(MODELS))}") from None


__all__ = ["IK_TOL_MM", "IK_TOL_RAD", "MODELS", "REPEATABILITY_MM", "ClosedForm", "Kinematics", "kr16_2",
           "nominal", "piper", "ur5e"]
