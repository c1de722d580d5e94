"""The options of ``driver = "ur-rtde"`` (the ``[robot.options]`` table), checked when read."""

from __future__ import annotations

import ipaddress
import re
from dataclasses import dataclass

from robcal.drivers.options import check_numbers, positive


@dataclass(frozen=True)
class UrRtdeOptions:
    """Options of the ``ur-rtde`` driver (the ``[robot.options]`` table).

    ``host``: the controller's address (required). ``frequency_hz``: RTDE rate (-1: ur_rtde's
    default, 125 Hz on CB3, 500 Hz on e-Series). ``tcp``: "zero" (set the TCP offset to zero for
    the session, restore it at close) or "compose" (leave it, compute the flange).
    ``replace_running_program``: allow ur_rtde to stop a program that is running at connect.
    ``upper_range_registers``: use RTDE registers 24-47 (when a PLC owns 0-23; not on 5.23+,
    where ur_rtde 1.6.5 reads the lower outputs regardless). Motion: ``accel_mm_s2`` (moveL),
    ``joint_accel_rad_s2`` (moveJ), ``stop_decel_mm_s2`` / ``stop_decel_rad_s2`` (stopL/stopJ).
    Arrival: ``arrive_tol_mm`` / ``arrive_tol_deg``. Time: ``port_timeout_s`` (TCP pre-check per
    port), ``connect_timeout_s`` (handshake + upload), ``call_timeout_s`` (any other call),
    ``stall_timeout_s`` (controller timestamp not advancing).
    """

    host: str = ""
    frequency_hz: float = -1.0
    tcp: str = "zero"
    replace_running_program: bool = False
    upper_range_registers: bool = False
    accel_mm_s2: float = positive(1200.0)
    joint_accel_rad_s2: float = positive(1.4)
    stop_decel_mm_s2: float = positive(2000.0)
    stop_decel_rad_s2: float = positive(3.0)
    arrive_tol_mm: float = positive(0.05)
    arrive_tol_deg: float = positive(0.01)
    port_timeout_s: float = positive(2.0)
    connect_timeout_s: float = positive(20.0)
    call_timeout_s: float = positive(8.0)
    stall_timeout_s: float = positive(0.6)

    def __post_init__(self) -> None:
        if not self.host:
            raise ValueError("host (the controller's address) is required")
        if not _host_only(self.host):
            raise ValueError(f"option 'host' must be a host name or an IP address without a port "
                             f"(the driver uses the controller's own RTDE, dashboard and script "
                             f"ports), not {self.host!r}")
        if self.tcp not in ("zero", "compose"):
            raise ValueError(f"tcp must be 'zero' or 'compose', not {self.tcp!r}")
        if self.frequency_hz != -1.0 and not 1.0 <= self.frequency_hz <= 500.0:
            raise ValueError("frequency_hz must be -1 (the controller's rate) or 1..500")
        check_numbers(self)


_HOSTNAME = re.compile(r"^(?=.{1,253}$)(?!-)[A-Za-z0-9-]{1,63}(?<!-)(\.(?!-)[A-Za-z0-9-]{1,63}(?<!-))*\.?$")


def _host_only(host: str) -> bool:
    """``host`` is an IPv4/IPv6 address or an RFC 1123 host name: no port, no brackets, no URL."""
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return bool(_HOSTNAME.match(host))
