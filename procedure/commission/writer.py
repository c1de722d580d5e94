"""Commissioning, step 4: the site configuration as commented, strict TOML.

A :class:`Table` holds ``(key, value, why)`` entries; ``why`` is the comment after the value and
says where it came from (read, measured, designed, default, asked). :func:`raw_tables` turns a
parsed table (a dry-run's ``[mock]``, a driver's options) back into tables. :func:`render` writes
them; the result is parsed again by the config reader before it is written
(:func:`robcal.procedure.commission.commission.commission`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any


@dataclass
class Table:
    name: str                      # "tracker.options"; "[[mock.faults]]" style with array=True
    comment: str = ""
    entries: list[tuple[str, Any, str]] = field(default_factory=list)
    array: bool = False

    def add(self, key: str, value: Any, why: str = "") -> Table:
        self.entries.append((key, value, why))
        return self


def value_text(v: Any) -> str:
    """One TOML value (inline)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"not a finite number: {v!r}")
        text = repr(v)
        return text if any(c in text for c in ".en") else text + ".0"
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list | tuple):
        return "[" + ", ".join(value_text(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_key(k)} = {value_text(x)}" for k, x in v.items()) + "}"
    return json.dumps(str(v))  # dates and the like, as strings


def _key(k: str) -> str:
    return k if k and all(c.isalnum() or c in "-_" for c in k) else json.dumps(k)


def _entry(key: str, value: Any, why: str) -> list[str]:
    comment = f"   # {why}" if why else ""
    if isinstance(value, list) and value and all(isinstance(x, list) for x in value):
        out = [f"{_key(key)} = [{comment}"]
        out += [f"  {value_text(x)}," for x in value]
        return [*out, "]"]
    return [f"{_key(key)} = {value_text(value)}{comment}"]


def raw_tables(name: str, data: dict[str, Any], why: str = "") -> list[Table]:
    """A parsed table and its sub-tables (arrays of tables too), in the order TOML needs."""
    head = Table(name, why)
    subs: list[Table] = []
    for k, v in data.items():
        if isinstance(v, dict):
            subs += raw_tables(f"{name}.{_key(k)}", v, why and f"(part of [{name}]: {why})")
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                t = raw_tables(f"{name}.{_key(k)}", item, why and f"(part of [{name}]: {why})")
                t[0].array = True
                subs += t
        else:
            head.entries.append((k, v, ""))
    return [head, *subs]


def render(header: list[str], tables: list[Table]) -> str:
    lines = [f"# {h}" if h else "#" for h in header]
    for t in tables:
        lines.append("")
        if t.comment:
            lines += [f"# {c}" for c in t.comment.splitlines()]
        lines.append(f"[[{t.name}]]" if t.array else f"[{t.name}]")
        for key, value, why in t.entries:
            lines += _entry(key, value, why)
    return "\n".join(lines) + "\n"


__all__ = ["Table", "raw_tables", "render", "value_text"]
