"""robcal.solver: pure numerical functions for the calibration (numpy in, frozen dataclasses out).

No I/O, no logging set-up, no global state, no driver imports. Millimetres and radians.
See docs/solver.md for the mathematics and the conventions.
"""

from robcal.solver.noise import TrackerNoise
from robcal.solver.outliers import OutlierTest
from robcal.solver.poses import Pose
from robcal.solver.rigid import METHODS, RigidFit, apply_rigid, fit_rigid
from robcal.solver.stats import Chi2Test, chi2_test
from robcal.solver.uncertainty import Uncertainty, uncertainty_from_covariance

__all__ = [
    "METHODS",
    "Chi2Test",
    "OutlierTest",
    "Pose",
    "RigidFit",
    "TrackerNoise",
    "Uncertainty",
    "apply_rigid",
    "chi2_test",
    "fit_rigid",
    "uncertainty_from_covariance",
]
