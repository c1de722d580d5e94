"""Network addresses, parsed once: ``HOST:PORT`` text → ``(host, port)``.

``HOST`` may be a name, an IPv4 address or a bracketed IPv6 address (``[::1]:5501``); the port is
0-65535 (0 = any free port, where binding). Bad text is a :class:`~robcal.errors.ConfigError`
naming the option or field it came from.
"""

from __future__ import annotations

from robcal.errors import ConfigError


def parse_hostport(text: str, *, what: str, default_host: str | None = None) -> tuple[str, int]:
    """``"HOST:PORT"`` → ``(host, port)``.

    ``what`` names the source in the error (an option like ``--listen`` or a TOML field).
    ``default_host``: the host for ``":PORT"`` (e.g. ``"0.0.0.0"`` to listen on every
    interface); None makes the host required.
    """
    host, sep, port = str(text).rpartition(":")
    host = host.strip("[]")
    if not sep or not port.isdigit() or int(port) > 65535 or (not host and default_host is None):
        example = "e.g. 127.0.0.1:5501" if default_host is None else f"e.g. {default_host}:5501 or :5501"
        raise ConfigError(f"{what}: expected HOST:PORT ({example}), got {text!r}")
    return host or str(default_host), int(port)
