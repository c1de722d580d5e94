#!/usr/bin/env python3
"""Follow the configuration through a dry-run: which files it enters, in which order, how often.

    python bench/config_walk.py                      # the shipped dry-run (kr16_geocom_dryrun.toml)
    python bench/config_walk.py --config FILE        # another dry-run config
    python bench/config_walk.py --stops              # also print every stop in order

Copies the package as the wheel lays it out (``src/robcal/*`` as ``robcal/``, ``drivers/``,
``procedure/``, ``solver/``, ``mocks/`` as ``robcal/drivers`` ...; pyproject's wheel sources) into
a temporary folder and runs ``robcal dry-run`` from it in this process (the mocks in their own
processes, as always), with a profile hook on every thread. A call is *the config's* when one
of its arguments is the run's configuration (a ``RunConfig``, the one read from the file or one
with the mocks' addresses) or one of its sections (a dataclass held by it, down to three levels:
``cfg.procedure``, ``cfg.procedure.kinematics``, ``cfg.safety`` ...); a generator resumed is not
called again. Consecutive calls of the config's in one file are one *stop* there; a stop in a
file the config had already left is a *return*. Printed, for every file and for procedure/
alone: stops, returns, the files entered and how many times each (most first).

It follows the configuration object and its sections, not values computed from them (a noise
model built from ``[solver.noise]`` is not followed), and counts what the run does, loops
included (every move's envelope check, say); ``procedure/ alone`` folds the calls of the
procedure's own files only, the drivers', solver's and geometry's left out. A static reading of
the code (every branch once, values derived from the config followed too) gives other figures.
Nothing is asserted: the figures are for comparing a tree before and after a change (run this
file from each tree: it copies the tree it stands in).

How an entry is counted, precisely, and why. An *entry* is a stop, so a file is entered again
whenever the config reaches it after having reached another file, whatever the call depth: a
function of A that hands the config to B and then to a helper of its own enters A twice, though
the run never left A's function; a loop that hands the config to B at every turn, between calls
in A, enters both A and B once per turn. The count is of crossings of the config between
files, the order in which the code hands it on, not of call chains: a file entered many times
is one the config zig-zags through (A → B → A) or one every stage re-derives something from (the
same section read again in each). A loop's repetitions are counted too, on purpose: they are
what the run does (a generator per target in ``run/plans.py``, between the steps it yields; the
drivers' envelope check once per move), and they are told apart from a zig-zag by the stop's
functions (``--stops``): one function entered again and again from one caller is a loop, a
callback or a helper called after a call out of the file is a zig-zag. The solver is not seen
here at all: it is handed the noise model and the measurements, values made from the config, not
the config or a section; a static reading that follows values made from the config does enter
it (docs/architecture.md, "How the config travels", says with which figures and why).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import inspect
import os
import shutil
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("drivers", "procedure", "solver", "mocks")
GENERATOR = inspect.CO_GENERATOR | inspect.CO_ASYNC_GENERATOR | inspect.CO_COROUTINE


def wheel_copy(dest: Path) -> Path:
    """``dest/robcal``: the package laid out as the wheel installs it (no __pycache__)."""
    pkg = dest / "robcal"
    ignore = shutil.ignore_patterns("__pycache__")
    shutil.copytree(ROOT / "src" / "robcal", pkg, ignore=ignore)
    for d in FOLDERS:
        shutil.copytree(ROOT / d, pkg / d, ignore=ignore)
    return pkg


class Follower:
    """The profile hook: records each call of the package that takes the config or a section."""

    def __init__(self, pkg: Path, config_type: type) -> None:
        self.prefix = str(pkg) + os.sep
        self.config_type = config_type
        self.known: dict[int, Any] = {}  # id → object (kept alive so an id is never reused)
        self.calls: list[tuple[str, str]] = []  # (file inside the package, function)
        self.generators: dict[int, Any] = {}  # generator frames already entered (kept alive)
        self.lock = threading.Lock()

    def _learn(self, cfg: Any) -> None:
        todo = [(cfg, 0)]
        while todo:
            obj, depth = todo.pop()
            if id(obj) in self.known:
                continue
            self.known[id(obj)] = obj
            if depth < 3:
                for f in dataclasses.fields(obj):
                    v = getattr(obj, f.name, None)
                    if dataclasses.is_dataclass(v) and not isinstance(v, type):
                        todo.append((v, depth + 1))

    def __call__(self, frame: Any, event: str, arg: Any) -> None:
        if event != "call":
            return
        code = frame.f_code
        if not code.co_filename.startswith(self.prefix):
            return
        n = code.co_argcount + code.co_kwonlyargcount
        if not n:
            return
        if code.co_flags & GENERATOR:  # a generator's resumption is no new call
            if id(frame) in self.generators:
                return
            self.generators[id(frame)] = frame
        loc = frame.f_locals
        for name in code.co_varnames[:n]:
            v = loc.get(name)
            if v is None:
                continue
            if isinstance(v, self.config_type) and id(v) not in self.known:
                with self.lock:
                    self._learn(v)
            if id(v) in self.known:
                with self.lock:
                    self.calls.append((code.co_filename[len(self.prefix):], code.co_qualname))
                return


def stops_of(calls: list[tuple[str, str]]) -> list[tuple[str, list[str]]]:
    """Consecutive calls in one file folded into one stop: (file, the functions called there)."""
    out: list[tuple[str, list[str]]] = []
    for path, fn in calls:
        if out and out[-1][0] == path:
            if fn not in out[-1][1]:
                out[-1][1].append(fn)
        else:
            out.append((path, [fn]))
    return out


def report(title: str, calls: list[tuple[str, str]], *, every_stop: bool = False) -> None:
    """Print the stops, the returns and the entries per file of ``calls`` (most entries first)."""
    stops = stops_of(calls)
    entries = collections.Counter(path for path, _ in stops)
    seen: set[str] = set()
    returns = 0
    for path, _ in stops:
        returns += path in seen
        seen.add(path)
    print(f"{title}: {len(calls)} calls taking the config, {len(stops)} stops in {len(entries)} files, "
          f"{returns} returns to a file already left")
    if every_stop:
        for i, (path, fns) in enumerate(stops, 1):
            print(f"  {i:4d}. {path}  ({', '.join(fns[:6])}{' ...' if len(fns) > 6 else ''})")
    print("  entries per file:")
    for path, n in sorted(entries.items(), key=lambda kv: (-kv[1], kv[0])):
        print(f"    {n:4d}  {path}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default=str(ROOT / "configs" / "kr16_geocom_dryrun.toml"))
    ap.add_argument("--stops", action="store_true", help="print every stop in order")
    args = ap.parse_args()
    config = Path(args.config).resolve()
    with tempfile.TemporaryDirectory() as tmp:
        pkg = wheel_copy(Path(tmp) / "tree")
        sys.path.insert(0, str(pkg.parent))
        os.environ["PYTHONPATH"] = os.pathsep.join([str(pkg.parent), os.environ.get("PYTHONPATH", "")])
        from robcal.cli import main as robcal_main
        from robcal.procedure.setup.config import RunConfig

        if not Path(sys.modules["robcal"].__file__ or "").is_relative_to(pkg):
            print(f"robcal was imported from {sys.modules['robcal'].__file__}, not the copy", file=sys.stderr)
            return 2
        follow = Follower(pkg, RunConfig)
        threading.setprofile(follow)
        sys.setprofile(follow)
        try:
            rc = robcal_main(["dry-run", str(config), "--out", str(Path(tmp) / "run"), "--quiet"])
        finally:
            sys.setprofile(None)
            threading.setprofile(None)  # type: ignore[arg-type]
    if rc:
        print(f"the dry-run ended with exit status {rc}", file=sys.stderr)
    for title, calls in (("every file", follow.calls),
                         ("procedure/ alone", [c for c in follow.calls if c[0].startswith("procedure/")])):
        report(f"{config.name}, {title}", calls, every_stop=args.stops)
    return 1 if rc else 0


if __name__ == "__main__":
    raise SystemExit(main())
