"""Start every mock a run configuration needs, on loopback, sharing one simulated cell.

The mock registry: :data:`MOCK_TRACKERS` and :data:`MOCK_ROBOTS` map a *driver* name (the one
``[tracker].driver`` / ``[robot].driver`` use, :mod:`robcal.drivers.registry`) to the
``module:function`` of the mock that plays that device. Every factory has one signature::

    def start_mock(cell: Cell, table: dict, request: MockRequest) -> RunningMock

``table`` is the config's ``[mock.<name>]`` sub-table (``<name>`` = the driver name with ``-``
written ``_``, e.g. ``[mock.kuka_rsi]``); ``request`` says where the table came from (for
errors) and what the run needs of the mock (the driver's own option table, e.g. the UDP address
an RSI driver listens on). The factory starts the device and returns a :class:`RunningMock`:
what to print and journal (``address``), the **driver option overrides** that point the
production driver at it (``{"url": "socket://127.0.0.1:PORT"}``, ``{"listen": ...}``,
``{"host": "127.0.0.5"}``) and ``close``.

``robcal mock serve CONFIG --json`` (:func:`start_all`) runs every mock of a config in one process
(the cell is shared in memory; the drivers run elsewhere, so a client library that holds the GIL
in its constructors, like ur_rtde's, never starves a mock) and prints one JSON line: each
device's ``address`` under ``"tracker"`` / ``"robot"`` and the overrides under
``"driver_options"``. The dry-run applies those overrides to the config as they are: it knows
nothing of any particular driver. A mock that needs the address a driver will listen on gets it
from ``request.driver_options``; a port 0 there means "choose a free loopback port" (the mock
reports the one it chose in its overrides).

This module does not import any driver (mocks never share a codec with drivers); the registry of
driver names is read only for the sub-table names.
"""

from __future__ import annotations

import importlib
import logging
import socket
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from robcal import net
from robcal.errors import ConfigError
from robcal.mocks.cell.world import Cell

#: driver name -> "module:factory" of the mock that plays it (the factory signature above)
MOCK_TRACKERS: dict[str, str] = {
    "geocom": "robcal.mocks.devices.geocom_server:start_mock",
    "t2sa": "robcal.mocks.devices.t2sa_server:start_mock",
}
MOCK_ROBOTS: dict[str, str] = {
    "cia402-can": "robcal.mocks.devices.can.cia402_arm:start_mock",
    "kuka-rsi": "robcal.mocks.devices.kuka_rsi_controller:start_mock",
    "modbus": "robcal.mocks.devices.modbus_server:start_mock",
    "piper-can": "robcal.mocks.devices.can.piper_controller:start_mock",
    "ur-rtde": "robcal.mocks.devices.ur_controller:start_mock",
}


@dataclass(frozen=True)
class MockRequest:
    """What a mock factory is told. ``where``: the sub-table's name for messages
    (``"[mock.geocom]"``); ``file``: the config file; ``driver``: the driver name;
    ``driver_options``: the driver's option table as the run configures it (for a mock that
    must know where the driver listens); ``standalone``: started on its own from the command
    line (``robcal mock tracker``), not for a run (e.g. an instrument already warmed up);
    ``loopback``: choose free loopback addresses for whatever the mock must know of the driver
    instead of the configured ones (a dry-run: ``robcal mock serve --loopback``)."""

    driver: str
    where: str
    file: str | None = None
    driver_options: dict[str, Any] = field(default_factory=dict)
    standalone: bool = False
    loopback: bool = False

    def error(self, msg: str) -> ConfigError:
        return ConfigError(f"{self.file}: {self.where}: {msg}" if self.file else f"{self.where}: {msg}")


@dataclass
class RunningMock:
    """A started mock. ``address``: what to print and journal about where it is;
    ``driver_options``: the option overrides that point the production driver at it;
    ``text``: one human line (``robcal mock serve`` without ``--json``); ``close``: stop it;
    ``check``: re-raise a failure of its serving threads (called while serving)."""

    address: dict[str, Any]
    driver_options: dict[str, Any]
    close: Callable[[], None]
    text: str = ""
    check: Callable[[], None] = lambda: None
    device: Any = None


MockFactory = Callable[[Cell, dict[str, Any], MockRequest], RunningMock]


def table_name(driver: str) -> str:
    """The ``[mock.<name>]`` sub-table of a driver's mock (``kuka-rsi`` → ``kuka_rsi``)."""
    return driver.replace("-", "_")


def device_tables() -> frozenset[str]:
    """Every device sub-table name ``[mock]`` may hold, from the registry."""
    return frozenset(table_name(n) for n in (*MOCK_TRACKERS, *MOCK_ROBOTS))


def mock_factory(kind: str, driver: str) -> MockFactory:
    """The factory of the mock for ``driver`` (``kind`` "tracker" or "robot")."""
    table = MOCK_TRACKERS if kind == "tracker" else MOCK_ROBOTS
    if driver not in table:
        raise ConfigError(f"[{kind}].driver {driver!r}: no mock for it "
                          f"(mocks exist for {', '.join(sorted(table))})")
    module_name, _, fn = table[driver].partition(":")
    factory: MockFactory = getattr(importlib.import_module(module_name), fn)
    return factory


def free_udp_address(host: str = "127.0.0.1") -> str:
    """A loopback ``HOST:PORT`` with a UDP port that was free a moment ago (for a mock that sends
    to a driver, which binds it afterwards)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return f"{host}:{s.getsockname()[1]}"


def parse_hostport(text: str, what: str) -> tuple[str, int]:
    """A mock's peer ``HOST:PORT`` (host defaults to 127.0.0.1): :func:`robcal.net.parse_hostport`."""
    return net.parse_hostport(text, what=what, default_host="127.0.0.1")


@dataclass
class MockSet:
    cell: Cell
    addresses: dict[str, Any]
    driver_options: dict[str, dict[str, Any]] = field(default_factory=dict)
    texts: dict[str, str] = field(default_factory=dict)
    checks: list[Callable[[], None]] = field(default_factory=list)
    _closers: list[Any] = field(default_factory=list)

    def check(self) -> None:
        """Re-raise a failure of any mock's serving threads."""
        for c in self.checks:
            c()

    def to_json(self) -> dict[str, Any]:
        """The line ``robcal mock serve --json`` prints."""
        return {**self.addresses, "driver_options": self.driver_options}

    def close(self) -> None:
        while self._closers:
            c = self._closers.pop()
            try:
                c()
            except Exception:
                pass

    def __enter__(self) -> MockSet:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def split_mock_table(mock: dict[str, Any]) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """(the cell's own table, the device sub-tables)."""
    names = device_tables()
    cell_table = {k: v for k, v in mock.items() if k not in names}
    devices = {k: v for k, v in mock.items() if k in names}
    for k, v in devices.items():
        if not isinstance(v, dict):
            raise ConfigError(f"[mock.{k}] must be a table")
    return cell_table, {k: dict(v) for k, v in devices.items()}


def build_cell(mock: dict[str, Any], *, file: str | None = None) -> Cell:
    cell_table, _ = split_mock_table(mock)
    return Cell.from_table(cell_table, where="[mock]", file=file)


def start_all(mock: dict[str, Any], *, tracker_driver: str, robot_driver: str,
              tracker_options: dict[str, Any] | None = None,
              robot_options: dict[str, Any] | None = None, file: str | None = None,
              loopback: bool = False) -> MockSet:
    """Build the cell and start the tracker and robot mocks; return their addresses and the
    driver option overrides. ``tracker_options`` / ``robot_options``: the drivers' option tables
    as the run will use them (a mock that sends to its driver reads the address there);
    ``loopback``: see :class:`MockRequest`."""
    _, devices = split_mock_table(mock)
    cell = build_cell(mock, file=file)
    timed = cell.tracker.time_dependent_terms()
    if timed:
        logging.getLogger(__name__).info(
            "the cell's tracker model varies with the clock (%s): its readings depend on when they "
            "are taken, and two runs of one seed measure different values", "; ".join(timed))
    ms = MockSet(cell, {})
    try:
        for kind, driver, options in (("tracker", tracker_driver, tracker_options),
                                      ("robot", robot_driver, robot_options)):
            factory = mock_factory(kind, driver)
            name = table_name(driver)
            request = MockRequest(driver=driver, where=f"[mock.{name}]", file=file,
                                  driver_options=dict(options or {}), loopback=loopback)
            table = devices.get(name, {})
            try:
                running = factory(cell, table, request)
            except OSError as exc:
                hint = ("" if loopback else "; without --loopback the mocks use the configuration's "
                        "own addresses and interfaces (--loopback: free loopback ones, a virtual bus)")
                raise ConfigError(f"{file or 'config'}: [mock.{name}]: the {driver} {kind} mock "
                                  f"could not start: {exc.strerror or exc}{hint}") from exc
            ms._closers.append(running.close)
            ms.addresses[kind] = running.address
            ms.driver_options[kind] = running.driver_options
            ms.texts[kind] = running.text
            ms.checks.append(running.check)
    except BaseException:
        ms.close()
        raise
    return ms
