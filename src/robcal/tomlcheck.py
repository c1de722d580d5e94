"""Strict reading of TOML tables: every key checked, unknown keys refused, errors name the key.

Used for every configuration robcal reads (run configs, the simulated cell, Modbus register
profiles, every mock's option table). A table declared key by key (:class:`Option`,
:func:`read_options`; :func:`dataclass_options` and :func:`build_options` for a dataclass) is
read through the same :class:`Reader`. :func:`read_text` / :func:`read_toml` read a file for
every layer: an unreadable file, one that is not UTF-8 or not TOML is an error naming it.

Messages look like ``cells/a.toml: [mock.tracker].range_sigma_um: expected a number
>= 0, got -1``; a reader given the file's text (``source``) adds the line of the key
(``profiles/x.toml:42: [values.x].type: ...``), found by :func:`line_of`.

An unknown key is refused the same way wherever the table is read (a :class:`Reader`, a
driver's option table, a mock's table, ``[cell]``): :func:`unknown_key_error` names the file,
the key's line, the table and key and every key the table takes. A file read through
:func:`remember_source` (``load_config`` does) gets its lines also where only the file name and
table reach the check (``where="cells/a.toml: [robot.options]"``).
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from robcal.errors import ConfigError

T = TypeVar("T")


def _show(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."


#: the text of configuration files read so far (file name as given -> text), for the line of a
#: key where only "FILE: [table]" reaches the check (driver options, mock tables)
_SOURCES: dict[str, str] = {}
_WHERE = re.compile(r"^(?P<file>.+?): (?P<table>\[.*)$")


def remember_source(file: str, text: str) -> None:
    """Keep ``text`` as the source of ``file``, for line numbers in later errors."""
    _SOURCES[str(file)] = text


def source_of(file: str | None) -> str | None:
    return _SOURCES.get(str(file)) if file is not None else None


def unknown_key_error(where: str, key: str, known: Sequence[str] | set[str], *,
                      file: str | None = None, source: str | None = None,
                      what: str = "unknown key") -> ConfigError:
    """``FILE:LINE: [table].key: unknown key (known keys here: a, b, c)``. ``where`` is the
    table (``"[check]"``) or ``"FILE: [table]"``; the line comes from ``source`` or the text
    :func:`remember_source` kept for the file."""
    m = _WHERE.match(where) if file is None else None
    if m:
        file, where = m.group("file"), m.group("table")
    if source is None:
        source = source_of(file)
    line = line_of(source, where, key) if source is not None else None
    prefix = f"{file}{f':{line}' if line else ''}: " if file else ""
    path = f"{where}.{key}" if where else key
    names = ", ".join(sorted(set(known))) or "none"
    return ConfigError(f"{prefix}{path}: {what} (known keys here: {names})")


def read_text(path: str | Path, what: str, *,
              error: Callable[[str], Exception] = ConfigError) -> str:
    """The UTF-8 text of the file ``path``. A file that cannot be read, or is not UTF-8 text, is
    an ``error`` (a :class:`~robcal.errors.ConfigError` unless told) naming the file and what it
    was to be: ``cells/a.toml: cannot read the cell file: No such file or directory``,
    ``x.json: not UTF-8 text (expected the calibration)``."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise error(f"{p}: cannot read {what}: {exc.strerror or exc}") from exc
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise error(f"{p}: not UTF-8 text at byte {exc.start} (expected {what})") from None


def read_toml(path: str | Path, what: str) -> tuple[dict[str, Any], str]:
    """(the TOML document, its text) of the file ``path`` (:func:`read_text`); text that is not
    TOML is a :class:`~robcal.errors.ConfigError` naming the file and tomllib's line and column."""
    text = read_text(path, what)
    return parse_toml(text, str(Path(path))), text


def parse_toml(text: str, file: str) -> dict[str, Any]:
    """The TOML document ``text`` (of ``file``); not TOML: a :class:`~robcal.errors.ConfigError`
    naming the file and tomllib's line and column."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{file}: not valid TOML: {exc}") from exc


class Reader:
    """One TOML table: typed getters that remember which keys were read; ``done()`` refuses the rest."""

    def __init__(self, table: Any, where: str, file: str | None = None,
                 source: str | None = None) -> None:
        self.where = where  # e.g. "[mock.tracker]" or "[[mock.faults]] #2"
        self.file = file
        self.source = source  # the file's text, for line numbers in errors
        if not isinstance(table, dict):
            raise self.error(None, f"expected a table, got {type(table).__name__} {_show(table)}")
        self.table: dict[str, Any] = table
        self._seen: set[str] = set()

    # ---- errors -------------------------------------------------------------------------
    def path(self, key: str | None) -> str:
        if key is None:
            return self.where or "top level"
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str | None, msg: str) -> ConfigError:
        source = self.source if self.source is not None else source_of(self.file)
        line = line_of(source, self.where, key) if source is not None else None
        prefix = f"{self.file}{f':{line}' if line else ''}: " if self.file else ""
        return ConfigError(f"{prefix}{self.path(key)}: {msg}")

    # ---- structure ----------------------------------------------------------------------
    def has(self, key: str) -> bool:
        return key in self.table

    def sub(self, key: str, *, required: bool = False) -> Reader | None:
        """A sub-table ``[where.key]`` (None when absent and not required)."""
        self._seen.add(key)
        inner = self.where[1:-1] if self.where.startswith("[") and self.where.endswith("]") else self.where
        if key not in self.table:
            if required:  # named as the user writes it: [robot], [mock.kuka_rsi]
                name = f"[{inner}.{key}]" if inner else f"[{key}]"
                prefix = f"{self.file}: " if self.file else ""
                raise ConfigError(f"{prefix}{name}: missing (a table is required)")
            return None
        return Reader(self.table[key], f"[{inner}.{key}]" if inner else f"[{key}]", self.file,
                      self.source)

    def subs(self, key: str) -> list[Reader]:
        """An array of tables ``[[where.key]]`` (empty when absent)."""
        self._seen.add(key)
        if key not in self.table:
            return []
        v = self.table[key]
        inner = self.where.strip("[]")
        name = f"{inner}.{key}" if inner else key
        if not isinstance(v, list):
            raise self.error(key, f"expected an array of tables ([[{name}]]), got {_show(v)}")
        return [Reader(t, f"[[{name}]] #{i + 1}", self.file, self.source) for i, t in enumerate(v)]

    def known(self, *keys: str) -> None:
        """Declare keys the table takes that were not read (optional keys read only when
        present), so that ``done()`` accepts them and lists them among the known keys."""
        self._seen.update(keys)

    def done(self) -> None:
        extra = sorted(set(self.table) - self._seen)
        if extra:
            raise unknown_key_error(self.where, extra[0], self._seen, file=self.file or None,
                                    source=self.source)

    def rest(self) -> dict[str, Any]:
        """Every key not read yet (an option table forwarded whole to a driver, which checks it)."""
        out = {k: v for k, v in self.table.items() if k not in self._seen}
        self._seen.update(out)
        return out

    # ---- values -------------------------------------------------------------------------
    def raw(self, key: str, default: Any = None) -> Any:
        self._seen.add(key)
        return self.table.get(key, default)

    def number(self, key: str, default: float | None, *, min: float | None = None,
               max: float | None = None, min_open: bool = False, required: bool = False) -> float:
        self._seen.add(key)
        if key not in self.table:
            if required or default is None:
                raise self.error(key, "missing (a number is required)")
            return float(default)
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(float(v)):
            raise self.error(key, f"expected a finite number{_range_text(min, max, min_open)}, "
                                  f"got {_show(v)}")
        f = float(v)
        if (min is not None and (f < min or (min_open and f == min))) or (max is not None and f > max):
            raise self.error(key, f"expected a number{_range_text(min, max, min_open)}, got {_show(v)}")
        return f

    def integer(self, key: str, default: int, *, min: int | None = None,
                max: int | None = None) -> int:
        self._seen.add(key)
        if key not in self.table:
            return default
        v = self.table[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(key, f"expected an integer, got {_show(v)}")
        if (min is not None and v < min) or (max is not None and v > max):
            raise self.error(key, f"expected an integer{_range_text(min, max, False)}, got {v}")
        return int(v)

    def boolean(self, key: str, default: bool) -> bool:
        return bool(self._typed(key, default, bool, "true or false"))

    def _typed(self, key: str, default: Any, kind: type, expected: str) -> Any:
        """The value of ``key`` if it is a ``kind`` (``default`` when absent), else the error."""
        self._seen.add(key)
        if key not in self.table:
            return default
        v = self.table[key]
        if not isinstance(v, kind):
            raise self.error(key, f"expected {expected}, got {_show(v)}")
        return v

    def choice(self, key: str, default: str, choices: Sequence[str]) -> str:
        self._seen.add(key)
        if key not in self.table:
            return default
        v = self.table[key]
        if not isinstance(v, str) or v not in choices:
            raise self.error(key, f"expected one of {', '.join(repr(c) for c in choices)}, got {_show(v)}")
        return v

    def string(self, key: str, default: str) -> str:
        return str(self._typed(key, default, str, "a string"))

    def vector(self, key: str, n: int, default: Sequence[float] | None, *, what: str = "numbers",
               check: Callable[[np.ndarray], str | None] | None = None) -> np.ndarray | None:
        """A list of ``n`` finite numbers (None when absent and no default)."""
        self._seen.add(key)
        if key not in self.table:
            return None if default is None else np.asarray(default, dtype=np.float64)
        v = self.table[key]
        if not _finite_list(v, n):
            raise self.error(key, f"expected a list of {n} finite {what}, got {_show(v)}")
        a = np.asarray(v, dtype=np.float64)
        if check is not None and (msg := check(a)):
            raise self.error(key, f"{msg}, got {_show(v)}")
        return a

    def vector_list(self, key: str, n: int, *, what: str = "numbers") -> list[np.ndarray]:
        """A list of lists of ``n`` finite numbers (empty when absent); errors name the item."""
        self._seen.add(key)
        v = self.table.get(key, [])
        if not isinstance(v, list):
            raise self.error(key, f"expected a list of [{n} {what}] entries, got {_show(v)}")
        out = []
        for i, item in enumerate(v):
            if not _finite_list(item, n):
                raise self.error(f"{key}[{i}]", f"expected a list of {n} finite {what}, got {_show(item)}")
            out.append(np.asarray(item, dtype=np.float64))
        return out


def _finite_list(v: Any, n: int) -> bool:
    """``v`` is a list of ``n`` finite numbers (booleans are not numbers)."""
    return (isinstance(v, list) and len(v) == n
            and all(not isinstance(x, bool) and isinstance(x, int | float) and math.isfinite(float(x))
                    for x in v))


# ---- declared option tables (the mocks' tables) -------------------------------------------
@dataclass(frozen=True)
class Option:
    """What one key of a declared option table takes. ``kind``: ``"number"``, ``"integer"``,
    ``"boolean"``, ``"string"``, ``"choice"`` (one of ``choices``), ``"text"`` (a string, or a
    number written as its text: a version ``5.11``), ``"numbers"`` / ``"integers"`` /
    ``"strings"`` (a list, of ``length`` items when given; read as a tuple). ``min`` / ``max`` /
    ``min_open`` bound a number, an integer or every item of a list of numbers."""

    kind: str
    min: float | None = None
    max: float | None = None
    min_open: bool = False
    choices: tuple[str, ...] = ()
    length: int | None = None

    def read(self, r: Reader, key: str) -> Any:
        v = r.raw(key)
        if self.kind == "number":
            return r.number(key, None, min=self.min, max=self.max, min_open=self.min_open)
        if self.kind == "integer":
            return r.integer(key, 0, min=None if self.min is None else int(self.min),
                             max=None if self.max is None else int(self.max))
        if self.kind == "boolean":
            return r.boolean(key, False)
        if self.kind == "string":
            return r.string(key, "")
        if self.kind == "choice":
            return r.choice(key, "", self.choices)
        if self.kind == "text":
            if isinstance(v, str):
                return v
            if isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v):
                return repr(v)
            raise r.error(key, f"expected a string or a number, got {_show(v)}")
        if self.kind in ("numbers", "integers", "strings"):
            return self._items(r, key, v)
        raise ValueError(f"Option kind {self.kind!r} is not one of the kinds Option reads")

    def _items(self, r: Reader, key: str, v: Any) -> tuple[Any, ...]:
        item = {"numbers": "finite numbers", "integers": "integers", "strings": "strings"}[self.kind]
        count = "" if self.length is None else f"{self.length} "
        wanted = f"expected a list of {count}{item}{_range_text(self.min, self.max, self.min_open)}"
        if not isinstance(v, list) or (self.length is not None and len(v) != self.length):
            raise r.error(key, f"{wanted}, got {_show(v)}")
        for x in v:
            if self.kind == "strings":
                ok = isinstance(x, str)
            else:
                number = int if self.kind == "integers" else int | float
                ok = (not isinstance(x, bool) and isinstance(x, number) and math.isfinite(x)
                      and (self.min is None or x > self.min or (x == self.min and not self.min_open))
                      and (self.max is None or x <= self.max))
            if not ok:
                raise r.error(key, f"{wanted}, got {_show(v)}")
        return tuple(float(x) if self.kind == "numbers" else x for x in v)


def read_options(r: Reader, spec: Mapping[str, Option]) -> dict[str, Any]:
    """The keys of ``spec`` that the table holds, each read by its :class:`Option` (a bad value:
    the reader's error, naming the file, line and key and what was expected), every other key
    refused (:meth:`Reader.done`). Absent keys are left out: their defaults belong to what the
    options build (a dataclass, a constructor)."""
    out: dict[str, Any] = {}
    for key, opt in spec.items():
        if r.has(key):
            out[key] = opt.read(r, key)
        else:
            r.known(key)
    r.done()
    return out


_KINDS = {"int": "integer", "float": "number", "bool": "boolean", "str": "string",
          "tuple[float, ...]": "numbers", "tuple[int, ...]": "integers", "tuple[str, ...]": "strings"}


def dataclass_options(cls: type, **special: Option) -> dict[str, Option]:
    """The option spec of a dataclass's fields, each field's kind from its annotation (``int``,
    ``float``, ``bool``, ``str``, ``tuple[float, ...]``…, each perhaps ``| None``); ``special``
    gives a field its bounds or choices (or another kind)."""
    out: dict[str, Option] = {}
    for f in dataclasses.fields(cls):
        if f.name in special:
            out[f.name] = special[f.name]
            continue
        text = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
        kind = _KINDS.get(text.removesuffix(" | None"))
        if kind is None:
            raise TypeError(f"{cls.__name__}.{f.name}: no option kind for the annotation {text!r}")
        out[f.name] = Option(kind)
    return out


def build_options(cls: type[T], r: Reader, spec: Mapping[str, Option]) -> T:
    """``cls(**read_options(r, spec))``; the class's own checks (a ValueError or TypeError of its
    ``__post_init__``) are reported as the reader's errors, naming the file and table."""
    kw = read_options(r, spec)
    try:
        return cls(**kw)
    except (TypeError, ValueError) as exc:
        raise r.error(None, str(exc)) from exc


_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\[\]#]+?)\s*\]\]?\s*(#.*)?$")


def _dotted(name: str) -> str:
    return ".".join(part.strip().strip('"').strip("'") for part in name.split("."))


def line_of(source: str | None, where: str, key: str | None) -> int | None:
    """The 1-based line of ``key`` in the table ``where`` ("[a.b]", "[[a.b]] #2", "" for the top
    level) of TOML text ``source``; the table's header line when the key is not found there
    (e.g. an inline table), None when the table is not found either."""
    if not source:
        return None
    m = re.match(r"^(\[\[?)(.*?)\]\]?(?: #(\d+))?$", where.strip()) if where else None
    want_array = bool(m and m.group(1) == "[[")
    want_name = _dotted(m.group(2)) if m else ""
    want_nth = int(m.group(3)) if m and m.group(3) else 1
    bare = None if key is None else key.split("[", 1)[0]
    key_re = (re.compile(r"^\s*(?:" + re.escape(bare) + r"|\"" + re.escape(bare) + r"\"|'"
                         + re.escape(bare) + r"')\s*=") if bare else None)
    inside = not want_name
    header_line = None
    seen = 0
    for no, text in enumerate(source.splitlines(), start=1):
        h = _HEADER.match(text)
        if h:
            if (inside and header_line is not None) or (inside and not want_name):
                break
            if _dotted(h.group(2)) == want_name and (h.group(1) == "[[") == want_array:
                seen += 1
                if seen == want_nth:
                    inside, header_line = True, no
            continue
        if inside and key_re is not None and key_re.match(text):
            return no
    return header_line


def _range_text(lo: float | None, hi: float | None, lo_open: bool) -> str:
    if lo is not None and hi is not None:
        return f" in {'(' if lo_open else '['}{lo:g}, {hi:g}]"
    if lo is not None:
        return f" {'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f" <= {hi:g}"
    return ""
