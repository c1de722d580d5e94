"""Driver option tables → the driver's frozen ``Options`` dataclass, strictly.

Every driver's ``from_options`` / ``from_table`` goes through :func:`options_from_table`: unknown
keys, missing required keys and values of the wrong type are a
:class:`~robcal.errors.ConfigError` naming the config location (``where``), the key and what was
expected; the dataclass's own ``__post_init__`` checks (ValueError) are reported the same way.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

from robcal.errors import ConfigError

T = TypeVar("T")


def _expected(default: Any) -> tuple[type, ...]:
    if isinstance(default, bool):
        return (bool,)
    if isinstance(default, int):
        return (int,)
    if isinstance(default, float):
        return (int, float)
    if isinstance(default, str):
        return (str,)
    return (object,)


def options_from_table(cls: type[T], table: dict[str, Any], *, where: str, driver: str,
                       required: tuple[str, ...] = (),
                       types: dict[str, tuple[type, ...]] | None = None,
                       extra_known: tuple[str, ...] = ()) -> T:
    """Build ``cls`` (a dataclass) from ``table``.

    The expected type of a key comes from its field's default (a float field also takes an int);
    ``types`` overrides it (needed for fields whose default is None). ``extra_known`` are keys the
    caller has already consumed (listed as known in the error message only).
    """
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(table) - set(fields))
    if unknown:
        known = ", ".join(sorted([*fields, *extra_known]))
        raise ConfigError(f"{where}: unknown option {unknown[0]!r} for driver {driver!r} (known: {known})")
    for key in required:
        if key not in table:
            raise ConfigError(f"{where}: option {key!r} is required for driver {driver!r}")
    values: dict[str, Any] = {}
    for key, value in table.items():
        default = fields[key].default
        if value is None and default is None:
            values[key] = None
            continue
        want = (types or {}).get(key) or _expected(default)
        if not isinstance(value, want) or (isinstance(value, bool) and bool not in want):
            names = " or ".join(t.__name__ for t in want)
            raise ConfigError(f"{where}: option {key!r} must be {names}, got {value!r}")
        values[key] = float(value) if float in want and not isinstance(value, bool) else value
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc
