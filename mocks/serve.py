"""Start every mock a run configuration needs, on loopback, sharing one simulated cell.

``start_all`` reads the config's ``[mock]`` table: the cell keys (docs/cell.md) build the
:class:`~robcal.mocks.cell.Cell`; the device sub-tables ``[mock.geocom]``, ``[mock.t2sa]``
(options of the tracker mock servers) and ``[mock.kuka_rsi]`` (the mock controller's RSI
context, ethernet config and dynamics) configure the devices. The tracker mock is chosen by
``[tracker].driver``, the robot mock by ``[robot].driver``. This module does not import any
driver (mocks never share a codec with drivers).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from robcal.errors import ConfigError
from robcal.mocks.cell import Cell

DEVICE_TABLES = ("geocom", "t2sa", "kuka_rsi")


@dataclass
class MockSet:
    cell: Cell
    addresses: dict[str, Any]
    _closers: list[Any] = field(default_factory=list)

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
    cell_table = {k: v for k, v in mock.items() if k not in DEVICE_TABLES}
    devices = {k: dict(v) for k, v in mock.items() if k in DEVICE_TABLES}
    for k, v in devices.items():
        if not isinstance(v, dict):
            raise ConfigError(f"[mock.{k}] must be a table")
    return cell_table, devices


def build_cell(mock: dict[str, Any], *, file: str | None = None) -> Cell:
    cell_table, _ = split_mock_table(mock)
    return Cell.from_table(cell_table, where="[mock]", file=file)


def _hostport(text: str, what: str) -> tuple[str, int]:
    host, sep, port = str(text).rpartition(":")
    if not sep or not port.isdigit():
        raise ConfigError(f"{what}: expected HOST:PORT, got {text!r}")
    return host.strip("[]") or "127.0.0.1", int(port)


def start_all(mock: dict[str, Any], *, tracker_driver: str, robot_driver: str,
              robot_address: str | None = None, file: str | None = None) -> MockSet:
    """Build the cell and start the tracker and robot mocks; return their addresses.

    ``robot_address``: for RSI, the sensor (driver) address the mock controller sends to.
    """
    _, devices = split_mock_table(mock)
    cell = build_cell(mock, file=file)
    ms = MockSet(cell, {})
    try:
        if tracker_driver == "geocom":
            from robcal.mocks.geocom_server import GeoComServer

            srv = GeoComServer(cell, **devices.get("geocom", {}))
        elif tracker_driver == "t2sa":
            from robcal.mocks.t2sa_server import T2saServer

            srv = T2saServer(cell, **devices.get("t2sa", {}))
        else:
            raise ConfigError(f"[tracker].driver {tracker_driver!r}: no mock for it "
                              "(mocks exist for geocom, t2sa)")
        srv.start()
        ms._closers.append(srv.stop)
        ms.addresses["tracker"] = {"url": srv.url}

        if robot_driver == "kuka-rsi":
            from robcal.mocks.kuka_rsi_controller import KukaRsiController, RsiControllerConfig

            if robot_address is None:
                raise ConfigError("the kuka-rsi mock controller needs the driver's address "
                                  "(--robot-address HOST:PORT)")
            rcfg = RsiControllerConfig.from_table(devices.get("kuka_rsi", {}),
                                                  where="[mock.kuka_rsi]")
            ctl = KukaRsiController(cell, _hostport(robot_address, "--robot-address"), config=rcfg)
            ctl.start()
            ms._closers.append(ctl.close)
            ms.addresses["robot"] = {"listen": robot_address, "controller": "kuka-rsi mock"}
        else:
            raise ConfigError(f"[robot].driver {robot_driver!r}: no mock for it "
                              "(mocks exist for kuka-rsi)")
    except BaseException:
        ms.close()
        raise
    return ms
