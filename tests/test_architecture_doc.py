"""docs/architecture.md held against the code: every claim of it that a test can check.

The document is read here, not copied: each test parses the part of it that makes a claim (the
layout table, the layer graph, the driver interfaces, the rooms of procedure/, the mocks' option
readers, the cell's parts, the errors, the robot models, the commands) and compares it with what
the tree holds, so a change to either side that the other does not follow fails, naming both.
The layer graph's rules themselves are enforced by tests/test_import_contracts.py; here the
document's drawing of them is compared with those rules.
"""

from __future__ import annotations

import ast
import importlib
import re
from pathlib import Path

import pytest
from test_import_contracts import DRIVER_INTERFACES, MODULES, RULES, Rule, imports

ROOT = Path(__file__).resolve().parent.parent
DOC = (ROOT / "docs" / "architecture.md").read_text(encoding="utf-8")


def _section(title: str) -> str:
    """The text of the ``## title`` section (up to the next ``## ``)."""
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", DOC, re.M | re.S)
    assert m, f"docs/architecture.md has no section {title!r}"
    return m.group(1)


def _table(text: str) -> list[list[str]]:
    """The body rows of the first Markdown table in ``text``, cells stripped."""
    rows = [line for line in text.splitlines() if line.startswith("|")]
    return [[c.strip() for c in r.strip("|").split("|")] for r in rows[2:]]


def _names(cell: str) -> list[str]:
    return re.findall(r"`([^`]+)`", cell)


# ---- the layout ------------------------------------------------------------------------------

LAYOUT = _table(_section("Layout"))


@pytest.mark.parametrize("row", LAYOUT, ids=lambda r: r[0])
def test_every_folder_of_the_layout_exists_with_the_files_it_names(row: list[str]) -> None:
    folder = ROOT / _names(row[0])[0]
    assert folder.is_dir(), f"the layout names {folder.relative_to(ROOT)}/, which does not exist"
    named = [n for n in _names(row[2]) if re.fullmatch(r"[\w./]+(\.py|/)", n)]
    missing = [n for n in named if not any(folder.rglob(n.rstrip("/")))]
    assert missing == [], f"{row[0]}: the layout names {missing}, not found under it"


def test_the_layout_gives_each_package_folder_its_import_name() -> None:
    import_names = {_names(r[0])[0].rstrip("/"): _names(r[1])[0] for r in LAYOUT if _names(r[1])}
    for folder, name in import_names.items():
        module = importlib.import_module(name)
        where = Path(module.__file__ or "").resolve().parent
        assert where.name == Path(folder).name, f"{name} lives in {where}, the layout says {folder}/"


# ---- the layer graph -------------------------------------------------------------------------

def _layer_graph() -> dict[str, str]:
    """layer (``robcal.x`` or a procedure room ``robcal.procedure.room``) → what the drawing
    says it may import (one line of text, the notes in parentheses taken out)."""
    block = re.search(r"```\n(robcal \(root module\).*?)```", _section("The layer graph"), re.S)
    assert block, "no layer-graph drawing in 'The layer graph'"
    entries: dict[str, list[str]] = {}
    current = ""
    for line in block.group(1).splitlines():
        m = re.match(r"\s*(robcal[\w.]*|\.\w+)\b[^→]*→(.*)", line)
        if m:
            name = m.group(1)
            current = f"robcal.procedure{name}" if name.startswith(".") else name
            entries[current] = [m.group(2)]
        elif current:
            entries[current].append(line)
    text = {k: re.sub(r"\([^)]*\)", " ", " ".join(v), flags=re.S) for k, v in entries.items()}
    return {k: v.split(";")[0] for k, v in text.items()}


GRAPH = _layer_graph()
FILLER = {"and", "the", "driver", "interfaces", "nothing", "no", "other", "room", "every", "layer",
          "but", "s", "ur_rtde"}
TOP_LAYERS = {r.layer for r in RULES if r.layer.count(".") == 1} - {"robcal.__main__"}


def _drawn(layer: str) -> tuple[set[str], set[str], set[str]]:
    """(robcal packages, robcal modules, third-party names) the drawing allows ``layer``."""
    text = GRAPH[layer]
    packages: set[str] = set()
    modules: set[str] = set()
    third: set[str] = set()
    if "every layer" in text:
        packages |= TOP_LAYERS - {layer} - ({"robcal.cli"} if "but robcal.cli" in text else set())
    if "driver interfaces" in text:
        modules |= DRIVER_INTERFACES
    for word in re.findall(r"[A-Za-z_][\w.]*", text.replace("every layer but robcal.cli", "")):
        if word in FILLER:
            continue
        if layer.startswith("robcal.procedure.") and f"robcal.procedure.{word}" in GRAPH:
            packages.add(f"robcal.procedure.{word}")
        elif word.startswith("robcal.") and word in MODULES and not any(r.layer == word for r in RULES):
            modules.add(word)
        elif word.startswith("robcal.") or f"robcal.{word}" in {r.layer for r in RULES}:
            packages.add(word if word.startswith("robcal.") else f"robcal.{word}")
        else:
            third.add(word)
    return packages, modules, third


def _rule(layer: str) -> Rule:
    (rule,) = [r for r in RULES if r.layer == layer]
    return rule


def test_the_drawing_has_a_line_for_every_rule_and_no_other() -> None:
    assert set(GRAPH) == {r.layer for r in RULES}


@pytest.mark.parametrize("layer", sorted(GRAPH))
def test_the_drawn_layer_graph_is_the_enforced_one(layer: str) -> None:
    packages, modules, third = _drawn(layer)
    rule = _rule(layer)
    if layer.startswith("robcal.procedure."):  # a room: the procedure's allowance and the rooms below
        outer = _rule("robcal.procedure")
        assert {p for p in rule.packages if p.startswith("robcal.procedure.")} == packages, layer
        assert rule.packages - packages == outer.packages and rule.third_party == outer.third_party
        assert rule.modules == outer.modules
        return
    drawn_and_enforced = (
        (packages, set(rule.packages), "packages"), (modules, set(rule.modules), "modules"),
        (third, set(rule.third_party), "third-party packages"))
    for drawn, enforced, what in drawn_and_enforced:
        assert drawn == enforced, f"{layer}: {what} drawn {sorted(drawn)}, enforced {sorted(enforced)}"


def test_the_drawing_parser_reads_what_it_is_given() -> None:
    """The parser's own check: a line it could not read would make the comparison vacuous."""
    assert _drawn("robcal.errors") == (set(), set(), set())
    assert _drawn("robcal.tomlcheck") == ({"robcal.errors"}, set(), {"numpy"})
    assert "robcal.mocks.serve" in _drawn("robcal.mocks.devices")[1]
    assert _drawn("robcal.procedure.commission")[0] == {
        f"robcal.procedure.{r}" for r in ("setup", "design", "outputs", "run")}


def test_the_driver_interfaces_are_the_files_the_document_lists() -> None:
    para = re.search(r"\*\*The driver interfaces\*\*(.*?)\n\n", DOC, re.S)
    assert para, "no paragraph on the driver interfaces"
    listed = re.search(r"\(([^)]*)\) except", para.group(1), re.S)
    assert listed
    named = {f"robcal.drivers.{n.removesuffix('.py')}" for n in _names(listed.group(1))}
    assert named == DRIVER_INTERFACES - {"robcal.drivers"}
    single = _names(para.group(1)[listed.end():])[0]
    assert f"robcal.drivers.{single.removesuffix('.py')}" in MODULES
    assert f"robcal.drivers.{single.removesuffix('.py')}" not in DRIVER_INTERFACES


# ---- the rooms of procedure/ ----------------------------------------------------------------

ROOMS = {_names(r[0])[0].rstrip("/"): _names(r[1]) for r in _table(_section("The rooms of procedure/"))}


def test_the_rooms_table_lists_every_room() -> None:
    on_disk = {p.name for p in (ROOT / "procedure").iterdir() if (p / "__init__.py").is_file()}
    assert set(ROOMS) == on_disk
    count = re.search(r"`procedure/` is (\w+) sub-packages", _section("The rooms of procedure/"))
    assert count and count.group(1) == {6: "six", 7: "seven", 8: "eight"}.get(len(on_disk))


@pytest.mark.parametrize("room", sorted(ROOMS))
def test_the_rooms_table_lists_exactly_the_modules_of_each_room(room: str) -> None:
    on_disk = {p.stem for p in (ROOT / "procedure" / room).glob("*.py") if p.stem != "__init__"}
    assert set(ROOMS[room]) == on_disk, f"procedure/{room}/: the table lists {sorted(ROOMS[room])}"


# ---- the mocks -------------------------------------------------------------------------------

MOCKS = _section("Mocks")


def _mock_modules() -> dict[str, str]:
    """driver name → the module of the mock that plays it (mocks/serve.py)."""
    from robcal.mocks.serve import MOCK_ROBOTS, MOCK_TRACKERS

    return {k: v.partition(":")[0] for k, v in {**MOCK_TRACKERS, **MOCK_ROBOTS}.items()}


def _source_of_package(module: str) -> str:
    """The text of ``module`` and, for a mock that is a folder, of every module in it."""
    path = MODULES[module]
    files = sorted(path.parent.glob("*.py")) if path.name == "__init__.py" else [path]
    return "\n".join(f.read_text(encoding="utf-8") for f in files)


#: how the document says each mock reads its [mock.<name>] table: the reader's entry point
READERS = {"geocom": "Reader(", "t2sa": "Reader(", "modbus": "read_options(", "cia402-can": "read_options(",
           "piper-can": "read_options(", "kuka-rsi": "build_options(", "ur-rtde": "build_options("}
#: the names the document gives those mocks in that paragraph
DOC_NAMES = {"geocom": "GeoComServer.from_table", "t2sa": "T2saServer.from_table", "modbus": "Modbus",
             "cia402-can": "CiA 402", "piper-can": "PiPER", "kuka-rsi": "KUKA RSI", "ur-rtde": "UR"}


def test_every_registered_mock_is_named_in_the_option_readers_paragraph() -> None:
    assert set(READERS) == set(_mock_modules())
    para = MOCKS[MOCKS.index("options go through the one strict reader"):]
    para = para[: para.index("\n\n")]
    for name, doc_name in DOC_NAMES.items():
        assert doc_name in para, f"the mocks' option paragraph does not say how {name} reads its table"


@pytest.mark.parametrize("driver", sorted(READERS))
def test_every_mock_reads_its_options_through_the_strict_reader(driver: str) -> None:
    module = _mock_modules()[driver]
    text = _source_of_package(module)
    assert "robcal.tomlcheck" in text, f"{module} does not use robcal.tomlcheck"
    assert READERS[driver] in text, f"{module}: the document says it reads its table with {READERS[driver]}"


def test_no_part_of_the_cell_imports_the_world() -> None:
    """"No part imports world.py": the cell's parts reach the cell only through what they are handed."""
    parts = {m: p for m, p in MODULES.items()
             if m.startswith("robcal.mocks.cell.") and m != "robcal.mocks.cell.world"}
    assert parts
    bad = [m for m, p in parts.items()
           for _, t in imports(m, p.read_text(encoding="utf-8"), is_package=p.name == "__init__.py")
           if t == "robcal.mocks.cell.world"]
    assert bad == []


def test_the_cell_re_exports_the_parts_the_document_names() -> None:
    para = MOCKS[MOCKS.index("The cell (`mocks/cell/`)"):]
    para = para[: para.index("\n\n")]
    world = importlib.import_module("robcal.mocks.cell.world")
    files = [n for n in _names(para) if n.endswith(".py")]
    classes = [n for n in _names(para) if re.fullmatch(r"[A-Z]\w+", n) and n != "CellView"]
    assert len(files) >= 8 and len(classes) >= 6
    assert [f for f in files if not (ROOT / "mocks" / "cell" / f).is_file()] == []
    assert [c for c in classes if not hasattr(world, c)] == []
    assert "class CellView" in (ROOT / "mocks" / "cell" / "sim_tracker.py").read_text(encoding="utf-8")


def test_the_device_modules_the_document_names_exist() -> None:
    para = MOCKS[MOCKS.index("The devices (`mocks/devices/`)"):]
    para = para[: para.index("\n\n")]
    devices = ROOT / "mocks" / "devices"
    for name in (n for n in _names(para) if n.endswith(".py")):
        assert any(devices.rglob(name)), f"the document names mocks/devices/…/{name}, not found"
    ctl = (devices / "kuka_rsi_controller.py").read_text(encoding="utf-8")
    assert "_CycleLoop" in para and "class _CycleLoop" in ctl
    assert "TcpLineServer" in para and "class TcpLineServer" in (devices / "_serving.py").read_text("utf-8")


# ---- errors, robot models, commands ------------------------------------------------------------

def test_the_errors_inherit_the_builtins_and_exit_codes_the_document_gives() -> None:
    import builtins

    from robcal import errors

    text = " ".join(_section("Errors").split())
    pairs = re.findall(r"`(\w+)\((\w+)\)`", text)
    assert len(pairs) >= 3
    for name, builtin in pairs:
        assert issubclass(getattr(errors, name), getattr(builtins, builtin)), name
    assert errors.ConfigError.exit_code == 2
    for name in ("DeviceError", "DeviceTimeoutError", "ConnectionLostError", "ProtocolError"):
        assert f"`{name}`" in text and getattr(errors, name).exit_code == 3, name
    assert "robot and tracker faults" in text  # DeviceError's subclasses
    assert errors.RobotFaultError.exit_code == errors.TrackerError.exit_code == 3


def test_every_robot_model_has_its_repeatability_and_its_cell_defaults() -> None:
    """"one line in MODELS and in REPEATABILITY_MM … a default geometry line (_ROBOT_DEFAULTS)"."""
    from robcal import kinematics

    text = _section("Robot models (`robcal.kinematics`)")
    assert "`MODELS`" in text and "`REPEATABILITY_MM`" in text and "`_ROBOT_DEFAULTS`" in text
    assert set(kinematics.MODELS) == set(kinematics.REPEATABILITY_MM)
    world = ast.parse((ROOT / "mocks" / "cell" / "world.py").read_text(encoding="utf-8"))
    (defaults,) = [n.value for n in ast.walk(world) if isinstance(n, ast.Assign)
                   and any(isinstance(t, ast.Name) and t.id == "_ROBOT_DEFAULTS" for t in n.targets)]
    assert isinstance(defaults, ast.Dict)
    assert {ast.literal_eval(k) for k in defaults.keys if k is not None} == set(kinematics.MODELS)


def test_every_command_module_is_wired_by_one_name_in_the_cli() -> None:
    """"CLI command: src/robcal/commands/<area>.py with register(sub, mock_sub); one name in
    COMMAND_MODULES"."""
    from robcal.cli import COMMAND_MODULES

    on_disk = {p.stem for p in (ROOT / "src" / "robcal" / "commands").glob("*.py") if p.stem != "__init__"}
    assert set(COMMAND_MODULES) == on_disk and len(COMMAND_MODULES) == len(on_disk)
    assert all(callable(getattr(importlib.import_module(f"robcal.commands.{m}"), "register", None))
               for m in COMMAND_MODULES)
    assert "`COMMAND_MODULES`" in DOC
