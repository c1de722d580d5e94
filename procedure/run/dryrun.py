"""The dry-run: the same procedure, through the same drivers, against the mocks on loopback.

``robcal dry-run CONFIG`` starts ``robcal mock serve CONFIG --loopback`` as a separate process
(the mocks share one simulated cell there), applies the driver option overrides it prints (each
mock says how to point its driver at it: :mod:`robcal.mocks.serve`; nothing here knows a
particular driver), runs :func:`robcal.procedure.run.session.execute`, and compares the result
with the cell's truth. The caller rebuilds the truth from the config's ``[mock]`` table and
seed (the cell is deterministic), never read through a device protocol. The mock process exits when
its standard input closes, so a killed dry-run leaves no mock behind.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import os
import re
import selectors
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from robcal.errors import ConfigError, RobcalError
from robcal.procedure.setup.config import RunConfig
from robcal.procedure.setup.records import StepRecord
from robcal.procedure.setup.steps import Move

if TYPE_CHECKING:
    from robcal.procedure.design.reach import ArmReach

MOCK_READY_TIMEOUT_S = 60.0


@dataclass
class MockProcess:
    proc: subprocess.Popen[str]
    log_path: Path | None = None
    addresses: dict[str, Any] | None = None
    config_path: str | None = None

    def wait_ready(self, timeout_s: float = MOCK_READY_TIMEOUT_S) -> dict[str, Any]:
        """Wait for the child's address line (once) and return the addresses."""
        if self.addresses is not None:
            return self.addresses
        proc = self.proc
        assert proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout_s
        line = ""
        while time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            if sel.select(timeout=0.2):
                line = proc.stdout.readline()
                break
        sel.close()
        if not line:
            with contextlib.suppress(subprocess.TimeoutExpired):  # EOF on stdout: it is exiting
                proc.wait(timeout=5.0 if time.monotonic() < deadline else 0.1)
            exited = proc.poll()
            self.stop()
            err = ""
            if self.log_path and self.log_path.exists():
                tail = self.log_path.read_text(encoding="utf-8", errors="replace").strip().splitlines()
                errors = [t for t in tail if t.startswith("robcal: error: ")]
                err = errors[-1].removeprefix("robcal: error: ") if errors else (tail[-1] if tail else "")
            if exited is not None and err:
                # the mock process refused its configuration: that is a config error, say so
                raise ConfigError(err if self.config_path is None or err.startswith(self.config_path)
                                  else f"{self.config_path}: {err}")
            if exited is not None:
                raise RobcalError(f"the mock devices exited (code {exited}) before starting"
                                  + (f"; see {self.log_path}" if self.log_path else ""))
            raise RobcalError(f"the mock devices did not start within {timeout_s:g} s"
                              + (f": {err}" if err else ""))
        try:
            self.addresses = json.loads(line)
        except json.JSONDecodeError as exc:
            self.stop()
            raise RobcalError(f"unexpected first line from the mock process: {line!r}") from exc
        return self.addresses

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.close()
            except OSError:
                pass
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.terminate()
                try:
                    self.proc.wait(timeout=5)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()

    def __enter__(self) -> MockProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def start_mocks(config_path: str, *, robot_address: str | None = None,
                extra_args: list[str] | None = None, log_path: str | Path | None = None,
                wait: bool = True, loopback: bool = True) -> MockProcess:
    """Start ``robcal mock serve`` in a child process (and by default wait for its address
    line). The child's log (stderr) goes to ``log_path`` (or is discarded). ``loopback``: the
    mocks choose free loopback addresses (their JSON line's ``driver_options`` say which)."""
    # the child ends when this process closes its stdin (or dies): --exit-on-stdin-close
    args = [sys.executable, "-m", "robcal", "-v", "mock", "serve", config_path, "--json",
            "--exit-on-stdin-close"]
    if loopback:
        args.append("--loopback")
    if robot_address:
        args += ["--robot-address", robot_address]
    args += extra_args or []
    log_fh = open(log_path, "a", encoding="utf-8") if log_path else subprocess.DEVNULL
    try:
        proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                stderr=log_fh, text=True, env=dict(os.environ))
    finally:
        if log_path:
            log_fh.close()  # type: ignore[union-attr]
    mp = MockProcess(proc, Path(log_path) if log_path else None, config_path=str(config_path))
    if wait:
        mp.wait_ready()
    return mp


#: Run folders this process made (:func:`default_out_dir`): a refusal removes them again.
_MADE: set[Path] = set()


def default_out_dir(cfg: RunConfig, *, prefix: str = "") -> Path:
    """A new run folder ``runs/<prefix><config>-<time>``, made here and exclusively (``os.mkdir``):
    two commands started in the same second get ``…-<time>`` and ``…-<time>-2`` (then -3, …),
    never one folder. The one place that names default run folders (run, dry-run, check)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    base = Path("runs") / f"{prefix}{Path(cfg.path).stem}-{stamp}"
    base.parent.mkdir(parents=True, exist_ok=True)
    n = 1
    while True:
        path = base if n == 1 else base.with_name(f"{base.name}-{n}")
        try:
            os.mkdir(path)
        except FileExistsError:
            n += 1
            continue
        _MADE.add(path.resolve())
        return path


class MockedDevices:
    """The config's mocks, started in a child process by :meth:`start` (or the first call), not
    before: a session starts them once it has refused the drivers, so a config they refuse starts
    no mock. Called, it waits until they listen and returns the config pointed at them plus the
    provenance to journal (so the caller can do its pre-flight while the mocks start)."""

    def __init__(self, cfg: RunConfig, out_dir: str | Path, seed_noise: int | None,
                 stack: contextlib.ExitStack) -> None:
        self.cfg, self.out_dir, self.seed_noise, self._stack = cfg, Path(out_dir), seed_noise, stack
        self._mocks: MockProcess | None = None

    def start(self) -> None:
        if self._mocks is not None:
            return
        self.out_dir.mkdir(parents=True, exist_ok=True)
        extra = [] if self.seed_noise is None else ["--seed-noise", str(int(self.seed_noise))]
        self._mocks = self._stack.enter_context(start_mocks(
            self.cfg.path, wait=False, log_path=self.out_dir / "mocks.log", extra_args=extra))

    def __call__(self) -> tuple[RunConfig, dict[str, Any]]:
        self.start()
        assert self._mocks is not None
        line = dict(self._mocks.wait_ready())
        overrides = line.pop("driver_options", {})
        prov: dict[str, Any] = {"dry_run": True, "mock_addresses": line}
        if self.seed_noise is not None:
            prov["mock_seed_noise"] = int(self.seed_noise)
        return (self.cfg.with_addresses(overrides.get("tracker", {}), overrides.get("robot", {})), prov)


@contextlib.contextmanager
def mocked(cfg: RunConfig, out_dir: str | Path, *,
           seed_noise: int | None = None) -> Iterator[MockedDevices]:
    """The config's mocks (:class:`MockedDevices`), stopped when the block ends. Nothing starts
    until the session has refused the drivers (:func:`robcal.procedure.run.session.execute`
    starts them right after its refusal, then designs and checks the plan while they start).
    ``seed_noise``: the cell's measurement-noise seed instead of the config's ``[mock]`` one
    (journaled in the provenance as ``mock_seed_noise``)."""
    if cfg.mock is None:
        raise ConfigError(f"{cfg.path}: a dry-run needs a [mock] table (the simulated cell)")
    with contextlib.ExitStack() as stack:
        yield MockedDevices(cfg, out_dir, seed_noise, stack)


@contextlib.contextmanager
def leave_nothing_on_refusal(out_dir: str | Path) -> Iterator[None]:
    """A run refused before its journal was opened (a bad config, a pre-flight refusal, mocks
    that did not start) leaves no output folder behind: the error message says why, and a folder
    holding only ``mocks.log`` would look like a run. A folder that existed before keeps what it
    had (only the mocks.log this attempt made is removed)."""
    out = Path(out_dir)
    existed = out.exists() and out.resolve() not in _MADE  # a default folder made for this run
    log_existed = (out / "mocks.log").exists()
    try:
        yield
    except BaseException:
        if not (out / "journal.jsonl").exists():
            if not log_existed:
                with contextlib.suppress(OSError):
                    (out / "mocks.log").unlink()
            if not existed:
                with contextlib.suppress(OSError):
                    out.rmdir()  # only if empty
        raise


#: How a mock device reports why it stopped: a log line ``robcal.mocks.<module>: mock <device>:
#: <reason>`` whose reason says it stopped (the RSI mock: "... - RSI stopped").
_MOCK_LINE = re.compile(r"robcal\.mocks\.[\w.]+: (?P<text>mock [\w-]+: .*\bstopped\b.*)$")


def mock_stop_reasons(log_path: str | Path, *, since: float = 0.0) -> list[str]:
    """The stop reasons the mock devices wrote to ``log_path`` (their log) at or after ``since``
    (``time.time()``), oldest first."""
    out = []
    try:
        lines = Path(log_path).read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return out
    for line in lines:
        m = _MOCK_LINE.search(line)
        if not m:
            continue
        try:
            stamp = time.mktime(time.strptime(line[:19], "%Y-%m-%d %H:%M:%S"))
        except ValueError:
            stamp = since
        if stamp + 1.0 >= since:
            out.append(m.group("text"))
    return out


def explain_mock_stop(out_dir: str | Path, exc: RobcalError, since: float) -> RobcalError:
    """A run stopped by a fault while the mocks ran: journal what the mock devices said about it
    and return the error with the mock's reason appended (the driver's own text kept)."""
    if getattr(exc, "signum", None) is not None:  # runner.RunInterrupted: a signal, not a mock fault
        return exc
    reasons = mock_stop_reasons(Path(out_dir) / "mocks.log", since=since)
    if not reasons:
        return exc
    from robcal.procedure.setup.journal import Journal

    jpath = Path(out_dir) / "journal.jsonl"
    if jpath.exists():
        with Journal(jpath) as j:
            j.append({"type": "note", "source": "mocks.log", "text": f"the mock devices: {reasons[-1]}"})
    new = type(exc)(f"{exc}; the mock devices said: {reasons[-1]} (mocks.log)")
    new.__cause__ = exc
    return new


def check_noise_seed(cfg: RunConfig, given: int | None) -> int | None:
    """The measurement-noise seed of a check against the mocks (docs/check.md): ``given``
    (``--seed-noise``) if any; else None (the mocks read it) when the config's ``[mock]`` sets
    ``seed_noise`` itself; else a fresh one, so that checks of an unchanged cell see fresh noise,
    as a real tracker's checks do, instead of replaying the same draws."""
    import secrets

    if given is not None:
        if given < 0:
            raise ConfigError(f"--seed-noise: expected an integer >= 0, got {given}")
        return given
    if cfg.mock is not None and "seed_noise" in cfg.mock:
        return None
    return secrets.randbelow(2**63)


#: Third-party modules only the report needs, imported while the procedure runs (see
#: :func:`warm_report_imports`); nothing of robcal's own, which the run may import itself.
REPORT_IMPORTS = ("matplotlib.figure", "matplotlib.backends.backend_agg")


def warm_report_imports() -> threading.Thread:
    """Import the report's plotting library (matplotlib: about 0.6 s of CPU) in a background
    thread while the procedure runs (:class:`WarmAtFirstMove`): the main thread mostly waits on
    the devices then, and the report needs it right after the last point. Only third-party
    modules the run itself never imports, so the two threads never wait on each other's
    imports; a failure here is left to the report's own import to raise."""

    def load() -> None:
        for name in REPORT_IMPORTS:
            try:
                importlib.import_module(name)
            except Exception:  # the report's import raises it, with the run's context
                return

    t = threading.Thread(target=load, name="robcal-report-imports", daemon=True)
    t.start()
    return t


class WarmAtFirstMove:
    """A runner subscriber that starts :func:`warm_report_imports` at the first move's intent:
    the devices are connected by then (their processes started) and the run waits on the robot."""

    def __init__(self) -> None:
        self.thread: threading.Thread | None = None

    def __call__(self, record: Any) -> None:
        if self.thread is None and isinstance(record, StepRecord) and isinstance(record.step, Move):
            self.thread = warm_report_imports()


def dry_run(cfg: RunConfig, out_dir: str | Path, *, truth_of: Callable[[RunConfig], Any],
            resume: bool = False, quiet: bool = False,
            subscribers: Sequence[Any] = (), seed_noise: int | None = None) -> tuple[Path, list[str]]:
    """Start the mocks, run (or resume) the procedure through the drivers, compare with truth.

    ``truth_of(cfg)`` gives the simulated cell's truth (``tracker_from_base``, ``tcp_mm``): the
    command layer rebuilds it from the config's ``[mock]`` table, since procedure/ does not
    import the mocks.

    Returns the report path and a few summary lines for the terminal.
    """
    from robcal.procedure.outputs.summary import summary_lines
    from robcal.procedure.run.session import execute

    if cfg.mock is None:
        raise ConfigError(f"{cfg.path}: a dry-run needs a [mock] table (the simulated cell)")
    from robcal.procedure.setup.journal import resume_command

    truth = truth_of(cfg)
    t0 = time.monotonic()
    hint = resume_command("dry-run", out_dir, config=cfg.path)
    started = time.time()
    try:
        with leave_nothing_on_refusal(out_dir), mocked(cfg, out_dir, seed_noise=seed_noise) as live:

            outcome = execute(cfg, out_dir, resume=resume, quiet=quiet, devices_config=live,
                              subscribers=(*subscribers, WarmAtFirstMove()), resume_hint=hint)
    except RobcalError as exc:
        raise explain_mock_stop(out_dir, exc, started) from exc.__cause__
    elapsed = time.monotonic() - t0
    from robcal.procedure.outputs.result import finish_run
    from robcal.procedure.outputs.truth import dry_run_comparison

    report = finish_run(cfg, outcome, extra=dry_run_comparison(truth, wall_time_s=elapsed))
    if cfg.procedure.kinematics is not None and cfg.procedure.verify_generate is not None:
        run_closed_loop(cfg, out_dir, outcome.reach, quiet=quiet)
    res = json.loads((Path(out_dir) / "result.json").read_text())
    holder = res["dry_run"]
    design = res.get("design")
    lines = [
        f"dry-run: {len(outcome.points)} points measured in {elapsed:.1f} s",
        *summary_lines(res),
        f"base vs truth: {holder['base_error_mm'] * 1000:.1f} µm, {holder['base_error_arcsec']:.2f} arcsec;"
        f" TCP vs truth: {holder['tcp_error_mm'] * 1000:.1f} µm;"
        f" truth inside the reported 95 % region: {'yes' if holder['truth_inside_95'] else 'NO'}"
        f" (d² {holder['mahalanobis_d2']:.1f}, limit {holder['region_d2_95']:.1f})"
        + ("" if (res.get("uncertainty_self_check") or {}).get("coverage_claimed", True)
           else "; robcal claims NO coverage probability for this uncertainty (see the self-check)"),
    ]
    kin = holder.get("kinematics")
    if kin:
        m, nf, imp = kin["model_frame"], kin["nominal_frame"], kin["base_improvement"]
        pg = (((res.get("kinematics") or {}).get("design") or {}).get("predicted_gain")) or {}
        predicted = ""
        if pg:
            gt, gr = pg["gain_translation"], pg["gain_rotation"]
            predicted = (f" (predicted before motion {gt['p50']:.1f}×/{gr['p50']:.1f}×, 90 % of cells "
                         f"{gt['p05']:.1f}-{gt['p95']:.1f}×/{gr['p05']:.1f}-{gr['p95']:.1f}×)")
        lines.append(
            f"identified kinematics vs truth (re-expressed in the identified model): base "
            f"{m['base_error_mm'] * 1000:.1f} µm, {m['base_error_arcsec']:.2f} arcsec, "
            f"{imp['translation']:.1f}×/{imp['rotation']:.1f}× closer than the base + TCP fit"
            f"{predicted}; TCP "
            f"{m['tcp_error_mm'] * 1000:.1f} µm; truth inside the model-frame 95 % region: "
            f"{'yes' if m['truth_inside_95'] else 'NO'} (d² {m['mahalanobis_d2']:.1f}, limit "
            f"{m['region_d2_95']:.1f}); drawn truth inside the nominal-frame one: "
            f"{'yes' if nf['truth_inside_95'] else 'NO'} (d² {nf['mahalanobis_d2']:.1f}, limit "
            f"{nf['region_d2_95']:.1f})")
    if res.get("closed_loop"):
        lines.append(res["closed_loop"]["summary"])
    if design:
        lines.append(f"design: {design['summary']}")
    return report, lines


def run_closed_loop(cfg: RunConfig, out_dir: str | Path, reach: ArmReach, *,
                    quiet: bool = False) -> dict[str, Any]:
    """The identified model put to use on the simulated cell (:mod:`robcal.procedure.run.closedloop`):
    fresh mocks of the same cell (a KUKA RSI controller runs one RSI session), the arm at home.
    ``reach``: the run's arm reach (:attr:`robcal.procedure.run.session.RunOutcome.reach`)."""
    from robcal.procedure.run.closedloop import closed_loop
    from robcal.procedure.run.session import run_plan

    started = time.time()
    try:
        with mocked(cfg, out_dir) as live:
            return closed_loop(cfg, out_dir, lambda plan_of, where: run_plan(
                cfg, plan_of, where, reach.limiter, devices_config=live, quiet=quiet), reach)
    except RobcalError as exc:
        raise explain_mock_stop(out_dir, exc, started) from exc.__cause__
