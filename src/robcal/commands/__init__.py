"""Sub-commands of the ``robcal`` CLI: each module defines ``register(sub, mock_sub)``."""

from __future__ import annotations

import json
from typing import Any

from robcal.errors import ConfigError


def parse_kv_options(pairs: list[str]) -> dict[str, Any]:
    """``--option KEY=VALUE`` pairs → a driver option table (VALUE read as JSON when it is JSON,
    else kept as a string)."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"--option {pair!r}: expected KEY=VALUE")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out
