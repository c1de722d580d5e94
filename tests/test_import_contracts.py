"""The layer graph as code: each contract walks the imports of the source tree (every ``import``
and ``from ... import`` in a module, at any depth: lazy imports inside functions count too, and
so do ``TYPE_CHECKING`` imports) and fails naming the file, the line and the import that breaks
it. docs/architecture.md draws the same graph.

    robcal.errors ← robcal.geometry ← robcal.kinematics
                  ↖ robcal.solver (numpy, scipy, geometry, kinematics)
    drivers  → geometry, errors, tomlcheck, net         (never procedure, never mocks)
    mocks    → geometry, kinematics, errors, tomlcheck, net, solver   (never drivers)
    procedure → solver, geometry, kinematics, the driver interfaces and registry
                (never mocks, never a concrete driver)
    commands / cli → everything (they wire the layers together)
"""

from __future__ import annotations

import ast
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
#: repository folder → import name (pyproject's wheel mapping)
PACKAGES = {"src/robcal": "robcal", "solver": "robcal.solver", "drivers": "robcal.drivers",
            "mocks": "robcal.mocks", "procedure": "robcal.procedure"}
STDLIB = frozenset(sys.stdlib_module_names) | {"__future__"}

#: the driver layer's shared modules; every other robcal.drivers.* module is a concrete driver
DRIVER_INTERFACES = frozenset({"robcal.drivers", "robcal.drivers.device", "robcal.drivers.robot",
                               "robcal.drivers.tracker", "robcal.drivers.registry",
                               "robcal.drivers.options", "robcal.drivers.transport",
                               "robcal.drivers.path_limits"})


def _module_name(path: Path) -> str:
    for folder, name in PACKAGES.items():
        base = ROOT / folder
        if path.is_relative_to(base):
            rel = path.relative_to(base).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            return ".".join([name, *parts])
    raise AssertionError(f"{path} is outside the package folders")


def _sources(prefix: str) -> Iterator[tuple[str, Path]]:
    """(module name, file) of every module whose name is ``prefix`` or below it."""
    for folder in PACKAGES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            mod = _module_name(path)
            if mod == prefix or mod.startswith(prefix + "."):
                yield mod, path


def _imports(mod: str, path: Path) -> Iterator[tuple[int, str]]:
    """(line, imported module) for every import in the file, relative ones resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            yield node.lineno, target
            for alias in node.names:  # `from robcal import mocks` imports robcal.mocks
                yield node.lineno, f"{target}.{alias.name}"


def _under(name: str, prefixes: frozenset[str] | set[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def _violations(layer: str, allowed: set[str], *, third_party: set[str] | None = None,
                forbidden: set[str] | None = None) -> list[str]:
    """Imports from ``layer`` of robcal modules outside ``allowed`` (or inside ``forbidden``),
    and, when ``third_party`` is given, of non-stdlib packages outside it."""
    out = []
    for mod, path in _sources(layer):
        for line, target in _imports(mod, path):
            top = target.partition(".")[0]
            where = f"{path.relative_to(ROOT)}:{line}: imports {target}"
            if top == "robcal":
                if target == "robcal" or _under(target, {layer}):
                    continue
                if forbidden is not None:
                    if _under(target, forbidden):
                        out.append(where)
                elif not _under(target, allowed):
                    out.append(where)
            elif third_party is not None and top not in STDLIB and top not in third_party:
                out.append(where)
    return sorted(set(out))


def test_the_walker_sees_lazy_relative_and_from_imports(tmp_path: Path) -> None:
    """The walker itself: a contract that cannot see an import would pass when broken."""
    f = ROOT / "procedure" / "session.py"
    found = {t for _, t in _imports("robcal.procedure.session", f)}
    assert "robcal.drivers.registry" in found
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from robcal.mocks.cell import Cell\n"
                   "from . import sibling\nimport numpy.linalg\n", encoding="utf-8")
    got = {t for _, t in _imports("robcal.procedure.m", src)}
    assert {"robcal.mocks.cell", "robcal.mocks.cell.Cell", "robcal.procedure.sibling",
            "numpy.linalg"} <= got


def test_solver_imports_only_numpy_scipy_geometry_and_errors() -> None:
    # robcal.kinematics too (the kinematic identification fits the arm model's error vector): it
    # is itself pure (numpy, geometry, errors; test_kinematics_imports_only_geometry_and_errors keeps it so)
    assert _violations("robcal.solver", {"robcal.geometry", "robcal.errors", "robcal.kinematics"},
                       third_party={"numpy", "scipy"}) == []


def test_geometry_imports_nothing_of_robcal_but_errors() -> None:
    assert _violations("robcal.geometry", {"robcal.errors"}, third_party={"numpy", "scipy"}) == []


def test_kinematics_imports_only_geometry_and_errors() -> None:
    assert _violations("robcal.kinematics", {"robcal.geometry", "robcal.errors"},
                       third_party={"numpy", "scipy"}) == []


def test_net_errors_and_tomlcheck_are_leaves() -> None:
    for leaf in ("robcal.net", "robcal.errors", "robcal.tomlcheck"):
        assert _violations(leaf, {"robcal.errors"}) == [], leaf


def test_procedure_never_imports_mocks_or_a_concrete_driver() -> None:
    bad = _violations("robcal.procedure", set(), forbidden={"robcal.mocks"})
    for mod, path in _sources("robcal.procedure"):
        for line, target in _imports(mod, path):
            if _under(target, {"robcal.drivers"}) and not (
                    target in DRIVER_INTERFACES or target.rpartition(".")[0] in DRIVER_INTERFACES):
                bad.append(f"{path.relative_to(ROOT)}:{line}: imports {target}")
    assert bad == []


def test_mocks_never_import_drivers() -> None:
    assert _violations("robcal.mocks", set(), forbidden={"robcal.drivers", "robcal.procedure"}) == []


def test_drivers_never_import_procedure_or_mocks() -> None:
    assert _violations("robcal.drivers", set(), forbidden={"robcal.procedure", "robcal.mocks"}) == []


@pytest.mark.parametrize("layer", ["robcal.solver", "robcal.geometry", "robcal.kinematics",
                                   "robcal.drivers", "robcal.mocks", "robcal.procedure"])
def test_no_layer_imports_the_command_line(layer: str) -> None:
    assert _violations(layer, set(), forbidden={"robcal.cli", "robcal.commands"}) == []


def test_poses_come_from_the_geometry_layer() -> None:
    """Poses have one home, :mod:`robcal.geometry`: the old ``robcal.solver.poses`` is gone and
    nothing in the tree imports it."""
    assert not (ROOT / "solver" / "poses.py").exists()
    bad = []
    for folder in PACKAGES:
        for path in sorted((ROOT / folder).rglob("*.py")):
            mod = _module_name(path)
            bad += [f"{path.relative_to(ROOT)}:{line}: imports {t}" for line, t in _imports(mod, path)
                    if _under(t, {"robcal.solver.poses"})]
    assert bad == []
