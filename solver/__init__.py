"""robcal.solver: pure numerical functions for the calibration (numpy in, frozen dataclasses out).

No I/O, no logging set-up, no global state, no driver imports. Millimetres and radians.
See docs/solver.md for the mathematics and the conventions.
"""

from robcal.geometry import Pose
from robcal.solver.calibrate import Calibration, Measurements, Sequential, calibrate
from robcal.solver.identify import Identification, identify
from robcal.solver.initial import InitialRotation, initial_rotation, orthonormalize
from robcal.solver.joint import JointFit, adjust_joint
from robcal.solver.montecarlo import MonteCarloResult, monte_carlo_rigid, run_monte_carlo
from robcal.solver.noise import TrackerNoise
from robcal.solver.outliers import OutlierTest
from robcal.solver.rigid import METHODS, RigidFit, apply_rigid, fit_rigid, fit_rigid_batch
from robcal.solver.stats import Chi2Test, chi2_test
from robcal.solver.tcp import TcpEstimate, tcp_distance_principle
from robcal.solver.uncertainty import Uncertainty, uncertainty_from_covariance
from robcal.solver.verify import CrossCheck, Verification, compare_poses, cross_check, verify

__all__ = [
    "METHODS",
    "Calibration",
    "Chi2Test",
    "CrossCheck",
    "Identification",
    "InitialRotation",
    "JointFit",
    "Measurements",
    "MonteCarloResult",
    "OutlierTest",
    "Pose",
    "RigidFit",
    "Sequential",
    "TcpEstimate",
    "TrackerNoise",
    "Uncertainty",
    "Verification",
    "adjust_joint",
    "apply_rigid",
    "calibrate",
    "chi2_test",
    "compare_poses",
    "cross_check",
    "fit_rigid",
    "fit_rigid_batch",
    "identify",
    "initial_rotation",
    "monte_carlo_rigid",
    "orthonormalize",
    "run_monte_carlo",
    "tcp_distance_principle",
    "uncertainty_from_covariance",
    "verify",
]
