"""robcal.solver: pure numerical functions for the calibration (numpy in, frozen dataclasses out).

No I/O, no logging set-up, no global state, no driver imports. Millimetres and radians.
"""

from robcal.solver.poses import Pose

__all__ = ["Pose"]
