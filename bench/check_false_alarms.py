#!/usr/bin/env python3
"""The recalibration check's false-alarm rate, measured through the mocks on an unchanged cell.

    python bench/check_false_alarms.py                 # 40 trials through the CLI (robcal dry-run /
                                                       # robcal check --dry-run, mocks in their process)
    python bench/check_false_alarms.py -n 100 --alpha 0.05
    python bench/check_false_alarms.py --in-process    # the same in this process (mocks in threads)
    python bench/check_false_alarms.py --checks-per-calibration 10 -n 4   # the rate per calibration

A trial is one calibration dry-run of the cell (its measurement noise seeded by the trial) and
one check of the same, unchanged cell with fresh noise (`robcal check --dry-run` draws a new
`[mock].seed_noise` by default; docs/check.md). A false alarm is a check whose drift test
rejects ("moved, significant" or beyond the tolerance) though nothing moved. Each trial has its
own calibration: the drift test compares the check's points with the calibration's *measured*
points, so the calibration's own noise is in every check made against it, and the rate of the
checks against one calibration is not α but depends on that calibration's draw; over
calibrations it is α. ``--checks-per-calibration M`` shows that spread.

Prints the false alarms k of n, the rate with its exact (Clopper-Pearson) 95 % interval, and the
central 95 % and 99 % ranges of Binomial(n, α) the count should fall in; exits 1 when k is
outside the 99 % range. Default cell: tests/procedure_data/modbus_small.toml (the Modbus robot,
clocks at 100×: about 10 s per trial on the 2-core development machine).
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CELL = ROOT / "tests" / "procedure_data" / "modbus_small.toml"


def with_alpha(text: str, alpha: float | None) -> str:
    """The config's text with ``[check].alpha`` set (a [check] table added if it has none)."""
    if alpha is None:
        return text
    if re.search(r"(?m)^\[check\]\s*$", text):
        text = re.sub(r"(?m)^alpha\s*=.*\n", "", text)
        return re.sub(r"(?m)^\[check\]\s*$", f"[check]\nalpha = {alpha!r}", text, count=1)
    return text + f"\n[check]\nalpha = {alpha!r}\n"


def _robcal(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "robcal", *args], capture_output=True, text=True,
                          timeout=600)


def calibrate_cli(config: Path, out: Path, seed_noise: int) -> Path:
    r = _robcal("dry-run", str(config), "--out", str(out), "--quiet", "--no-db",
                "--seed-noise", str(seed_noise))
    if r.returncode != 0:
        raise RuntimeError(f"calibration dry-run exited {r.returncode}: {r.stderr[-1500:]}")
    return out / "result.json"


def check_cli(config: Path, calibration: Path, out: Path, seed_noise: int | None = None) -> dict[str, Any]:
    """``robcal check --dry-run`` (fresh noise unless ``seed_noise``): its check.json."""
    extra = [] if seed_noise is None else ["--seed-noise", str(seed_noise)]
    r = _robcal("check", str(config), "--calibration", str(calibration), "--dry-run", "--out", str(out),
                "--quiet", "--no-db", "--json", *extra)
    if r.returncode not in (0, 4):
        raise RuntimeError(f"check exited {r.returncode}: {r.stderr[-1500:]}")
    res: dict[str, Any] = json.loads((out / "check.json").read_text())
    return res


def _in_process(cfg: Any, out: Path, seed_noise: int, calibration: dict[str, Any] | None) -> Any:
    """Run the calibration (``calibration`` None) or a check of ``cfg`` through the production
    drivers against the mocks started in this process's threads, on loopback sockets."""
    from robcal.mocks.serve import start_all
    from robcal.procedure.run.session import execute

    mock = {**cfg.mock, "seed_noise": int(seed_noise)}
    with start_all(mock, tracker_driver=cfg.tracker.driver, robot_driver=cfg.robot.driver,
                   tracker_options=dict(cfg.tracker.options), robot_options=dict(cfg.robot.options),
                   file=cfg.path, loopback=True) as ms:

        def live() -> tuple[Any, dict[str, Any]]:
            opts = ms.driver_options
            return (cfg.with_addresses(opts.get("tracker", {}), opts.get("robot", {})),
                    {"dry_run": True, "mock_seed_noise": int(seed_noise)})

        return execute(cfg, out, quiet=True, check=calibration is not None, devices_config=live,
                       calibration=calibration)


def calibrate_in_process(config: Path, out: Path, seed_noise: int) -> Path:
    """A calibration dry-run in this process: result.json and measurements.csv (no report)."""
    from robcal.procedure.outputs.formats import write_json, write_measurements_csv
    from robcal.procedure.outputs.result import build_result, solve_points
    from robcal.procedure.setup.config import load_config

    cfg = load_config(str(config))
    outcome = _in_process(cfg, out, seed_noise, None)
    write_measurements_csv(outcome.points, out / "measurements.csv")
    cal = solve_points(cfg, outcome.points, outcome.devices)
    res = build_result(cfg, outcome.points, cal, outcome.devices, out, outcome.findings,
                       outcome.targets, outcome.designs, reach=outcome.reach)
    write_json(res, out / "result.json")
    return out / "result.json"


def check_in_process(config: Path, calibration: Path, out: Path, seed_noise: int) -> dict[str, Any]:
    """A check of the unchanged cell in this process, with the noise seed ``seed_noise``."""
    from robcal.procedure.check.check import finish_check
    from robcal.procedure.outputs.formats import load_calibration
    from robcal.procedure.setup.config import load_config

    cfg = load_config(str(config))
    cal = load_calibration(calibration)
    cal["_warnings"] = []
    outcome = _in_process(cfg, out, seed_noise, cal)
    res, _ = finish_check(cfg, outcome, cal, None, simulated=True, noise_seed=seed_noise)
    return res


def false_alarm(res: dict[str, Any]) -> bool:
    return bool(res["drift"]["significant"])


def binomial_summary(k: int, n: int, alpha: float) -> dict[str, Any]:
    """The count k of n against Binomial(n, α): the rate, its Clopper-Pearson 95 % interval, and
    the central 95 % / 99 % ranges of the count."""
    from scipy.stats import beta, binom

    lo = 0.0 if k == 0 else float(beta.ppf(0.025, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(0.975, k + 1, n - k))
    r95 = (int(binom.ppf(0.025, n, alpha)), int(binom.isf(0.025, n, alpha)))
    r99 = (int(binom.ppf(0.005, n, alpha)), int(binom.isf(0.005, n, alpha)))
    return {"k": k, "n": n, "alpha": alpha, "rate": k / n, "rate_ci95": (lo, hi), "count_range_95": r95,
            "count_range_99": r99, "consistent_99": r99[0] <= k <= r99[1]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(CELL), help="a dry-run configuration (default: %(default)s)")
    ap.add_argument("-n", "--trials", type=int, default=40, help="calibrations (default 40)")
    ap.add_argument("--checks-per-calibration", type=int, default=1, metavar="M",
                    help="checks against each calibration (default 1: independent trials)")
    ap.add_argument("--alpha", type=float, default=None,
                    help="[check].alpha for the checks (default: the configuration's, 0.01 if unset)")
    ap.add_argument("--also-alpha", type=float, nargs="*", default=[0.05, 0.2, 0.5], metavar="A",
                    help="also count the χ² values beyond the limits of these levels (computed here from "
                         "the checks' χ² and dof; the checks' own verdicts are at --alpha)")
    ap.add_argument("--in-process", action="store_true",
                    help="run the drivers and the mocks (threads, loopback sockets) in this process")
    ap.add_argument("--first-seed", type=int, default=1000, help="the calibrations' noise seeds start here")
    args = ap.parse_args()
    text = with_alpha(Path(args.config).read_text(), args.alpha)
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        config = tmp / Path(args.config).name
        config.write_text(text)
        from robcal.procedure.setup.config import load_config

        alpha = load_config(str(config)).check.alpha
        calibrate = calibrate_in_process if args.in_process else calibrate_cli
        flags: list[list[bool]] = []
        stats: list[float] = []
        t0 = time.monotonic()
        for i in range(args.trials):
            cal = calibrate(config, tmp / f"cal{i}", args.first_seed + i)
            row = []
            for j in range(args.checks_per_calibration):
                out = tmp / f"chk{i}-{j}"
                if args.in_process:  # the CLI draws a fresh seed itself; here one is made
                    res = check_in_process(config, cal, out, 10**9 + 1000 * i + j)
                else:
                    res = check_cli(config, cal, out)
                row.append(false_alarm(res))
                stats.append(float(res["drift"]["test"]["statistic"]))
            flags.append(row)
            print(f"calibration {i + 1}/{args.trials}: {sum(row)} false alarm(s) in {len(row)} check(s); "
                  f"χ² {', '.join(f'{s:.2f}' for s in stats[-len(row):])}", flush=True)
        wall = time.monotonic() - t0
    dof = res["drift"]["test"]["dof"]
    limit = res["drift"]["test"]["limit"]
    k = sum(sum(r) for r in flags)
    n = sum(len(r) for r in flags)
    s = binomial_summary(k, n, alpha)
    print(f"\n{n} checks of an unchanged cell, fresh noise each ({args.trials} calibrations × "
          f"{args.checks_per_calibration}; {'in process' if args.in_process else 'through the CLI'}; "
          f"{wall:.0f} s)")
    print(f"drift test: χ²({dof} dof) > {limit:.2f} at α = {alpha:g}; mean χ² {sum(stats) / n:.2f} "
          f"(the χ² law's mean: {dof})")
    print(f"false alarms: {k} of {n} = {s['rate']:.3f}, 95 % interval [{s['rate_ci95'][0]:.3f}, "
          f"{s['rate_ci95'][1]:.3f}]; Binomial({n}, {alpha:g}) puts the count in "
          f"[{s['count_range_95'][0]}, {s['count_range_95'][1]}] (95 %), "
          f"[{s['count_range_99'][0]}, {s['count_range_99'][1]}] (99 %): "
          f"{'consistent with α' if s['consistent_99'] else 'NOT consistent with α'}")
    from scipy.stats import chi2

    for a in args.also_alpha:
        ka = sum(x > chi2.ppf(1.0 - a, dof) for x in stats)
        sa = binomial_summary(ka, n, a)
        print(f"  at α = {a:g} (limit {chi2.ppf(1.0 - a, dof):.2f}): {ka} of {n} = {sa['rate']:.3f}, "
              f"95 % interval [{sa['rate_ci95'][0]:.3f}, {sa['rate_ci95'][1]:.3f}]; Binomial 99 % range "
              f"[{sa['count_range_99'][0]}, {sa['count_range_99'][1]}]: "
              f"{'consistent' if sa['consistent_99'] else 'NOT consistent'}")
    if args.checks_per_calibration > 1:
        rates = [sum(r) / len(r) for r in flags]
        print("rate per calibration: " + ", ".join(f"{r:.2f}" for r in rates))
    return 0 if s["consistent_99"] else 1


if __name__ == "__main__":
    sys.exit(main())
