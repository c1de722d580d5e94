"""``robcal run`` (real devices) and ``robcal dry-run`` (the same procedure against the mocks)."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from pathlib import Path
from typing import Any

from robcal.commands.history import add_db_argument, record, refuse_bad_db, stop_recorders
from robcal.errors import RobcalError


def terminable(func: Any) -> Any:
    """While a run, dry-run or check command runs, SIGTERM arrives in the main thread as an
    interrupt (:class:`robcal.errors.Terminated`, exit 143) instead of ending the process with no
    cleanup: the runner then stops the robot and journals the stop like Ctrl-C (procedure/run/runner.py),
    and outside the runner the mocks and the folder of a refused command are cleaned up."""
    import functools

    @functools.wraps(func)
    def wrapper(args: argparse.Namespace) -> Any:
        import signal
        import threading

        from robcal.errors import Terminated

        if threading.current_thread() is not threading.main_thread():
            return func(args)

        def _raise(signum: int, frame: Any) -> None:
            raise Terminated

        prev = signal.signal(signal.SIGTERM, _raise)
        try:
            return func(args)
        finally:
            signal.signal(signal.SIGTERM, prev)

    return wrapper


def register(sub: Any, mock_sub: Any) -> None:
    p = sub.add_parser("run", help="run the calibration procedure on real devices",
                       description="Run the calibration procedure configured in CONFIG against "
                       "the real tracker and robot; write journal, measurements, result and report "
                       "into RUN_DIR.")
    p.add_argument("config", nargs="?", help="the run configuration (TOML)")
    p.add_argument("--out", metavar="RUN_DIR", help="output folder (default runs/<config>-<time>)")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue an interrupted run from its last checkpoint (CONFIG defaults to "
                        "the one the journal names)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_db_argument(p)
    p.set_defaults(func=terminable(_run))

    d = sub.add_parser("dry-run", help="run the same procedure against the mock devices",
                       description="Start the configured mocks on loopback (one simulated cell, "
                       "separate process), run the procedure through the production drivers, and "
                       "compare the result with the simulated truth.")
    d.add_argument("config", help="a run configuration with a [mock] table")
    d.add_argument("--out", metavar="RUN_DIR", help="output folder (default runs/<config>-<time>)")
    d.add_argument("--resume", action="store_true", help="continue the dry-run in --out")
    d.add_argument("--quiet", action="store_true", help="no progress bar")
    d.add_argument("--seed-noise", type=int, metavar="N",
                   help="the simulated cell's measurement-noise seed instead of [mock].seed_noise "
                        "(default: the configuration's; the same arm measured with other noise)")
    add_db_argument(d)
    d.set_defaults(func=terminable(_dry_run))
    register_report(sub)
    register_check(sub)


def refuse_simulated_monuments(cfg: Any) -> None:
    """A dry-run with [cell.monuments] needs nests in the simulated cell ([mock.monuments]), or it
    would aim at nests that are not there."""
    from robcal.errors import ConfigError

    if cfg.cell is not None and not (cfg.mock or {}).get("monuments"):
        raise ConfigError(f"{cfg.path}: [cell.monuments] but the simulated cell has none: add "
                          "[mock.monuments] (docs/cell.md) or dry-run without the [cell] table")


def _config_for_resume(run_dir: str) -> str:
    from robcal.errors import ConfigError, InputFileError
    from robcal.procedure.setup.journal import read_journal

    j = Path(run_dir) / "journal.jsonl"
    if not j.exists():
        raise ConfigError(f"{run_dir}: no journal.jsonl to resume from")
    path = read_journal(j).start.get("config_path")
    if not isinstance(path, str) or not path:
        raise InputFileError(f"{j}: line 1: the start record has no 'config_path' (the configuration "
                             "the run used); name the configuration on the command line")
    return path


def _run(args: argparse.Namespace) -> int:
    from robcal.errors import ConfigError
    from robcal.procedure.outputs.result import finish_run
    from robcal.procedure.outputs.summary import summary_lines
    from robcal.procedure.run.dryrun import default_out_dir, leave_nothing_on_refusal
    from robcal.procedure.run.session import JOURNAL, execute
    from robcal.procedure.setup.config import load_config, refuse_placeholders
    from robcal.procedure.setup.journal import refuse_foreign_resume, resume_command

    if args.resume:
        config = args.config or _config_for_resume(args.resume)
        out = Path(args.resume)
    else:
        if not args.config:
            raise ConfigError("robcal run: give a CONFIG file (or --resume RUN_DIR)")
        config = args.config
    cfg = load_config(config)
    refuse_placeholders(cfg)
    refuse_bad_db(args, out if args.resume else args.out)
    if args.resume:  # before any device is opened
        refuse_foreign_resume(out / JOURNAL, "run", cfg.sha256)
    else:
        out = Path(args.out) if args.out else default_out_dir(cfg)
    with leave_nothing_on_refusal(out), on_hardware(out):
        outcome = execute(cfg, out, resume=bool(args.resume), quiet=args.quiet,
                          resume_hint=resume_command("run", out),
                          subscribers=stop_recorders(args, "calibration", cfg.name, out))
    report = finish_run(cfg, outcome)
    for line in summary_lines(json.loads((out / "result.json").read_text())):
        print(line)
    print(f"report: {report}")
    record(args, out)
    return 0


def _cell_truth(cfg: Any) -> Any:
    """The simulated cell's truth, rebuilt from the config's [mock] table (deterministic)."""
    from robcal.mocks.serve import build_cell

    return build_cell(cfg.mock, file=cfg.path).truth


def _dry_run(args: argparse.Namespace) -> int:
    from robcal.errors import ConfigError
    from robcal.procedure.run.dryrun import default_out_dir, dry_run, leave_nothing_on_refusal
    from robcal.procedure.run.session import JOURNAL
    from robcal.procedure.setup.config import load_config
    from robcal.procedure.setup.journal import refuse_foreign_resume

    cfg = load_config(args.config)
    refuse_simulated_monuments(cfg)
    refuse_bad_db(args, args.out)
    if args.resume:
        if not args.out:
            raise ConfigError("robcal dry-run --resume: give the folder to continue with --out RUN_DIR")
        refuse_foreign_resume(Path(args.out) / JOURNAL, "dry-run", cfg.sha256)
    out = Path(args.out) if args.out else default_out_dir(cfg)
    with leave_nothing_on_refusal(out):
        report, summary = dry_run(cfg, out, truth_of=_cell_truth, resume=args.resume, quiet=args.quiet,
                                  subscribers=stop_recorders(args, "calibration", cfg.name, out),
                                  seed_noise=args.seed_noise)
    for line in summary:
        print(line)
    print(f"report: {report}")
    record(args, out)
    sys.stdout.flush()
    return 0


def register_report(sub: Any) -> None:
    p = sub.add_parser("report", help="re-solve a run folder from its journal and rewrite its outputs",
                       description="Read RUN_DIR/journal.jsonl, solve again with the [solver] options "
                       "of CONFIG (default: the configuration the journal names), and rewrite "
                       "measurements.csv, result.json and report.html. No device is touched.")
    p.add_argument("run_dir", help="a run folder with a journal.jsonl")
    p.add_argument("--config", help="configuration whose [solver] options to use")
    p.set_defaults(func=_report)


def _report(args: argparse.Namespace) -> int:
    from robcal.procedure.design.reach import arm_reach
    from robcal.procedure.outputs.result import finish_run, points_from_journal
    from robcal.procedure.run.session import RunOutcome
    from robcal.procedure.setup.config import load_config
    from robcal.procedure.setup.journal import read_journal

    run_dir = Path(args.run_dir)
    cfg = load_config(args.config or _config_for_resume(args.run_dir))
    state = read_journal(run_dir / "journal.jsonl")
    outcome = RunOutcome(out_dir=run_dir, points=points_from_journal(run_dir / "journal.jsonl"),
                         devices=state.start.get("devices", {}), findings=[], reach=arm_reach(cfg))
    extra = _kept_closed_loop(_kept_dry_run(cfg, state, run_dir), run_dir)
    print(f"report: {finish_run(cfg, outcome, extra=extra)}")
    return 0


def _kept_closed_loop(dry: Any, run_dir: Path) -> Any:
    """A re-solved dry-run keeps its closed loop (result.json ``closed_loop``: measured on the
    devices with the commands of the original solve's model, which a re-solve of the journal
    cannot repeat), marked so."""
    old: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        doc = json.loads((run_dir / "result.json").read_text(encoding="utf-8"))
        old = (doc.get("closed_loop") or {}) if isinstance(doc, dict) else {}
    if not old:
        return dry
    kept = {"closed_loop": {**old, "note": "measured with the commands of the original solve's identified "
                            "model (robcal report does not repeat the closed loop)"}}

    def extra(cal: Any, res: dict[str, Any]) -> dict[str, Any]:
        out = dry(cal, res) if callable(dry) else dict(dry or {})
        return {**out, **kept}

    return extra


def _kept_dry_run(cfg: Any, state: Any, run_dir: Path) -> Any:
    """A re-solved dry-run keeps its comparison with the truth, against the new solve: the truth
    comes from the [mock] table of CONFIG, or else of the configuration the journal names; if
    neither has one, the earlier comparison is kept as it was (marked so)."""
    from robcal.procedure.outputs.truth import dry_run_comparison
    from robcal.procedure.setup.config import load_config
    from robcal.procedure.setup.journal import journal_kind

    old: dict[str, Any] = {}
    with contextlib.suppress(OSError, ValueError):
        doc = json.loads((run_dir / "result.json").read_text(encoding="utf-8"))
        old = doc.get("dry_run") or {} if isinstance(doc, dict) else {}
    if journal_kind(state) != "dry-run" and not old:
        return None
    source = cfg if cfg.mock is not None else None
    if source is None:
        with contextlib.suppress(RobcalError, OSError):
            journal_cfg = load_config(_config_for_resume(str(run_dir)))
            source = journal_cfg if journal_cfg.mock is not None else None
    if source is None:
        return {"dry_run": {**old, "note": "from the original solve (no [mock] table to re-compare)"}} \
            if old else None
    return dry_run_comparison(_cell_truth(source), wall_time_s=old.get("wall_time_s"))


def register_check(sub: Any) -> None:
    p = sub.add_parser("check", help="scheduled recalibration check against a stored calibration",
                       description="Move to home and the CONFIG's verification points, measure, and "
                       "compare with what the stored calibration (a result.json) predicts; write "
                       "check.json, append a row to --history, exit 0 if it holds and 4 if it does "
                       "not (recalibrate).")
    p.add_argument("config", help="the run configuration (its verification points and tolerance)")
    p.add_argument("--calibration", required=True, metavar="RESULT_JSON",
                   help="the result.json of the calibration to check")
    p.add_argument("--out", metavar="DIR", help="output folder (default runs/check-<config>-<time>)")
    p.add_argument("--history", metavar="CSV", help="append the outcome to this CSV (drift log)")
    p.add_argument("--dry-run", action="store_true", help="against the config's mocks")
    p.add_argument("--seed-noise", type=int, metavar="N",
                   help="with --dry-run: the simulated cell's measurement-noise seed (default: a fresh "
                        "one per check unless [mock].seed_noise is set; check.json keeps it)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted check in --out")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true",
                   help="print the outcome as one JSON object (for a plant's MES) instead of text")
    add_db_argument(p)
    p.set_defaults(func=terminable(_check))


@contextlib.contextmanager
def on_hardware(out: Path) -> Any:
    """A run on real devices stopped by a robot fault: say where the controller's own reason is
    and what the link statistics showed (the last ``link_stats`` of the journal)."""
    from robcal.errors import DeviceTimeoutError, RobotFaultError
    from robcal.procedure.run.runner import RunStopped

    try:
        yield
    except RunStopped as exc:
        if not isinstance(exc.__cause__, RobotFaultError | DeviceTimeoutError):
            raise
        hint = "the controller's message window (KUKA smartPAD, UR log tab) says why it stopped"
        stats = _last_link_stats(out / "journal.jsonl")
        if stats:
            hint += f"; the link showed {stats}"
        raise RunStopped(f"{exc}; {hint}") from exc.__cause__


def _last_link_stats(journal: Path) -> str:
    try:
        lines = journal.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return ""
    for line in reversed(lines):
        with contextlib.suppress(ValueError):
            rec = json.loads(line)
            if (isinstance(rec, dict) and rec.get("type") == "link_stats"
                    and isinstance(rec.get("robot"), dict)):
                st = rec["robot"]
                keys = ("cycles", "late_cycles", "missed_cycles", "stale_frames", "malformed_frames",
                        "strangers", "requests", "errors", "reconnects")
                parts = [f"{k.replace('_', ' ')} {st[k]}" for k in keys if isinstance(st.get(k), int)]
                lat = st.get("latency_ms")
                if isinstance(lat, dict) and isinstance(lat.get("p99"), int | float):
                    parts.append(f"latency p99 {lat['p99']:.2f} ms")
                return ", ".join(parts)
    return ""


@contextlib.contextmanager
def explained(out: Path, started: float) -> Any:
    """A fault while the mocks ran carries the mock devices' own reason (robcal.procedure.run.dryrun)."""
    from robcal.procedure.run.dryrun import explain_mock_stop

    try:
        yield
    except RobcalError as exc:
        raise explain_mock_stop(out, exc, started) from exc.__cause__


def _check(args: argparse.Namespace) -> int:
    import time

    from robcal.errors import ConfigError
    from robcal.procedure.check.check import (
        calibration_warnings,
        check_summary_json,
        check_summary_lines,
        finish_check,
        refuse_foreign_calibration,
    )
    from robcal.procedure.outputs.formats import load_calibration
    from robcal.procedure.run.dryrun import (
        check_noise_seed,
        default_out_dir,
        leave_nothing_on_refusal,
        mocked,
    )
    from robcal.procedure.run.session import JOURNAL, execute
    from robcal.procedure.setup.config import load_config, refuse_placeholders
    from robcal.procedure.setup.journal import refuse_foreign_resume, resume_command

    # everything is validated before the first connection or move
    cfg = load_config(args.config)
    seed_noise = None
    if not args.dry_run:
        if args.seed_noise is not None:
            raise ConfigError("robcal check --seed-noise: only with --dry-run (the simulated cell's noise)")
        refuse_placeholders(cfg)
    else:
        refuse_simulated_monuments(cfg)
        seed_noise = check_noise_seed(cfg, args.seed_noise)
    calibration = load_calibration(args.calibration)
    refuse_foreign_calibration(cfg, calibration)
    warnings = calibration_warnings(cfg, calibration)
    for w in warnings:
        print(f"robcal: warning: {w}", file=sys.stderr)
    calibration["_warnings"] = warnings
    refuse_bad_db(args, args.out)
    if args.resume:
        if not args.out:
            raise ConfigError("robcal check --resume: give the folder to continue with --out DIR")
        refuse_foreign_resume(Path(args.out) / JOURNAL, "check", cfg.sha256, dry_run=args.dry_run)
    out = Path(args.out) if args.out else default_out_dir(cfg, prefix="check-")
    hint = resume_command("check", out, config=cfg.path, calibration=args.calibration,
                          dry_run=args.dry_run)
    prov = {"check": True, "calibration": str(args.calibration)}
    subs = stop_recorders(args, "check", cfg.name, out)
    started = time.time()
    with leave_nothing_on_refusal(out):
        if args.dry_run:
            with explained(out, started), mocked(cfg, out, seed_noise=seed_noise) as live:
                outcome = execute(cfg, out, resume=args.resume, quiet=args.quiet, check=True,
                                  devices_config=live, extra_provenance=prov, resume_hint=hint,
                                  subscribers=subs, calibration=calibration)
        else:
            outcome = execute(cfg, out, resume=args.resume, quiet=args.quiet, check=True,
                              extra_provenance=prov, resume_hint=hint, subscribers=subs,
                              calibration=calibration)
    noise = seed_noise if seed_noise is not None else (cfg.mock or {}).get("seed_noise")
    res, path = finish_check(cfg, outcome, calibration, args.history, simulated=args.dry_run,
                             noise_seed=noise if args.dry_run else None)
    if args.json:
        stored = record(args, out, quiet=True)
        print(json.dumps(check_summary_json(res, path, stored), allow_nan=False))
        return int(res["exit_code"])
    for line in check_summary_lines(res):
        print(line)
    print(f"details: {path}")
    record(args, out)
    return int(res["exit_code"])
