"""The house rule on module size: a module under ~500 lines, or its first lines say why it is one
concept (a ``Why ...`` sentence in the first lines of its docstring, where a reader opening it
meets it first)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
FOLDERS = ("drivers", "procedure", "solver", "mocks", "src")
LIMIT = 500  # lines
FIRST_LINES = 12


def _big_modules() -> list[Path]:
    return sorted(p for f in FOLDERS for p in (ROOT / f).rglob("*.py")
                  if len(p.read_text(encoding="utf-8").splitlines()) > LIMIT)


def says_why(text: str) -> bool:
    """The module's docstring says why in its first lines."""
    doc = ast.get_docstring(ast.parse(text), clean=False) or ""
    return any("why" in line.lower() for line in doc.splitlines()[:FIRST_LINES])


@pytest.mark.parametrize("path", _big_modules(), ids=lambda p: str(p.relative_to(ROOT)))
def test_a_module_over_the_limit_says_why_it_is_one_concept(path: Path) -> None:
    assert says_why(path.read_text(encoding="utf-8")), (
        f"{path.relative_to(ROOT)} has more than {LIMIT} lines and its first {FIRST_LINES} lines do "
        "not say why it is one concept: split it at a seam, or say why")


def test_the_check_reads_the_first_lines_only() -> None:
    first = '"""Title.\n\nWhy one module: one class.\n"""\nx = 1\n'
    late = '"""Title.\n' + "\n".join(["text"] * FIRST_LINES) + "\nWhy one module: too late.\n\"\"\"\n"
    assert says_why(first) and not says_why(late) and not says_why("x = 1\n# why\n")
