"""robcal: calibrate an industrial robot against a laser tracker.

Sub-packages (each a top-level folder of the repository, except the first two):

- ``robcal.geometry``: poses, SO(3), vendor angle conventions, polar coordinates (src/robcal).
- ``robcal.solver``: pure numerical functions (numpy in, frozen dataclasses out).
- ``robcal.drivers``: tracker and robot-controller drivers behind one interface each.
- ``robcal.mocks``: the simulated cell and protocol-level mock devices.
- ``robcal.procedure``: the scripted calibration procedure, its journal and report.

Conventions everywhere: millimetres and radians inside; vendor units only at driver
boundaries; a transform named ``a_from_b`` maps coordinates given in frame b into frame a.
"""

import os as _os

# scripts/dev-env links every entry of src/robcal into .dev/robcal one by one; a module added
# to src/robcal later is found through its real folder without re-running dev-env. In an
# installed wheel both paths are the same and this does nothing.
_real = _os.path.dirname(_os.path.realpath(__file__))
if _real not in __path__:
    __path__.append(_real)

__version__ = "0.1.0"
