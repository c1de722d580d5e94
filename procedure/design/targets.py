"""All targets of a procedure by phase: the configured poses, or the generated ones.

:func:`resolve_targets` draws every generated set first (:mod:`robcal.procedure.design.generate`),
then hands the TCP candidates to the design that chooses among them (A-optimal,
:mod:`robcal.procedure.design.information`, or to the paper's σ, :mod:`robcal.procedure.design.design`)
and designs the identification's poses (:mod:`robcal.procedure.design.kindesign`); it is
deterministic, so whoever needs the run's targets or its designs again resolves them again from
the config.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from robcal.geometry import Pose
from robcal.kinematics import Kinematics, nominal
from robcal.procedure.design.design import paper_design, paper_reference
from robcal.procedure.design.generate import Target, axis_targets, generate_positions, tcp_candidates
from robcal.procedure.design.information import a_optimal_tcp
from robcal.procedure.design.kindesign import design_kinematics, evaluate_kinematics
from robcal.procedure.design.tour import Tour
from robcal.procedure.setup.config import ProcedureConfig


def resolve_targets(proc: ProcedureConfig, accept: Callable[[Pose], bool] | None = None, *,
                    designs: dict[str, Any] | None = None,
                    tour: Tour | None = None, arm: Kinematics | None = None) -> dict[str, list[Target]]:
    """All targets of the procedure by phase, generated ones included (deterministic).
    ``designs`` receives the identification's pose design (``"kinematics"``) when there is one.
    ``tour`` (:mod:`robcal.procedure.design.tour`) orders the TCP poses and the sample points from
    home and the verification points from the last sample point back to home; each keeps its
    index. ``arm``: the nominal arm of ``[robot].model`` the identification's poses are designed
    for (the session's :attr:`~robcal.procedure.design.reach.ArmReach.arm`); made here from the
    model's name where not handed."""
    # generation first (pure functions of [procedure] and its seeds), then the designs that
    # choose among the generated candidates
    axes = axis_targets(proc.home, proc.axis_distance_mm)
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
    gen = proc.tcp_generate
    cands = [] if proc.tcp_poses else tcp_candidates(gen, proc.home, accept=accept)  # type: ignore[arg-type]
    axis_poses = [t.pose for t in axes]
    if proc.tcp_poses:
        tcp = list(proc.tcp_poses)
    elif gen is not None and gen.criterion == "paper":  # the fewest that reach the paper's σ
        pd = paper_design(cands, paper_reference(proc.home, axis_poses), axis_poses + sample, gen.count)
        tcp = pd.poses
        if designs is not None:
            designs["tcp"] = pd
    else:
        tcp = a_optimal_tcp(cands, gen.count, common=axis_poses)  # type: ignore[union-attr]
    if proc.kinematics is not None and proc.kinematics.count > 0:
        # the identification's poses, measured after the sample points (procedure/design/kindesign.py):
        # as given (designed by robcal init), else designed here
        common = axis_poses + list(tcp) + sample
        nom = nominal(proc.kinematics.model) if arm is None else arm
        if proc.kinematics.poses:
            kd = evaluate_kinematics(proc.kinematics, proc.kinematics.poses, nom, common=common)
        else:
            kd = design_kinematics(proc.kinematics, proc.home, nom, accept=accept, common=common)
        sample = sample + kd.poses
        if designs is not None:
            designs["kinematics"] = kd
    out = {
        "axis": axes,
        "tcp": [Target("tcp", i, p) for i, p in enumerate(tcp)],
        "sample": [Target("sample", i, p) for i, p in enumerate(sample)],
        "verify": [Target("verify", i, p) for i, p in enumerate(verify)],
    }
    if tour is not None:
        home = proc.home
        for phase, start, end in (("tcp", home, None), ("sample", home, None), ("verify", None, home)):
            ts = out[phase]
            if not ts:
                continue
            begin = start if start is not None else (out["sample"][-1].pose if out["sample"] else home)
            out[phase] = [ts[k] for k in tour([t.pose for t in ts], begin, end)]
    return out


def run_designs(proc: ProcedureConfig, targets: dict[str, Any] | None, designs: dict[str, Any] | None, *,
                accept: Callable[[Pose], bool] | None,
                arm: Kinematics | None) -> tuple[dict[str, Any] | None, dict[str, Any]]:
    """A run's targets and pose designs as its result's sections need them: as handed (the
    session's), or, where not handed them (e.g. robcal report from a journal), resolved again
    (deterministic) with the run's filter ``accept`` and nominal ``arm``: the targets when the
    procedure generates poses, the TCP design when ``[procedure.tcp_generate]`` asks for the
    paper's criterion."""
    gen, kin = proc.tcp_generate, proc.kinematics
    want_targets = targets is None and (gen is not None or (kin is not None and kin.count > 0))
    want_tcp = gen is not None and gen.criterion == "paper" and "tcp" not in (designs or {})
    if not (want_targets or want_tcp):
        return targets, dict(designs or {})
    again: dict[str, Any] = {}
    resolved = resolve_targets(proc, accept=accept, designs=again, arm=arm)
    if want_targets:
        return resolved, again
    return targets, {**(designs or {}), "tcp": again["tcp"]}


__all__ = ["resolve_targets", "run_designs"]
