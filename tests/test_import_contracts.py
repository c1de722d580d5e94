"""The layer graph as code. docs/architecture.md ("The layer graph") draws the same graph.

Every rule is an allow-list: the robcal modules and packages a layer may import and the
third-party packages (top-level import names) it may use. Always allowed everywhere: the standard
library, the layer's own modules, and the root module ``robcal`` itself (it holds only
``__version__``; its own rule keeps it a leaf).

    robcal (the root module)     → nothing
    robcal.errors                → nothing
    robcal.net                   → errors
    robcal.tomlcheck             → errors                                     numpy
    robcal.geometry              → errors                                     numpy, scipy
    robcal.kinematics            → geometry, errors                           numpy, scipy
    robcal.solver                → geometry, kinematics, errors               numpy, scipy
    robcal.drivers               → geometry, kinematics, errors, tomlcheck, net
                                   numpy, scipy and the device libraries (serial, can, canopen,
                                   pymodbus, ruckig, ur_rtde's rtde_control / rtde_receive /
                                   dashboard_client)
    robcal.mocks                 → geometry, kinematics, errors, tomlcheck, net
                                   numpy, scipy, can, canopen, pymodbus, defusedxml
    robcal.procedure             → solver, geometry, kinematics, errors, tomlcheck and the
                                   driver interfaces (never a concrete driver, never mocks)
                                   numpy, scipy, matplotlib, psycopg; each of its rooms may
                                   import that much and the rooms below it, never one above:
      robcal.procedure.setup     → (no other room)
      robcal.procedure.design    → setup
      robcal.procedure.outputs   → setup, design
      robcal.procedure.check     → setup, design, outputs
      robcal.procedure.history   → setup, outputs
      robcal.procedure.run       → setup, design, outputs
    robcal.commands              → every layer but robcal.cli                 numpy
    robcal.cli                   → every layer
    robcal.__main__              → robcal.cli

A module is governed by the rule whose layer is the longest prefix of its name; a module only the
root rule would govern fails (a new top-level module needs its own rule).

**The driver interfaces** are found by what they are, not listed by hand: a module of
``robcal.drivers`` is an interface iff it is the package ``robcal.drivers`` itself or a file
directly in the ``drivers/`` folder (``drivers/<m>.py``) that the registry
(``robcal.drivers.registry.TRACKERS`` / ``ROBOTS``) does not name as a driver. Everything inside a
``drivers/<name>/`` sub-package is a concrete driver, and so is a single-file driver
``drivers/<name>.py`` (``t2sa.py``: docs/architecture.md "How to add a driver" allows both
shapes), which is why the registry has a say. A consistency test keeps the registry and the
layout in step: every sub-package is registered, and a top-level file defining a ``Tracker`` /
``Robot`` subclass must be registered (else it would pass as an interface).

**What counts as an import**: every ``import`` and ``from ... import`` at any depth (lazy imports
inside functions, ``TYPE_CHECKING`` blocks), relative ones resolved, and
``importlib.import_module("literal")`` / ``__import__("literal")`` calls with a string literal.
``from pkg import name`` imports ``pkg.name`` when that is a module of the tree, else ``pkg``.

One checking function, :func:`check`, takes a module name, its source (a file or text) and the
rules; the contracts over the tree and the synthetic violations below both go through it, so a
rule that cannot fail is a failing test.
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import pytest

from robcal.drivers.registry import ROBOTS, TRACKERS

ROOT = Path(__file__).resolve().parent.parent
#: repository folder → import name (pyproject's wheel mapping)
PACKAGES = {"src/robcal": "robcal", "solver": "robcal.solver", "drivers": "robcal.drivers",
            "mocks": "robcal.mocks", "procedure": "robcal.procedure"}
STDLIB = frozenset(sys.stdlib_module_names) | {"__future__"}


def _module_name(path: Path) -> str:
    for folder, name in PACKAGES.items():
        base = ROOT / folder
        if path.is_relative_to(base):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            return ".".join([name, *parts])
    raise AssertionError(f"{path} is outside the package folders")


def _tree() -> dict[str, Path]:
    """module name → file, for every module of the source tree."""
    out = {}
    for folder in PACKAGES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            out[_module_name(path)] = path
    return out


MODULES = _tree()


def _under(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


# ---------------------------------------------------------------------------------------------
# the driver interfaces, by what they are

def _registered_drivers() -> frozenset[str]:
    """The top-level ``robcal.drivers.<name>`` of every built-in registry entry."""
    return frozenset(".".join(ref.partition(":")[0].split(".")[:3])
                     for ref in (*TRACKERS.values(), *ROBOTS.values()))


def driver_interfaces(modules: dict[str, Path]) -> frozenset[str]:
    """``robcal.drivers`` and every ``drivers/<m>.py`` the registry does not name as a driver."""
    registered = _registered_drivers()
    return frozenset(mod for mod, path in modules.items()
                     if path.parent == ROOT / "drivers" and mod not in registered)


DRIVER_INTERFACES = driver_interfaces(MODULES)


# ---------------------------------------------------------------------------------------------
# the rules

@dataclass(frozen=True)
class Rule:
    """What the modules of ``layer`` may import (besides the stdlib, their own layer and the root
    module ``robcal``)."""

    layer: str
    #: robcal modules or packages allowed with everything below them
    packages: frozenset[str] = frozenset()
    #: robcal modules allowed exactly, not what is below them (the driver interfaces)
    modules: frozenset[str] = frozenset()
    #: third-party top-level import names
    third_party: frozenset[str] = frozenset()

    def refuses(self, target: str, own: bool) -> str | None:
        """Why importing ``target`` breaks the rule, or None if it may. ``own``: the target is
        in this rule's layer."""
        top = target.partition(".")[0]
        if top != "robcal":
            if top in STDLIB or top in self.third_party:
                return None
            return f"third-party {top!r} is not in its allow-list"
        if own or target == "robcal" or target in self.modules:
            return None
        if any(_under(target, p) for p in self.packages):
            return None
        allowed = ", ".join(sorted(self.packages)) or "no robcal module"
        if _under(target, "robcal.drivers") and self.modules:
            return f"a concrete driver: it may import only the driver interfaces and {allowed}"
        return f"it may import {allowed}" + (" and the driver interfaces" if self.modules else "")


def _rule(layer: str, *robcal: str, third_party: Sequence[str] = (),
          modules: frozenset[str] = frozenset()) -> Rule:
    return Rule(layer, frozenset(f"robcal.{p}" for p in robcal), modules, frozenset(third_party))


NUMERIC = ("numpy", "scipy")
#: what every module of robcal.procedure may import from outside it
PROCEDURE_OUTSIDE = ("solver", "geometry", "kinematics", "errors", "tomlcheck")
PROCEDURE_THIRD = (*NUMERIC, "matplotlib", "psycopg")
#: the rooms of robcal.procedure and the rooms below each (docs/architecture.md "procedure/")
PROCEDURE_ROOMS: dict[str, tuple[str, ...]] = {
    "setup": (),
    "design": ("setup",),
    "outputs": ("setup", "design"),
    "check": ("setup", "design", "outputs"),
    "history": ("setup", "outputs"),
    "run": ("setup", "design", "outputs"),
}
RULES: tuple[Rule, ...] = (
    _rule("robcal"),
    _rule("robcal.errors"),
    _rule("robcal.net", "errors"),
    _rule("robcal.tomlcheck", "errors", third_party=["numpy"]),
    _rule("robcal.geometry", "errors", third_party=NUMERIC),
    _rule("robcal.kinematics", "geometry", "errors", third_party=NUMERIC),
    _rule("robcal.solver", "geometry", "kinematics", "errors", third_party=NUMERIC),
    _rule("robcal.drivers", "geometry", "kinematics", "errors", "tomlcheck", "net",
          third_party=[*NUMERIC, "serial", "can", "canopen", "pymodbus", "ruckig",
                       "rtde_control", "rtde_receive", "dashboard_client"]),
    _rule("robcal.mocks", "geometry", "kinematics", "errors", "tomlcheck", "net",
          third_party=[*NUMERIC, "can", "canopen", "pymodbus", "defusedxml"]),
    _rule("robcal.procedure", *PROCEDURE_OUTSIDE, modules=DRIVER_INTERFACES, third_party=PROCEDURE_THIRD),
    *(_rule(f"robcal.procedure.{room}", *PROCEDURE_OUTSIDE, *(f"procedure.{r}" for r in below),
            modules=DRIVER_INTERFACES, third_party=PROCEDURE_THIRD)
      for room, below in PROCEDURE_ROOMS.items()),
    _rule("robcal.commands", "errors", "tomlcheck", "net", "geometry", "kinematics", "solver",
          "drivers", "mocks", "procedure", third_party=["numpy"]),
    _rule("robcal.cli", "errors", "tomlcheck", "net", "geometry", "kinematics", "solver",
          "drivers", "mocks", "procedure", "commands"),
    _rule("robcal.__main__", "cli"),
)


def governing(mod: str, rules: Sequence[Rule]) -> Rule | None:
    """The rule whose layer is the longest prefix of ``mod``."""
    fits = [r for r in rules if _under(mod, r.layer)]
    return max(fits, key=lambda r: len(r.layer)) if fits else None


# ---------------------------------------------------------------------------------------------
# the walker and the checker

def _resolve(package: str, level: int, name: str | None) -> str:
    base = package.split(".")
    base = base[: len(base) - level + 1]
    return ".".join([*base, name] if name else base)


def _literal_import(node: ast.Call, package: str) -> str | None:
    """The module of ``importlib.import_module("literal")`` / ``__import__("literal")``."""
    func = node.func
    name = func.id if isinstance(func, ast.Name) else getattr(func, "attr", None)
    if name not in ("import_module", "__import__") or not node.args:
        return None
    arg = node.args[0]
    if not (isinstance(arg, ast.Constant) and isinstance(arg.value, str)):
        return None
    target = arg.value
    if name == "import_module" and target.startswith("."):  # relative to its `package` argument
        anchor = node.args[1] if len(node.args) > 1 else next(
            (k.value for k in node.keywords if k.arg == "package"), None)
        if isinstance(anchor, ast.Name) and anchor.id == "__package__":
            base = package
        elif isinstance(anchor, ast.Constant) and isinstance(anchor.value, str):
            base = anchor.value
        else:
            return None
        level = len(target) - len(target.lstrip("."))
        return _resolve(base, level, target.lstrip(".") or None)
    return target


def imports(mod: str, source: str, *, is_package: bool = False) -> Iterator[tuple[int, str]]:
    """(line, imported module) for every import in ``source``, the text of module ``mod``."""
    tree = ast.parse(source)
    package = mod if is_package else mod.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(package, node.level, node.module) if node.level else node.module or ""
            for alias in node.names:  # `from robcal import mocks` imports robcal.mocks
                sub = f"{target}.{alias.name}"
                yield node.lineno, sub if sub in MODULES else target
        elif isinstance(node, ast.Call) and (target := _literal_import(node, package)):
            yield node.lineno, target


@dataclass(frozen=True)
class Violation:
    file: str
    line: int
    module: str
    target: str
    rule: str
    why: str

    def __str__(self) -> str:
        return (f"{self.file}:{self.line}: {self.module} imports {self.target}: "
                f"breaks the {self.rule} rule ({self.why})")


def check(mod: str, source: Path | str, rules: Sequence[Rule], *, file: str | None = None,
          is_package: bool | None = None) -> list[Violation]:
    """Every import of module ``mod`` (its file, or its text with ``file`` naming it) that the
    rule governing ``mod`` refuses."""
    if isinstance(source, Path):
        file = file or str(source.relative_to(ROOT))
        is_package = source.name == "__init__.py" if is_package is None else is_package
        source = source.read_text(encoding="utf-8")
    file = file or "<text>"
    rule = governing(mod, rules)
    if rule is None:
        return [Violation(file, 0, mod, "-", "-", "no rule governs this module")]
    out = []
    for line, target in imports(mod, source, is_package=bool(is_package)):
        # the root rule governs only the module robcal: nothing below it is "its own"
        own = (target.partition(".")[0] == "robcal" and rule.layer != "robcal"
               and governing(target, rules) is rule)
        why = rule.refuses(target, own)
        if why:
            out.append(Violation(file, line, mod, target, rule.layer, why))
    return sorted(set(out), key=lambda v: (v.file, v.line, v.target))


def _report(violations: Sequence[Violation]) -> str:
    return "\n".join(map(str, violations))


# ---------------------------------------------------------------------------------------------
# the contracts over the tree

@pytest.mark.parametrize("rule", RULES, ids=lambda r: r.layer)
def test_the_tree_keeps_the_layer_graph(rule: Rule) -> None:
    bad = [v for mod, path in MODULES.items() if governing(mod, RULES) is rule
           for v in check(mod, path, RULES)]
    if bad:
        pytest.fail(_report(bad), pytrace=False)


def test_every_module_has_its_layer_rule() -> None:
    """Only the root module falls to the root rule: a new top-level module needs a rule."""
    root = governing("robcal", RULES)
    stray = [m for m in MODULES if m != "robcal" and governing(m, RULES) is root]
    assert stray == []


def test_driver_interfaces_are_the_shared_top_level_modules() -> None:
    assert "robcal.drivers" in DRIVER_INTERFACES
    assert {"robcal.drivers.robot", "robcal.drivers.tracker",
            "robcal.drivers.registry"} <= DRIVER_INTERFACES
    assert "robcal.drivers.t2sa" not in DRIVER_INTERFACES  # a single-file driver
    assert not any(_under(m, "robcal.drivers.geocom") for m in DRIVER_INTERFACES)
    assert all(_under(m, "robcal.drivers") for m in DRIVER_INTERFACES)


def test_the_registry_and_the_driver_layout_agree() -> None:
    """Every registry entry is a module of the tree, every ``drivers/<name>/`` sub-package is a
    registered driver, and a top-level file that defines a Tracker / Robot subclass is
    registered (so the interface rule cannot mistake it for a shared module)."""
    registered = _registered_drivers()
    for ref in (*TRACKERS.values(), *ROBOTS.values()):
        assert ref.partition(":")[0] in MODULES, ref
    subpackages = {_module_name(p.parent / "__init__.py")
                   for p in (ROOT / "drivers").glob("*/__init__.py")}
    assert subpackages - registered == set()
    for mod in DRIVER_INTERFACES:
        tree = ast.parse(MODULES[mod].read_text(encoding="utf-8"))
        drivers = [c.name for c in ast.walk(tree) if isinstance(c, ast.ClassDef)
                   for b in c.bases if isinstance(b, ast.Name) and b.id in ("Tracker", "Robot")]
        assert drivers == [], f"{MODULES[mod]}: {drivers} look like a driver; register it"


# ---------------------------------------------------------------------------------------------
# the synthetic violations: each rule refuses something, through the same check()

#: (fake module, its source, the line and the import check() must report)
SYNTHETIC = {
    "robcal": ("robcal", "import robcal.errors\n", 1, "robcal.errors"),
    "robcal.errors": ("robcal.errors",
                      "def lazy():\n    from robcal import net\n    return net\n",
                      2, "robcal.net"),  # a lazy import inside a function
    "robcal.net": ("robcal.net", "import socket\nimport numpy as np\n", 2, "numpy"),
    "robcal.tomlcheck": ("robcal.tomlcheck", "import tomllib\n\nimport robcal.geometry.pose\n",
                         3, "robcal.geometry.pose"),
    "robcal.geometry": ("robcal.geometry.fake", "from robcal.kinematics import nominal\n",
                        1, "robcal.kinematics"),
    "robcal.kinematics": ("robcal.kinematics.fake",
                          'import importlib\n\nsolver = importlib.import_module("robcal.solver")\n',
                          3, "robcal.solver"),  # importlib.import_module with a literal
    "robcal.solver": ("robcal.solver.fake",
                      "from typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n"
                      "    from robcal.drivers.robot import Robot\n",
                      4, "robcal.drivers.robot"),  # a TYPE_CHECKING import
    "robcal.drivers": ("robcal.drivers.fake", "from ..procedure.run import session\n",
                       1, "robcal.procedure.run.session"),  # a relative import
    "robcal.mocks": ("robcal.mocks.fake", 'codec = __import__("robcal.drivers.geocom.codec")\n',
                     1, "robcal.drivers.geocom.codec"),  # __import__ with a literal
    "robcal.procedure": ("robcal.procedure.fake",
                         "from robcal.drivers.robot import Robot\n"
                         "from robcal.drivers import registry\n"
                         "from robcal.drivers.t2sa import T2saTracker\n",
                         3, "robcal.drivers.t2sa"),  # a concrete driver beside two interfaces
    # each room of robcal.procedure refuses a room above it (or beside it)
    "robcal.procedure.setup": ("robcal.procedure.setup.fake",
                               "def lazy():\n"
                               "    from robcal.procedure.design.targets import resolve_targets\n",
                               2, "robcal.procedure.design.targets"),
    "robcal.procedure.design": ("robcal.procedure.design.fake",
                                "from robcal.procedure.setup import config\n"
                                "from ..outputs.result import noise_model\n",
                                2, "robcal.procedure.outputs.result"),
    "robcal.procedure.outputs": ("robcal.procedure.outputs.fake",
                                 "from ..design import reach\nfrom robcal.procedure.run import session\n",
                                 2, "robcal.procedure.run.session"),
    "robcal.procedure.check": ("robcal.procedure.check.fake",
                               "from robcal.procedure.outputs.result import noise_model\n"
                               "from robcal.procedure.run.plans import check_plan\n",
                               2, "robcal.procedure.run.plans"),
    "robcal.procedure.history": ("robcal.procedure.history.fake",
                                 "from robcal.procedure.check.check import append_history\n",
                                 1, "robcal.procedure.check.check"),
    "robcal.procedure.run": ("robcal.procedure.run.fake",
                             "from robcal.procedure.outputs.result import finish_run\n"
                             "from robcal.procedure.history import history\n",
                             2, "robcal.procedure.history.history"),
    "robcal.commands": ("robcal.commands.fake", "from robcal.cli import main\n", 1, "robcal.cli"),
    "robcal.cli": ("robcal.cli", "import argparse\nimport numpy\n", 2, "numpy"),
    "robcal.__main__": ("robcal.__main__", "from robcal.procedure.run import session\n",
                        1, "robcal.procedure.run.session"),
}


def test_every_rule_has_a_synthetic_violation() -> None:
    assert set(SYNTHETIC) == {r.layer for r in RULES}


@pytest.mark.parametrize("layer", sorted(SYNTHETIC))
def test_each_rule_refuses_its_synthetic_violation(layer: str, tmp_path: Path) -> None:
    mod, text, line, target = SYNTHETIC[layer]
    path = tmp_path / "fake.py"
    path.write_text(text, encoding="utf-8")
    found = check(mod, path, RULES, file=str(path))
    assert [(v.file, v.line, v.target, v.rule) for v in found] == [(str(path), line, target, layer)]
    message = str(found[0])
    assert f"{path}:{line}:" in message and f"imports {target}" in message
    assert f"the {layer} rule" in message


@pytest.mark.parametrize(("mod", "text", "target"), [
    ("robcal.procedure.fake", "from robcal.drivers import geocom\n", "robcal.drivers.geocom"),
    ("robcal.procedure.fake", "def f():\n    from robcal.mocks.cell import Cell\n",
     "robcal.mocks.cell"),
    ("robcal.procedure.fake", "import robcal.drivers.kuka_rsi.codec\n",
     "robcal.drivers.kuka_rsi.codec"),
    ("robcal.procedure.fake", 'from importlib import import_module\n'
                              'm = import_module(".mocks.serve", "robcal")\n', "robcal.mocks.serve"),
    ("robcal.mocks.sub.fake", "from ...drivers.modbus import codec\n",
     "robcal.drivers.modbus.codec"),
    ("robcal.drivers.geocom.fake", "from ...mocks import cell\n", "robcal.mocks.cell"),
    ("robcal.drivers.fake", "import robcal.solver\n", "robcal.solver"),
    ("robcal.solver.fake", "import matplotlib.pyplot\n", "matplotlib.pyplot"),
])
def test_more_violations_are_caught(mod: str, text: str, target: str) -> None:
    assert [v.target for v in check(mod, text, RULES)] == [target]


def test_allowed_imports_pass_the_checker() -> None:
    """The checker is not simply refusing everything: what the graph allows goes through."""
    text = ("from __future__ import annotations\nimport json\nimport numpy as np\n"
            "from robcal import __version__\nfrom robcal.drivers.robot import Robot\n"
            "from robcal.drivers import registry, tracker\nfrom robcal.solver import tcp\n"
            "from ..setup import steps\nfrom ..setup.journal import Journal\nfrom . import plans\n"
            "from robcal.procedure.design.targets import resolve_targets\n"
            'import importlib\nimportlib.import_module("robcal.geometry")\n')
    assert check("robcal.procedure.run.fake", text, RULES) == []
    assert check("robcal.drivers.geocom.fake", "from ..t2sa import T2saTracker\n"
                 "from robcal.drivers.geocom import codec\n", RULES) == []


def test_the_walker_reads_a_real_module() -> None:
    found = {t for _, t in imports("robcal.procedure.run.session",
                                   MODULES["robcal.procedure.run.session"].read_text("utf-8"))}
    assert "robcal.drivers.registry" in found


def test_poses_come_from_the_geometry_layer() -> None:
    """Poses have one home, :mod:`robcal.geometry`: the old ``robcal.solver.poses`` is gone and
    nothing in the tree imports it."""
    assert not (ROOT / "solver" / "poses.py").exists()
    bad = [f"{path.relative_to(ROOT)}:{line}: imports {t}" for mod, path in MODULES.items()
           for line, t in imports(mod, path.read_text(encoding="utf-8"),
                                  is_package=path.name == "__init__.py")
           if _under(t, "robcal.solver.poses")]
    assert bad == []


# ---------------------------------------------------------------------------------------------
# no import loop inside robcal.procedure (the room rules order the rooms; this covers a room's
# own modules too). Other folders are not held to it yet (mocks/ has a loop of its own: issue 23)

def import_loops(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected groups of more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                out.append(sorted(group))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def _graph_under(prefix: str) -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {}
    for mod, path in MODULES.items():
        if _under(mod, prefix):
            found = imports(mod, path.read_text(encoding="utf-8"), is_package=path.name == "__init__.py")
            graph[mod] = {t for _, t in found if _under(t, prefix) and t in MODULES and t != mod}
    return graph


def test_no_import_loop_inside_the_procedure() -> None:
    assert import_loops(_graph_under("robcal.procedure")) == []


def test_the_loop_finder_finds_a_loop() -> None:
    """The two loops the procedure once had (a lazy import each way counts) and a clean chain."""
    graph = {"plans": {"kindesign", "steps"}, "kindesign": {"plans"}, "steps": set(),
             "result": {"kinematics"}, "kinematics": {"session"}, "session": {"result"}}
    assert import_loops(graph) == [["kindesign", "plans"], ["kinematics", "result", "session"]]
    assert import_loops({"a": {"b"}, "b": {"c"}, "c": set()}) == []
