"""Mock devices on a python-can bus: CiA 402 drives (:mod:`robcal.mocks.devices.can.cia402_arm`)."""
