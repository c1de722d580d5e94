"""The identified model put to use, closed-loop: fresh targets commanded as they are and compensated.

After a run with ``[procedure.kinematics]`` has been solved, :func:`closed_loop` takes
``count`` fresh verification targets (the ``[procedure.verify_generate]`` region, another seed:
none of them was measured before), each a flange pose ``W`` in the tracker frame. It commands
each twice and measures the reflector with the tracker:

- **as they are**: the pose in the base frame of the run's base + TCP calibration
  (``T_fit⁻¹ W``), commanded unchanged, as a controller on its nominal model is used today; the
  reflector is expected at ``W · tcp_fit``;
- **compensated**: the pose in the identified model's base frame (``T_id⁻¹ W``), through
  :func:`robcal.procedure.outputs.compensate.compensate_poses` (what ``robcal compensate``
  writes); the reflector is expected at ``W · tcp_id``.

Both RMSEs of measured − expected go into result.json ``closed_loop`` with the noise floor: the
expected RMSE that the tracker noise alone gives at those points, √(mean trace Σ), and with the
arm's repeatability added (no compensation removes either). The moves are checked by the same
pre-flight as the run's (safety box, reach, step, correction range) before anything moves;
every measurement is journaled (``RUN_DIR/closed_loop/journal.jsonl``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from robcal.errors import ConfigError
from robcal.geometry import Pose
from robcal.procedure.design.generate import Target, generate_positions
from robcal.procedure.design.reach import ArmReach
from robcal.procedure.outputs.compensate import compensate_poses, load_model
from robcal.procedure.outputs.formats import write_json
from robcal.procedure.outputs.report import write_report
from robcal.procedure.outputs.result import noise_model, tracker_noise
from robcal.procedure.run.plans import Plan, measure_at
from robcal.procedure.run.preflight import preflight_with
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.steps import MeasuredPoint, Move, Note

#: the fresh targets' seed: the verification's seed + this (never the run's own points)
SEED_OFFSET = 1000
PHASES = ("as_is", "compensated")


@dataclasses.dataclass(frozen=True)
class LoopTargets:
    world: list[Pose]  # W: flange poses, tracker frame
    as_is: list[Pose]  # commanded unchanged (base + TCP calibration's base frame)
    compensated: list[Pose]  # commands for the identified arm
    expected_as_is: np.ndarray  # (n, 3) reflector, tracker frame
    expected_compensated: np.ndarray


def loop_targets(cfg: RunConfig, run_dir: Path, count: int, accept: Callable[[Pose], bool]) -> LoopTargets:
    """The fresh targets, generated in ``[procedure.verify_generate]``'s region and screened with
    ``accept`` (the run's reach filter), as they are and compensated."""
    gen = cfg.procedure.verify_generate
    if gen is None:
        raise ConfigError(f"{cfg.path}: the closed-loop check needs [procedure.verify_generate] (its region)")
    res = _result(run_dir)
    t_fit = Pose.from_matrix(np.asarray(res["tracker_from_base"], dtype=float))
    tcp_fit = np.asarray(res["tcp_mm"], dtype=float)
    kin = res["kinematics"]
    tcp_id = np.asarray(kin["tcp_mm"], dtype=float)
    model = load_model(run_dir)
    fresh = dataclasses.replace(gen, count=count, seed=gen.seed + SEED_OFFSET)
    base = generate_positions(fresh, cfg.procedure.home.rotation, phase="verify", accept=accept)
    world = [t_fit @ p for p in base]
    in_id = [model.tracker_from_base.inverse() @ w for w in world]
    comp = compensate_poses(model, in_id, [f"fresh[{i}]" for i in range(len(in_id))])
    return LoopTargets(world, base, comp.commands, np.array([w.apply(tcp_fit) for w in world]),
                       np.array([w.apply(tcp_id) for w in world]))


def _result(run_dir: Path) -> dict[str, Any]:
    from robcal.procedure.outputs.exports import load_result

    return load_result(run_dir)[0]


def loop_plan(cfg: RunConfig, lt: LoopTargets) -> Plan:
    proc, speed = cfg.procedure, cfg.robot.speed_mm_s
    points: list[MeasuredPoint] = []
    yield Note(f"closed loop: {len(lt.as_is)} fresh targets, each commanded as it is and compensated")
    yield Move(proc.home, "home (closed loop)", speed)
    for i, (a, c) in enumerate(zip(lt.as_is, lt.compensated, strict=True)):
        points += yield from measure_at(Target("as_is", i, a), proc, speed)
        points += yield from measure_at(Target("compensated", i, c), proc, speed)
    yield Move(proc.home, "home (closed loop end)", speed)
    return points


def noise_floor(cfg: RunConfig, points_mm: np.ndarray, reading_sigma_mm: float) -> dict[str, float]:
    """Expected RMSE (mm) of measured − true at ``points_mm`` (tracker frame) from the noise alone:
    √(mean trace Σ) with the tracker's noise, and with the arm's repeatability and reading too."""
    out: dict[str, float] = {}
    for key, nm in (("tracker_noise_rmse_mm", tracker_noise(cfg)),
                    ("noise_floor_rmse_mm", noise_model(cfg, reading_sigma_mm))):
        if nm is None:
            out[key] = float("nan")
            continue
        cov = nm.covariance(points_mm)
        out[key] = float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2))))
    return out


Session = Callable[[Callable[[], Plan], Path], list[MeasuredPoint]]


def closed_loop(cfg: RunConfig, run_dir: str | Path, session: Session, reach: ArmReach, *,
                count: int = 20) -> dict[str, Any]:
    """Command ``count`` fresh targets as they are and compensated, measure, and add result.json
    ``closed_loop``. ``session(plan_of, journal_dir)`` runs a plan on the live devices
    (:func:`robcal.procedure.run.session.run_plan`); the plan passes the pre-flight here first.
    ``reach``: the run's (:attr:`robcal.procedure.run.session.RunOutcome.reach`): its filter
    screens the fresh targets, its limiter checks the plan."""
    run = Path(run_dir)
    lt = loop_targets(cfg, run, count, reach.accept)
    preflight_with(cfg, loop_plan(cfg, lt), reach.limiter, tcp=False)  # raises before anything moves
    points = session(lambda: loop_plan(cfg, lt), run / "closed_loop")
    by = {ph: sorted((p for p in points if p.phase == ph and p.repeat == 0), key=lambda p: p.index)
          for ph in PHASES}
    res = _result(run)
    gen = cfg.procedure.verify_generate
    section: dict[str, Any] = {
        "targets": len(lt.world), "seed": gen.seed + SEED_OFFSET if gen else None,
        "frame": "tracker; each target a flange pose W, the reflector expected at W·TCP of the model "
                 "that commands it"}
    for ph, expected in (("as_is", lt.expected_as_is), ("compensated", lt.expected_compensated)):
        got = np.array([p.tracker_mm for p in by[ph]])
        if got.shape != expected.shape:
            raise ConfigError(f"closed loop: {len(got)} of {len(expected)} {ph} points measured")
        e = np.linalg.norm(got - expected, axis=1)
        section[ph] = {"rmse_mm": float(np.sqrt(np.mean(e * e))), "max_mm": float(e.max()),
                       "errors_mm": e.tolist()}
    section.update(noise_floor(cfg, lt.expected_compensated, float(res.get("robot_reading_sigma_mm", 0.0))))
    comp = section["compensated"]["rmse_mm"]
    section["compensated_over_tracker_noise"] = comp / section["tracker_noise_rmse_mm"]
    section["compensated_over_noise_floor"] = comp / section["noise_floor_rmse_mm"]
    section["summary"] = summary_line(section)
    res["closed_loop"] = section
    write_json(res, run / "result.json")
    write_report(res, run)
    return section


def summary_line(s: dict[str, Any]) -> str:
    a, c = s["as_is"]["rmse_mm"], s["compensated"]["rmse_mm"]
    return (f"closed loop on {s['targets']} fresh targets: RMSE {a:.4f} mm commanded as they are, "
            f"{c:.4f} mm compensated with the identified model; noise floor "
            f"{s['tracker_noise_rmse_mm']:.4f} mm (tracker), {s['noise_floor_rmse_mm']:.4f} mm with the "
            f"arm's repeatability (compensated = {s['compensated_over_tracker_noise']:.2f}× / "
            f"{s['compensated_over_noise_floor']:.2f}×)")


__all__ = ["LoopTargets", "closed_loop", "loop_plan", "loop_targets", "noise_floor", "summary_line"]
