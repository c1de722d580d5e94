"""The options of ``driver = "modbus"`` and the controller's address they name."""

from __future__ import annotations

from dataclasses import dataclass

from robcal.drivers.options import check_numbers, non_negative, positive
from robcal.errors import ConfigError


@dataclass(frozen=True)
class ModbusOptions:
    """Options of the ``modbus`` driver (``[robot.options]`` with ``driver = "modbus"``).

    ``url``: the controller (``modbus://HOST:PORT``, ``HOST:PORT``, or ``HOST`` with the
    profile's port). ``profile``: a shipped profile name or a profile file. ``device_id``: the
    Modbus unit id (-1: the profile's). ``timeout_s``: per request. ``busy_retry_s``: how long
    exception 06 is retried. ``reconnect_s``: how long to try to reconnect after a drop.
    ``poll_s``: status poll interval during a move. ``ack_timeout_s``: a register-triggered
    command must be acknowledged this fast (is the robot program running?). ``start_timeout_s``:
    a coil-triggered move must show busy (or be at the target) this fast. ``arrive_tol_mm`` /
    ``arrive_tol_deg``: how close the actual pose must be to the target after a move (0: three
    steps of the map's resolution, at least 0.01 mm / 0.001°). ``stop_confirm_s``: after a
    fault, how long the stop's read-back waits for the robot to report standing still.
    """

    url: str = ""
    profile: str = "robcal-mailbox"
    device_id: int = -1
    timeout_s: float = positive(1.0)
    busy_retry_s: float = positive(5.0)
    reconnect_s: float = positive(10.0)
    poll_s: float = positive(0.01)
    ack_timeout_s: float = positive(2.0)
    start_timeout_s: float = positive(2.0)
    arrive_tol_mm: float = non_negative(0.0)
    arrive_tol_deg: float = non_negative(0.0)
    stop_confirm_s: float = positive(2.0)

    def __post_init__(self) -> None:
        if not self.url:
            raise ValueError("option 'url' is required (modbus://HOST:PORT)")
        check_numbers(self)
        if not -1 <= self.device_id <= 255:
            raise ValueError(f"device_id must be 0..255, not {self.device_id}")


def parse_url(url: str, default_port: int, where: str) -> tuple[str, int]:
    """``modbus://h:p`` / ``tcp://h:p`` / ``h:p`` / ``h`` → (host, port)."""
    text = url
    for scheme in ("modbus://", "modbus+tcp://", "tcp://"):
        if text.startswith(scheme):
            text = text[len(scheme):]
            break
    else:
        if "://" in text:
            raise ConfigError(f"{where}: url {url!r}: expected modbus://HOST:PORT")
    text = text.rstrip("/")
    host, sep, port = text.rpartition(":")
    if (text.startswith("[") and text.endswith("]")) or not sep or "]" in port:
        host, port = text, str(default_port)
    host = host.strip("[]")
    if not host or not port.isdigit() or not 0 < int(port) <= 65535:
        raise ConfigError(f"{where}: url {url!r}: expected modbus://HOST:PORT")
    return host, int(port)
