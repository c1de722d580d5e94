"""robcal: calibrate an industrial robot against a laser tracker.

Sub-packages (each a top-level folder of the repository):

- ``robcal.solver``: pure numerical functions (numpy in, frozen dataclasses out).
- ``robcal.drivers``: tracker and robot-controller drivers behind one interface each.
- ``robcal.mocks``: the simulated cell and protocol-level mock devices.
- ``robcal.procedure``: the scripted calibration procedure, its journal and report.

Conventions everywhere: millimetres and radians inside; vendor units only at driver
boundaries; a transform named ``a_from_b`` maps coordinates given in frame b into frame a.
"""

__version__ = "0.1.0"
