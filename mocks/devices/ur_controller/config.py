"""What the mock UR controller is told: its ``[mock.ur_rtde]`` table
(:class:`UrControllerConfig`) and where it listens (its loopback address and fixed ports)."""

from __future__ import annotations

import errno
import os
import socket
from dataclasses import dataclass
from typing import Any

from robcal.tomlcheck import Option, Reader, build_options, dataclass_options

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT = 30004, 29999, 30003


def parse_version(text: str) -> tuple[int, int, int, int]:
    """"5.11" or "5.11.1.108318" → (major, minor, bugfix, build); CB3 3.x and e-Series 5.x."""
    parts = str(text).strip().split(".")
    try:
        nums = [int(p) for p in parts]
    except ValueError:
        nums = []
    if not 2 <= len(nums) <= 4:
        raise ValueError(f"version must look like 5.11 or 5.11.1.108318, not {text!r}")
    nums += [0] * (4 - len(nums))
    if nums[0] not in (3, 5):
        raise ValueError(f"version {text!r}: the mock serves CB3 (3.x) and e-Series (5.x) controllers")
    return nums[0], nums[1], nums[2], nums[3]


@dataclass(frozen=True)
class UrControllerConfig:
    """The ``[mock.ur_rtde]`` table.

    ``version``: what the controller reports (3.15, 5.11, 5.23, or a full a.b.c.d). ``host``: the
    loopback address to listen on, or ``"auto"`` (the first 127.0.0.N, N ≥ 2, whose three ports
    are free). ``time_scale``: robot seconds per wall second (default: the cell clock's, at most
    8). ``rate_hz``: the controller cycle (default 125 on CB3, 500 on e-Series; a wall-clock
    cycle is never shorter than 2 ms: with a time scale, one packet carries several robot
    cycles). ``start_joints_deg``: put the arm there first. ``strict_contract``: refuse a control
    script that differs from the protocol the mock emulates. ``control_port``: a JSON-lines side
    channel for tests on the mock's address (0 = none): ``{"op": "state"}``, ``{"op": "fault",
    "kind": …}``, ``{"op": "clear", "kind": …}`` (ends the robot faults of that kind: a stall
    window lasts until a test clears it, not for a time the test must wait out).
    ``program_start_s``: robot time a received program takes to start.
    """

    version: str = "5.11.1.108318"
    host: str = "127.0.0.1"
    time_scale: float | None = None
    rate_hz: float | None = None
    serial_number: str = "20185500570"
    robot_model: str = "UR5"
    remote_control: bool = True
    strict_contract: bool = True
    start_joints_deg: tuple[float, ...] | None = None
    control_port: int = 0
    program_start_s: float = 0.05
    rtde_port: int = RTDE_PORT
    dashboard_port: int = DASHBOARD_PORT
    script_port: int = SCRIPT_PORT

    def __post_init__(self) -> None:
        parse_version(self.version)
        if self.time_scale is not None and not (0 < self.time_scale <= 100):
            raise ValueError("time_scale must be in (0, 100]")
        if self.rate_hz is not None and not 1 <= self.rate_hz <= 500:
            raise ValueError("rate_hz must be 1..500")
        if not self.serial_number.isdigit():
            raise ValueError("serial_number must be digits only (as a real controller reports it)")

    @property
    def versions(self) -> tuple[int, int, int, int]:
        return parse_version(self.version)

    @staticmethod
    def from_table(table: dict[str, Any], *, where: str = "[mock.ur_rtde]",
                   file: str | None = None) -> UrControllerConfig:
        """The ``[mock.ur_rtde]`` table through the strict reader (:data:`UR_OPTIONS`)."""
        return build_options(UrControllerConfig, Reader(table, where, file), UR_OPTIONS)


#: what each key of ``[mock.ur_rtde]`` takes (the kinds from the fields; the bounds here)
UR_OPTIONS = dataclass_options(
    UrControllerConfig,
    version=Option("text"),  # 5.11 in TOML is a number: read as its text
    time_scale=Option("number", min=0.0, max=100.0, min_open=True),
    rate_hz=Option("number", min=1.0, max=500.0),
    start_joints_deg=Option("numbers", length=6),
    program_start_s=Option("number", min=0.0),
    rtde_port=Option("integer", min=1, max=65535),
    dashboard_port=Option("integer", min=1, max=65535),
    script_port=Option("integer", min=1, max=65535),
    control_port=Option("integer", min=-1, max=65535),
)


def bind(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        s.bind((host, port))
    except OSError as exc:
        s.close()
        raise OSError(exc.errno, f"mock UR: cannot listen on {host}:{port}: {exc.strerror}") from exc
    s.listen(8)
    return s


def _auto_range() -> tuple[int, int]:
    """The N of 127.0.0.N that ``host = "auto"`` may take: 2..254, or ``ROBCAL_MOCK_UR_HOSTS``
    ("LO-HI", e.g. one half of the range per parallel test worker, so that a driver of one
    worker that reconnects after its mock ended never reaches another worker's new mock)."""
    text = os.environ.get("ROBCAL_MOCK_UR_HOSTS", "")
    try:
        lo, hi = (int(v) for v in text.split("-")) if text else (2, 254)
    except ValueError:
        raise ValueError(f"ROBCAL_MOCK_UR_HOSTS={text!r}: expected LO-HI within 2-254") from None
    if not 2 <= lo <= hi <= 254:
        raise ValueError(f"ROBCAL_MOCK_UR_HOSTS={text!r}: expected LO-HI within 2-254")
    return lo, hi


def bind_auto(ports: list[int]) -> tuple[str, list[socket.socket]]:
    """The first 127.0.0.N (N in :func:`_auto_range`, from a random start, so that a new mock
    rarely takes the address a mock just left) where every port binds."""
    lo, hi = _auto_range()
    n = hi - lo + 1
    start = int.from_bytes(os.urandom(2), "little") % n
    for k in range(n):
        host = f"127.0.0.{lo + (start + k) % n}"
        socks: list[socket.socket] = []
        try:
            for p in ports:
                socks.append(bind(host, p))
            return host, socks
        except OSError as exc:
            for s in socks:
                s.close()
            if exc.errno not in (errno.EADDRINUSE, errno.EACCES):
                raise
    raise OSError(errno.EADDRINUSE, "mock UR: no free 127.0.0.N with ports "
                  f"{', '.join(map(str, ports))}")
