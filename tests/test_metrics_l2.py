"""L2 in the two public conventions, computed by hand."""

import numpy as np
import pytest

from drivebet.errors import ConfigError
from eval.metrics import average_up_to, displacement, horizon_indices, l2_at_t


def _errors_to_plans(err_x: np.ndarray, err_y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    target = np.zeros(err_x.shape + (3,))
    target[..., 0] = np.arange(1, err_x.shape[1] + 1) * 10.0
    pred = target.copy()
    pred[..., 0] += err_x
    pred[..., 1] += err_y
    return pred, target


def test_l2_at_t_and_averaged_up_to_t_by_hand():
    # per-waypoint errors: sample 0 -> 1, 2, 5 (3-4-5), 0; sample 1 -> 3, 2, 1, 4
    pred, target = _errors_to_plans(np.array([[1.0, 0.0, 3.0, 0.0], [3.0, 2.0, 0.0, 4.0]]),
                                    np.array([[0.0, 2.0, 4.0, 0.0], [0.0, 0.0, 1.0, 0.0]]))
    dist = displacement(pred, target)
    np.testing.assert_allclose(dist, [[1, 2, 5, 0], [3, 2, 1, 4]])
    at_t = l2_at_t(dist, np.ones((2, 4), bool))
    np.testing.assert_allclose(at_t, [2.0, 2.0, 3.0, 2.0])
    np.testing.assert_allclose(average_up_to(at_t), [2.0, 2.0, 7.0 / 3.0, 9.0 / 4.0])
    # at 1 s (waypoint 2) and 2 s (waypoint 4) with 0.5 s waypoints
    idx = horizon_indices([1.0, 2.0], 0.5, 4)
    assert idx == [1, 3]
    assert at_t[idx].tolist() == [2.0, 2.0]
    assert average_up_to(at_t)[idx].tolist() == [2.0, 2.25]


def test_l2_ignores_invalid_waypoints():
    pred, target = _errors_to_plans(np.array([[1.0, 1.0], [500.0, 3.0]]), np.zeros((2, 2)))
    mask = np.array([[True, True], [False, True]])
    at_t = l2_at_t(displacement(pred, target), mask)
    np.testing.assert_allclose(at_t, [1.0, 2.0])
    np.testing.assert_allclose(average_up_to(at_t), [1.0, 1.5])


def test_waypoint_with_no_valid_sample_is_nan_and_left_out_of_the_average():
    at_t = l2_at_t(np.array([[1.0, 7.0, 3.0]]), np.array([[True, False, True]]))
    assert np.isnan(at_t[1])
    np.testing.assert_allclose(average_up_to(at_t)[[0, 2]], [1.0, 2.0])


def test_horizon_off_the_waypoint_grid_is_rejected():
    with pytest.raises(ConfigError, match="1.25 s"):
        horizon_indices([1.25], 0.5, 12)
    with pytest.raises(ConfigError, match="7"):
        horizon_indices([7.0], 0.5, 12)
