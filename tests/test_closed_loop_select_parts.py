"""Sample-and-select's safety parts: braking along a path, the headway check, the consistency cost."""

import numpy as np

from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road
from eval.closed_loop.select import (
    brake_along,
    check_times,
    choose,
    consistency_deviation,
    rollout_constant_velocity,
    score_proposals,
)

T = 0.5 * np.arange(1, 13)
TD = check_times(T, 5)
EGO = np.array([5.0, 2.0])
ROAD = RoadGeometry(Road(lanes=[Lane(i, np.array([[-100.0, y], [1000.0, y]]), 4.0) for i, y in enumerate((0.0, 4.0))]))


def _straight(speed):
    return np.stack([speed * T, np.zeros(12), np.zeros(12)], axis=1)


def test_brake_along_a_straight_path_stops_where_the_braking_distance_ends():
    out = brake_along(_straight(20.0)[None], 20.0, T, 4.0)[0]
    # 20 t - 2 t^2 until the stop at 5 s (50 m), then held
    np.testing.assert_allclose(out[[0, 1, 9, 10, 11], 0], [9.5, 18.0, 50.0, 50.0, 50.0])
    np.testing.assert_allclose(out[:, 1:], 0.0)


def test_brake_along_follows_the_path_in_arc_length_and_stops_at_its_end():
    corner = np.array([[[10.0, 0.0, 0.0], [10.0, 10.0, np.pi / 2]]])
    times = np.array([0.5, 1.0])
    np.testing.assert_allclose(brake_along(corner, 20.0, times, 0.0)[0], corner[0])      # 10 m, 20 m along
    # 40 m/s^2 from 20 m/s: stopped at 0.5 s after 10 - 5 = 5 m, held at 1.0 s; yaw interpolated from 0
    braked = brake_along(np.concatenate([corner, corner]), 20.0, times, 40.0)
    np.testing.assert_allclose(braked[1], [[5.0, 0.0, 0.0], [5.0, 0.0, 0.0]])
    # a path shorter than the distance ends at its last waypoint
    np.testing.assert_allclose(brake_along(corner, 40.0, times, 0.0)[0, 1], corner[0, 1])


def test_headway_check_rejects_the_plan_that_closes_on_a_slow_leader():
    # a leader 31.25 m ahead at 10 m/s (bumper gap 26.25 m); a stopped car in the next lane is beside the path
    agents = np.array([[31.25, 0.0, 0.0, 10.0, 0.0, 5.0, 2.0], [40.0, 4.0, 0.0, 0.0, 0.0, 5.0, 2.0]])
    plans = np.stack([_straight(14.0), _straight(12.0)])
    s = score_proposals(plans, np.zeros(3), EGO, rollout_constant_velocity(agents, TD), ROAD, 5, headway_s=1.0)
    assert not s.collides.any()
    # 14 m/s: gap 26.25 - 4 t drops under 14 m (1 s) after 3.0625 s -> checks 3.1 .. 6.0; 12 m/s: 26.25 - 2 t > 12
    np.testing.assert_allclose(s.short_gap_fraction, [30 / 60, 0.0])
    assert choose(s, None, 0.5) == 1
    off = score_proposals(plans, np.zeros(3), EGO, rollout_constant_velocity(agents, TD), ROAD, 5)
    np.testing.assert_allclose(off.short_gap_fraction, 0.0)
    assert choose(off, None, 0.5) == 0                                   # without it the faster plan wins


def test_consistency_deviation_of_an_abandoned_lane_change():
    # the previous plan, from world (0, 0) 0.5 s ago: 20 m/s, 4 m to the left over 2 s
    previous = np.stack([20.0 * T, 4.0 * np.clip(T / 2.0, 0.0, 1.0), np.zeros(12)], axis=1)
    pose = np.array([10.0, 1.0, 0.0])
    shifted = 4.0 * np.clip((T + 0.5) / 2.0, 0.0, 1.0) - 1.0            # ego frame, at t + 0.5 s
    go_on = np.stack([20.0 * T, shifted, np.zeros(12)], axis=1)
    abort = np.stack([20.0 * T, np.full(12, -1.0), np.zeros(12)], axis=1)  # back to the old lane's centre
    dev = consistency_deviation(np.stack([go_on, abort]), previous, pose, T, 0.5)
    # over t = 0.5 .. 5.5 s the previous plan lies 2, 3, then 4 m (x 9) left of the abort plan
    np.testing.assert_allclose(dev, [0.0, 41.0 / 11.0])
    np.testing.assert_allclose(consistency_deviation(np.stack([go_on, abort]), None, pose, T, 0.5), 0.0)
