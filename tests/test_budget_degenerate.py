"""kinematic_budget on joints that do not determine the fit it propagates through.

The budget recomputes the fit's Jacobian from the nominal forward kinematics of the points'
joints. Joints that are all one configuration (a controller that reports no joints and sends
zeros, a plan of one pose), two configurations, or configurations that differ only in A1 leave
some of (base rotation, base translation, TCP) undetermined: JᵀWJ is singular. That used to end
in a bare numpy LinAlgError, or worse, in covariances of 1e-34 mm²; it is a
DegenerateGeometryError that says which parameters the joints leave open."""

from __future__ import annotations

import numpy as np
import pytest

from robcal.errors import DegenerateGeometryError
from robcal.kinematics import nominal
from robcal.procedure.outputs.budget import KinematicPrior, kinematic_budget

HOME = np.radians([0.0, -90.0, 90.0, 0.0, 45.0, 0.0])
TCP = np.array([0.0, 0.0, 150.0])
PRIOR = KinematicPrior(joint_offset_sigma_deg=0.01, link_error_sigma_mm=0.1)


def tracker_from_base() -> np.ndarray:
    t = np.eye(4)
    t[:3, 3] = [3000.0, 0.0, 0.0]
    return t


def budget(q: np.ndarray):
    nom = nominal("kr16_2")
    offset = np.array([3000.0, 0.0, 0.0])  # tracker_from_base: a pure shift
    pts = np.array([nom.fk(qi).apply(TCP) + offset for qi in q]).reshape(-1, 3)
    return kinematic_budget(nominal("kr16_2"), q, tracker_from_base(), TCP, pts, None, PRIOR)


def test_one_configuration_for_every_point_is_refused_naming_what_is_open() -> None:
    q = np.tile(HOME, (6, 1))  # e.g. a controller that reports the same joints for every pose
    with pytest.raises(DegenerateGeometryError) as e:
        budget(q)
    text = str(e.value)
    assert "6 points" in text and "1 distinct joint configuration" in text
    assert "rank 3 of 9" in text
    # one configuration: only the reflector point is known; rotation and TCP stay open
    assert "base rotation" in text and "TCP" in text


def test_zero_joints_as_a_cartesian_controller_sends_them_are_refused() -> None:
    with pytest.raises(DegenerateGeometryError, match="rank 3 of 9"):
        budget(np.zeros((8, 6)))


def test_two_configurations_are_refused() -> None:
    q = HOME + np.radians([[0.0] * 6, [10.0, 10.0, 0.0, 0.0, 0.0, 0.0]] * 3)
    with pytest.raises(DegenerateGeometryError, match=r"rank 6 of 9.*2 distinct|2 distinct.*rank 6 of 9"):
        budget(q)


def test_turning_only_a1_leaves_part_of_the_base_and_tcp_open() -> None:
    q = np.array([HOME + np.radians([a, 0.0, 0.0, 0.0, 0.0, 0.0]) for a in range(0, 60, 10)])
    with pytest.raises(DegenerateGeometryError, match="rank 7 of 9"):
        budget(q)


def test_no_points_is_refused() -> None:
    with pytest.raises(DegenerateGeometryError, match="no points"):
        budget(np.zeros((0, 6)))


def test_three_orientations_are_enough() -> None:
    q = HOME + np.radians([[0.0] * 6, [10.0, 10.0, 0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 20.0, 20.0, 20.0]])
    b = budget(q)
    assert b.covariance.shape == (9, 9)
    assert np.all(np.isfinite(b.covariance)) and np.all(np.linalg.eigvalsh(b.covariance) > -1e-12)
