"""Long fuzz runs of every parser robcal runs on outside input; prints inputs tried and
unhandled exceptions per parser (the goal: 0, only robcal's typed errors).

    python bench/fuzz.py                       # every target, 100 000 inputs each
    python bench/fuzz.py --runs 20000 --targets rsi_frame,journal
    python bench/fuzz.py --engine hypothesis   # without atheris (e.g. Python 3.13)

The targets and their seeds are tests/fuzz_targets.py (the suite's property tests use the same,
for seconds). Engine ``atheris`` (coverage-guided libFuzzer; ``pip install atheris``, the
``fuzz`` extra) runs each target in its own process, instrumenting robcal's modules only;
``hypothesis`` runs seeded mutations in-process. The first few unhandled inputs of a target are
written to bench/fuzz-findings/<target>-<n>.bin to reproduce them.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
FINDINGS = ROOT / "bench" / "fuzz-findings"
KEEP = 5


class Stats:
    def __init__(self, name: str, out: Path | None, runs: int) -> None:
        self.name, self.out, self.runs = name, out, runs
        self.tried = 0
        self.unhandled = 0
        self.kinds: dict[str, int] = {}
        self.examples: list[str] = []
        self.t0 = time.monotonic()

    def record(self, data: bytes, exc: BaseException | None) -> None:
        self.tried += 1
        if exc is not None:
            self.unhandled += 1
            key = f"{type(exc).__name__}: {str(exc)[:120]}"
            self.kinds[key] = self.kinds.get(key, 0) + 1
            if len(self.examples) < KEEP:
                FINDINGS.mkdir(parents=True, exist_ok=True)
                path = FINDINGS / f"{self.name}-{len(self.examples)}.bin"
                path.write_bytes(data)
                self.examples.append(f"{path.relative_to(ROOT)}: {key}")
        if self.out is not None and (self.tried % 2000 == 0 or self.tried >= self.runs):
            self.write()

    def as_dict(self) -> dict[str, object]:
        return {"target": self.name, "tried": self.tried, "unhandled": self.unhandled,
                "seconds": round(time.monotonic() - self.t0, 1), "kinds": self.kinds,
                "examples": self.examples}

    def write(self) -> None:
        assert self.out is not None
        tmp = self.out.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.as_dict()))
        os.replace(tmp, self.out)


def child_atheris(name: str, runs: int, out: Path) -> None:
    """One target under libFuzzer (this process exits when libFuzzer is done)."""
    import atheris
    import numpy  # noqa: F401  (imported before instrumentation: only robcal is instrumented)
    import scipy  # noqa: F401

    with atheris.instrument_imports(include=["robcal"]):
        import fuzz_targets

        target = {t.name: t for t in fuzz_targets.targets()}[name]
        for seed in target.seeds:  # imports the target's modules, instrumented
            fuzz_targets.check(target, seed)
    stats = Stats(name, out, runs)
    corpus = Path(tempfile.mkdtemp(prefix=f"robcal-corpus-{name}-"))
    for i, seed in enumerate(target.seeds):
        (corpus / f"seed{i}").write_bytes(seed)

    def one(data: bytes) -> None:
        stats.record(data, fuzz_targets.check(target, data))

    atheris.Setup([sys.argv[0], f"-runs={runs}", "-max_len=8192", "-timeout=20", "-rss_limit_mb=4096",
                   "-print_final_stats=0", str(corpus)], one)
    atheris.Fuzz()


def run_hypothesis(name: str, runs: int) -> dict[str, object]:
    from hypothesis import HealthCheck, given, settings
    from test_fuzz_parsers import TARGETS, mutated

    target = TARGETS[name]
    stats = Stats(name, None, runs)

    @settings(max_examples=runs, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(data=mutated(target))
    def prop(data: bytes) -> None:
        from fuzz_targets import check

        stats.record(data, check(target, data))

    prop()
    return stats.as_dict()


def run_atheris(name: str, runs: int) -> dict[str, object]:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "stats.json"
        cmd = [sys.executable, __file__, "--child", name, "--runs", str(runs), "--out", str(out)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if not out.exists():
            return {"target": name, "tried": 0, "unhandled": -1, "seconds": 0,
                    "kinds": {f"fuzzer died (exit {proc.returncode})": 1}, "examples": [proc.stderr[-500:]]}
        return json.loads(out.read_text())


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=100_000, help="inputs per target (default 100 000)")
    ap.add_argument("--targets", help="comma-separated target names (default: all)")
    ap.add_argument("--engine", choices=("atheris", "hypothesis"), help="default: atheris if installed")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child_atheris(args.child, args.runs, args.out)
        return 0
    import fuzz_targets

    names = [t.name for t in fuzz_targets.targets()]
    if args.targets:
        unknown = set(args.targets.split(",")) - set(names)
        if unknown:
            ap.error(f"unknown targets {sorted(unknown)}; known: {', '.join(names)}")
        names = args.targets.split(",")
    engine = args.engine
    if engine is None:
        try:
            import atheris  # noqa: F401
            engine = "atheris"
        except ImportError:
            engine = "hypothesis"
    print(f"fuzzing {len(names)} parsers, {args.runs} inputs each, engine {engine}, Python "
          f"{sys.version.split()[0]}", flush=True)
    print(f"{'target':<20} {'inputs':>9} {'unhandled':>9} {'s':>7} {'inputs/s':>9}", flush=True)
    bad = 0
    for name in names:
        res = run_atheris(name, args.runs) if engine == "atheris" else run_hypothesis(name, args.runs)
        rate = res["tried"] / res["seconds"] if res["seconds"] else 0.0
        print(f"{name:<20} {res['tried']:>9} {res['unhandled']:>9} {res['seconds']:>7} {rate:>9.0f}",
              flush=True)
        for kind, n in sorted(res["kinds"].items(), key=lambda kv: -kv[1])[:5]:
            print(f"    {n} × {kind}")
        for ex in res["examples"]:
            print(f"    reproduce: {ex}")
        bad += res["unhandled"] != 0 or res["tried"] < args.runs
    print(f"total: {len(names) - bad}/{len(names)} parsers with 0 unhandled exceptions in {args.runs} inputs")
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
