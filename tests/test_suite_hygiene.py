"""A test of the suite itself: no wall-clock races in tests/ (issue 20).

A test waits on an event, a condition (a poll with a generous deadline, tests/waiting.py) or a
mock's clock; it never sleeps and then asserts, and never asserts how long something took on the
wall clock (figures like that belong to bench/ scripts that print them). Both fail on a loaded
machine (three pytest-xdist workers beside end-to-end runs on two cores). The checker parses every
tests/test_*.py and names ``file:line`` of:

1. a ``time.sleep(...)`` statement directly followed, in the same block, by an ``assert``;
2. an ``assert`` comparing (``<``, ``<=``, ``>``, ``>=``) an elapsed wall-clock expression: a
   difference with ``time.monotonic()`` / ``perf_counter()`` / ``time.time()`` (or their
   ``_ns`` forms) or with a name assigned from one of them, or a name assigned from such a
   difference (``elapsed = time.monotonic() - t0``).

3. a wait that fails the test when it runs out, shorter than ``MIN_WAIT_S`` (10 s): a deadline
   ``time.monotonic() + C`` (``C`` a number, or a parameter whose default is one), an
   ``assert x.wait(C)`` (an event, a process: ``wait(timeout=C)`` alike), and a
   ``t.join(C)`` right before an ``assert``. A condition met in milliseconds on an idle machine
   may take seconds beside other workers and an end-to-end run; tests/waiting.py waits 30 s.
   A negative wait (``pytest.raises(TimeoutExpired)``) is not one: it cannot fail by load.

Not flagged: a deadline poll (``assert time.monotonic() < deadline`` is not a difference),
differences on a mock's clock (``cell.clock.now() - t0``). A justified case may carry
``# hygiene: ok <reason>`` on the flagged line. Every test module is read, the busy-PC runs
(which make their own load) included.
"""

from __future__ import annotations

import ast
import itertools
import re
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent
WALL = {"monotonic", "perf_counter", "time", "monotonic_ns", "perf_counter_ns"}
OPT_OUT = re.compile(r"#\s*hygiene:\s*ok\s+\S")
BOUNDS = (ast.Lt, ast.LtE, ast.Gt, ast.GtE)


def _time_imports(tree: ast.Module) -> tuple[set[str], set[str]]:
    """Names bound by ``from time import ...``: (wall-clock functions, sleep)."""
    wall, sleep = set(), set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "time":
            for a in node.names:
                if a.name in WALL:
                    wall.add(a.asname or a.name)
                elif a.name == "sleep":
                    sleep.add(a.asname or a.name)
    return wall, sleep


def _is_time_call(node: ast.AST, attrs: set[str], bare: set[str]) -> bool:
    if not isinstance(node, ast.Call):
        return False
    f = node.func
    if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id == "time":
        return f.attr in attrs
    return isinstance(f, ast.Name) and f.id in bare


def _scopes(tree: ast.Module) -> list[ast.AST]:
    """The module's own statements and each top-level function (nested ones inside it)."""
    top = [n for n in tree.body if isinstance(n, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef)]
    module = ast.Module(body=[n for n in tree.body if n not in top], type_ignores=[])
    funcs: list[ast.AST] = []
    for n in top:
        if isinstance(n, ast.ClassDef):
            funcs += [m for m in n.body if isinstance(m, ast.FunctionDef | ast.AsyncFunctionDef)]
        else:
            funcs.append(n)
    return [module, *funcs]


MIN_WAIT_S = 10.0


def _number(node: ast.AST | None, defaults: dict[str, float]) -> float | None:
    """A numeric literal's value, or the default of the parameter ``node`` names."""
    if (isinstance(node, ast.Constant) and isinstance(node.value, int | float)
            and not isinstance(node.value, bool)):
        return float(node.value)
    if isinstance(node, ast.Name):
        return defaults.get(node.id)
    return None


def _defaults(scope: ast.AST) -> dict[str, float]:
    """Parameter name -> numeric default, of every function in ``scope``."""
    out: dict[str, float] = {}
    for f in ast.walk(scope):
        if isinstance(f, ast.FunctionDef | ast.AsyncFunctionDef):
            a = f.args
            pos = [*a.posonlyargs, *a.args]
            pairs = [*zip(pos[len(pos) - len(a.defaults):], a.defaults, strict=True),
                     *((k, d) for k, d in zip(a.kwonlyargs, a.kw_defaults, strict=True) if d is not None)]
            for arg, d in pairs:
                v = _number(d, {})
                if v is not None:
                    out[arg.arg] = v
    return out


def _wait_timeout(call: ast.AST, names: tuple[str, ...], defaults: dict[str, float]) -> float | None:
    """The timeout of ``x.NAME(C)`` / ``x.NAME(timeout=C)`` when it is a number."""
    if not (isinstance(call, ast.Call) and isinstance(call.func, ast.Attribute) and call.func.attr in names):
        return None
    arg = call.args[0] if call.args else next((k.value for k in call.keywords if k.arg == "timeout"), None)
    return _number(arg, defaults)


def find_races(source: str, filename: str = "<source>") -> list[str]:
    """``file:line: what`` for each sleep-then-assert, each wall-clock bound and each short wait
    in ``source``."""
    tree = ast.parse(source, filename)
    lines = source.splitlines()
    wall_names, sleep_names = _time_imports(tree)

    def is_wall(n: ast.AST) -> bool:
        return _is_time_call(n, WALL, wall_names)

    def opted_out(lineno: int) -> bool:
        return 0 < lineno <= len(lines) and OPT_OUT.search(lines[lineno - 1]) is not None

    found: list[str] = []
    # 1. time.sleep(...) then assert, in the same block
    for node in ast.walk(tree):
        for field in ("body", "orelse", "finalbody"):
            block = getattr(node, field, None)
            if not isinstance(block, list):
                continue
            for a, b in itertools.pairwise(block):
                if (isinstance(a, ast.Expr) and _is_time_call(a.value, {"sleep"}, sleep_names)
                        and isinstance(b, ast.Assert)
                        and not opted_out(a.lineno) and not opted_out(b.lineno)):
                    found.append(f"{filename}:{b.lineno}: assert right after time.sleep() (line {a.lineno}): "
                                 "wait on an event or a condition instead")
    # 2. asserts bounding an elapsed wall-clock expression
    for scope in _scopes(tree):
        assigns = [n for n in ast.walk(scope) if isinstance(n, ast.Assign | ast.AnnAssign)]

        def targets(n: ast.Assign | ast.AnnAssign) -> list[str]:
            ts = n.targets if isinstance(n, ast.Assign) else [n.target]
            return [t.id for t in ts if isinstance(t, ast.Name)]

        stamps = {name for n in assigns if n.value is not None and is_wall(n.value) for name in targets(n)}
        elapsed: set[str] = set()

        def is_elapsed(expr: ast.AST, stamps: set[str] = stamps, elapsed: set[str] = elapsed) -> bool:
            for sub in ast.walk(expr):
                if isinstance(sub, ast.BinOp) and isinstance(sub.op, ast.Sub) and any(
                        is_wall(side) or (isinstance(side, ast.Name) and side.id in stamps)
                        for side in (sub.left, sub.right)):
                    return True
                if isinstance(sub, ast.Name) and sub.id in elapsed:
                    return True
            return False

        changed = True
        while changed:  # names computed from differences (or from such names), to a fixpoint
            changed = False
            for n in assigns:
                if n.value is not None and is_elapsed(n.value):
                    new = set(targets(n)) - elapsed
                    if new:
                        elapsed |= new
                        changed = True
        for node in ast.walk(scope):
            if not isinstance(node, ast.Assert) or opted_out(node.lineno):
                continue
            for cmp in (c for c in ast.walk(node.test) if isinstance(c, ast.Compare)):
                if any(isinstance(op, BOUNDS) for op in cmp.ops) and any(
                        is_elapsed(side) for side in (cmp.left, *cmp.comparators)):
                    found.append(f"{filename}:{node.lineno}: assert bounds an elapsed wall-clock time: "
                                 "assert the behaviour (or a figure the code reports); bench/ prints times")
                    break
    # 3. waits that fail the test, shorter than MIN_WAIT_S
    for scope in _scopes(tree):
        defaults = _defaults(scope)
        short = (f"shorter than {MIN_WAIT_S:g} s fails on a loaded machine: wait on the condition "
                 "(tests/waiting.py)")
        for node in ast.walk(scope):
            if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add) and not opted_out(node.lineno):
                for wall, other in ((node.left, node.right), (node.right, node.left)):
                    c = _number(other, defaults) if is_wall(wall) else None
                    if c is not None and c < MIN_WAIT_S:
                        found.append(f"{filename}:{node.lineno}: a deadline of {c:g} s {short}")
            if isinstance(node, ast.Assert) and not opted_out(node.lineno):
                for call in ast.walk(node.test):
                    c = _wait_timeout(call, ("wait",), defaults)
                    if c is not None and c < MIN_WAIT_S:
                        found.append(f"{filename}:{node.lineno}: an asserted wait of {c:g} s {short}")
        for node in ast.walk(scope):
            for field in ("body", "orelse", "finalbody"):
                block = getattr(node, field, None)
                if not isinstance(block, list):
                    continue
                for a, b in itertools.pairwise(block):
                    c = _wait_timeout(a.value, ("join",), defaults) if isinstance(a, ast.Expr) else None
                    if (c is not None and c < MIN_WAIT_S and isinstance(b, ast.Assert)
                            and not opted_out(a.lineno) and not opted_out(b.lineno)):
                        found.append(f"{filename}:{b.lineno}: assert after a join of {c:g} s "
                                     f"(line {a.lineno}) {short}")
    return sorted(set(found), key=lambda s: int(s.split(":")[1]))


def _checked_files() -> list[Path]:
    return sorted(TESTS.glob("test_*.py"))


def test_the_suite_has_no_wall_clock_races() -> None:
    files = _checked_files()
    assert len(files) > 50 and Path(__file__) in files
    found = [hit for p in files for hit in find_races(p.read_text(), f"tests/{p.name}")]
    assert not found, "wall-clock races in tests/ (issue 20):\n" + "\n".join(found)


CAUGHT = [
    ("import time\ndef test():\n    time.sleep(0.1)\n    assert x\n", [4]),
    ("import time\ndef test():\n    with m:\n        go()\n        time.sleep(0.3)\n"
     "        assert m.ok\n", [6]),
    ("from time import sleep\ndef test():\n    for _ in r:\n        sleep(1)\n        assert a == b\n", [5]),
    ("import time\ndef test():\n    t0 = time.monotonic()\n    run()\n"
     "    assert time.monotonic() - t0 < 1.0\n", [5]),
    ("import time\ndef test():\n    t0 = time.perf_counter()\n    run()\n"
     "    elapsed = time.perf_counter() - t0\n    assert 2.9 < elapsed < 6.0\n", [6]),
    ("import time\ndef test():\n    a = time.time()\n    b = time.time()\n    dt = b - a\n"
     "    duration = dt * 2\n    assert duration >= 0.1, duration\n", [7]),
    ("from time import monotonic as mono\ndef test():\n    t = mono()\n    go()\n"
     "    assert mono() - t > 0.3\n", [5]),
    ("import time\nclass T:\n    def test(self):\n        t0 = time.monotonic_ns()\n"
     "        assert (time.monotonic_ns() - t0) / 1e9 < 2\n", [5]),
    # 3. short waits that fail the test
    ("import time\ndef become(s, n):\n    deadline = time.monotonic() + 2.0\n"
     "    while s.n != n and time.monotonic() < deadline:\n        time.sleep(0.005)\n"
     "    return s.n == n\n", [3]),
    ("import time\ndef wait_for(cond, limit_s=5.0):\n    end = limit_s + time.monotonic()\n"
     "    while not cond():\n        assert time.monotonic() < end\n", [3]),
    ("def test(ev, proc):\n    assert ev.wait(5.0)\n    assert proc.wait(timeout=2) == 0\n", [2, 3]),
    ("def test(t):\n    t.join(3)\n    assert not t.is_alive()\n", [3]),
]

CLEAN = [
    # a deadline poll: fails only if the condition never comes
    "import time\ndef test():\n    deadline = time.monotonic() + 30\n    while not ok():\n"
    "        assert time.monotonic() < deadline\n        time.sleep(0.01)\n",
    # a sleep not followed by an assert; an assert not right after a sleep
    "import time\ndef test():\n    time.sleep(0.1)\n    x = read()\n    assert x\n",
    # differences on a mock's clock, equalities on wall stamps
    "import time\ndef test(cell):\n    t0 = cell.clock.now()\n    run()\n"
    "    assert cell.clock.now() - t0 > 0.3\n    t1 = time.monotonic()\n    assert t1 == t1\n",
    # the same name as a wall stamp in another function is not this one's
    "import time\ndef a():\n    t0 = time.monotonic()\n    return t0\ndef test(mock):\n    t0 = mock.t()\n"
    "    assert mock.t() - t0 > 0.1\n",
    # a justified case, opted out on its line
    "import time\ndef test():\n    t0 = time.monotonic()\n    go()\n"
    "    assert time.monotonic() - t0 >= 0.1  # hygiene: ok a lower bound load cannot break\n",
    "import time\ndef test():\n    time.sleep(0.1)  # hygiene: ok the sleep is the behaviour under test\n"
    "    assert True\n",
    # clock.sleep is a mock's clock, not time.sleep
    "def test(cell):\n    cell.clock.sleep(1.0)\n    assert cell.ok\n",
    # generous waits, a negative wait, a join not followed by an assert, a mock-clock deadline
    "import time\ndef test(ev, proc, t, cell):\n    deadline = time.monotonic() + 30\n"
    "    assert ev.wait(30.0)\n"
    "    with pytest.raises(TimeoutExpired):\n        proc.wait(timeout=1.5)\n    t.join(1.0)\n    x = 1\n"
    "    end = cell.clock.now() + 2.0\n    assert x\n",
]


@pytest.mark.parametrize("source, lines", CAUGHT)
def test_the_checker_catches(source: str, lines: list[int]) -> None:
    found = find_races(source, "t.py")
    assert [int(f.split(":")[1]) for f in found] == lines, found


@pytest.mark.parametrize("source", CLEAN)
def test_the_checker_passes(source: str) -> None:
    assert find_races(source, "t.py") == []


def test_an_opt_out_needs_a_reason() -> None:
    src = "import time\ndef test():\n    time.sleep(0.1)\n    assert x  # hygiene: ok\n"
    assert len(find_races(src, "t.py")) == 1
