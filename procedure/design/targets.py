"""All targets of a procedure by phase: the configured poses, or the generated ones.

:func:`resolve_targets` joins the generators (:mod:`robcal.procedure.design.generate`) and the
identification's design (:mod:`robcal.procedure.design.kindesign`); it is deterministic, so whoever needs
the run's targets or its designs again resolves them again from the config.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from robcal.geometry import Pose
from robcal.procedure.design.generate import Target, axis_targets, generate_positions, generate_tcp_poses
from robcal.procedure.design.kindesign import design_kinematics
from robcal.procedure.setup.config import ProcedureConfig


def resolve_targets(proc: ProcedureConfig, accept: Callable[[Pose], bool] | None = None, *,
                    designs: dict[str, Any] | None = None) -> dict[str, list[Target]]:
    """All targets of the procedure by phase, generated ones included (deterministic).
    ``designs`` receives the identification's pose design (``"kinematics"``) when there is one."""
    axes = axis_targets(proc.home, proc.axis_distance_mm)
    tcp = list(proc.tcp_poses) or generate_tcp_poses(
        proc.tcp_generate, proc.home, accept=accept,  # type: ignore[arg-type]
        common=[t.pose for t in axes])
    if proc.sample_poses:
        sample = list(proc.sample_poses)
    else:
        sample = generate_positions(proc.sample_generate, proc.home.rotation,  # type: ignore[arg-type]
                                    phase="sample", accept=accept)
    if proc.verify_poses:
        verify = list(proc.verify_poses)
    elif proc.verify_generate is not None:
        verify = generate_positions(proc.verify_generate, proc.home.rotation, phase="verify",
                                    accept=accept)
    else:
        verify = []
    if proc.kinematics is not None and proc.kinematics.count > 0:
        # the identification's poses, measured after the sample points (procedure/design/kindesign.py)
        kd = design_kinematics(proc.kinematics, proc.home, accept=accept,
                               common=[t.pose for t in axes] + list(tcp) + sample)
        sample = sample + kd.poses
        if designs is not None:
            designs["kinematics"] = kd
    return {
        "axis": axes,
        "tcp": [Target("tcp", i, p) for i, p in enumerate(tcp)],
        "sample": [Target("sample", i, p) for i, p in enumerate(sample)],
        "verify": [Target("verify", i, p) for i, p in enumerate(verify)],
    }


__all__ = ["resolve_targets"]
