"""Driver option tables → the driver's frozen ``Options`` dataclass, strictly.

Every driver's ``from_options`` / ``from_table`` goes through :func:`options_from_table`: unknown
keys, missing required keys and values of the wrong type are a
:class:`~robcal.errors.ConfigError` naming the config location (``where``), the key and what was
expected; the dataclass's own ``__post_init__`` checks (ValueError) are reported the same way.

Number ranges are declared on the field, once: ``timeout_s: float = positive(1.0)`` (a finite
number > 0) or ``non_negative(0.0)`` (a finite number >= 0; a None default also takes None).
:func:`check_numbers` enforces them, naming the option, the value and what was expected; a
dataclass calls it from ``__post_init__`` (so a directly built ``Options`` is checked too) and
:func:`options_from_table` calls it for every options class.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, TypeVar

from robcal.errors import ConfigError
from robcal.tomlcheck import unknown_key_error

T = TypeVar("T")

_RANGE = "robcal.range"  # the field metadata key: (lowest, lowest allowed?) and its wording
_RANGES = {"positive": (False, "a finite number > 0"), "non_negative": (True, "a finite number >= 0")}


def positive(default: Any) -> Any:
    """A dataclass field with ``default`` that must be a finite number > 0 (None if the default
    is None)."""
    return dataclasses.field(default=default, metadata={_RANGE: "positive"})


def non_negative(default: Any) -> Any:
    """A dataclass field with ``default`` that must be a finite number >= 0 (None if the default
    is None)."""
    return dataclasses.field(default=default, metadata={_RANGE: "non_negative"})


def check_numbers(options: Any) -> None:
    """Raise ``ValueError("option 'poll_s' must be a finite number > 0, not -0.5")`` for the first
    field declared :func:`positive` / :func:`non_negative` whose value is not: NaN, ±inf, a bool
    or a non-number are refused as well as a value out of range."""
    for f in dataclasses.fields(options):
        kind = f.metadata.get(_RANGE)
        if kind is None:
            continue
        v = getattr(options, f.name)
        if v is None and f.default is None:
            continue
        zero_ok, wanted = _RANGES[kind]
        number = isinstance(v, int | float) and not isinstance(v, bool)
        if not (number and math.isfinite(v) and (v > 0 or (zero_ok and v == 0))):
            raise ValueError(f"option {f.name!r} must be {wanted}, not {v!r}")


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
        raise unknown_key_error(where, unknown[0], [*fields, *extra_known],
                                what=f"unknown option for driver {driver!r}")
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
        opts = cls(**values)
        check_numbers(opts)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc
    return opts
