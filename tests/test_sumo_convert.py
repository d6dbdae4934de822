"""SUMO front-bumper position + compass angle -> drivebet box centre + yaw, by hand."""

import numpy as np
import pytest

from data_tools.sumo.convert import compass_to_yaw, front_to_centre


def _box(angle_deg, front, length):
    yaw = compass_to_yaw(np.array([angle_deg]))
    return front_to_centre(np.array([front], dtype=float), yaw, np.array([length])), yaw


def test_sumo_east_heading_vehicle_centre_lies_half_a_length_west_of_the_bumper():
    centre, yaw = _box(90.0, (10.0, 0.0), 5.0)
    assert yaw[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(centre[0], [7.5, 0.0], atol=1e-12)


def test_sumo_north_heading_vehicle_has_yaw_half_pi_and_centre_south_of_bumper():
    centre, yaw = _box(0.0, (3.0, 10.0), 4.0)
    assert yaw[0] == pytest.approx(np.pi / 2)
    np.testing.assert_allclose(centre[0], [3.0, 8.0], atol=1e-12)


def test_sumo_compass_is_clockwise_so_south_is_minus_half_pi_and_west_is_pi():
    assert compass_to_yaw(np.array([180.0]))[0] == pytest.approx(-np.pi / 2)
    west = compass_to_yaw(np.array([270.0]))[0]
    assert abs(west) == pytest.approx(np.pi)
    # north-east (compass 45) is yaw +45 deg: front (1, 1) of a 2*sqrt(2) m box -> centre at the origin
    centre, yaw = _box(45.0, (1.0, 1.0), 2.0 * np.sqrt(2.0))
    assert yaw[0] == pytest.approx(np.pi / 4)
    np.testing.assert_allclose(centre[0], [0.0, 0.0], atol=1e-12)


def test_sumo_yaw_is_wrapped_into_minus_pi_pi():
    yaw = compass_to_yaw(np.array([-720.0, 359.0, 450.0, 1.0]))
    assert np.all(yaw > -np.pi - 1e-12) and np.all(yaw <= np.pi + 1e-12)
    np.testing.assert_allclose(yaw, np.radians([90.0, 91.0, 0.0, 89.0]), atol=1e-12)
