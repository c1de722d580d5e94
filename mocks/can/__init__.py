"""Mock devices on a python-can bus: CiA 402 drives (:mod:`robcal.mocks.can.cia402_arm`)."""
