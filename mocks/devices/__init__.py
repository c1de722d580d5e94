"""The mock devices: servers on real sockets and buses that speak a device's protocol on the
simulated cell's clock, each drawing from one :class:`~robcal.mocks.cell.world.Cell`.

Trackers: :mod:`~robcal.mocks.devices.geocom_server`, :mod:`~robcal.mocks.devices.t2sa_server`.
Robots: :mod:`~robcal.mocks.devices.kuka_rsi_controller`,
:mod:`~robcal.mocks.devices.modbus_server`, :mod:`~robcal.mocks.devices.ur_controller`,
:mod:`~robcal.mocks.devices.can` (CiA 402, PiPER). The line and TCP servers they share are in
:mod:`~robcal.mocks.devices._serving`; every device's ``start_mock`` factory is named in the mock
registry (:mod:`robcal.mocks.serve`). A device never imports a driver's codec. This package
imports nothing on its own.
"""
