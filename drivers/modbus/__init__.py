"""Modbus TCP robots: register maps as data (profiles), the ``modbus`` driver on pymodbus."""

from robcal.drivers.modbus.driver import ModbusOptions, ModbusRobot

__all__ = ["ModbusOptions", "ModbusRobot"]
