"""The recorder's cut-in anticipation (``data_tools.highway.cut_ins``): its vectorised prefilter of the cars near a
lane keeps every car the exact test could accept."""

from types import SimpleNamespace

import numpy as np
from highway_env.road.lane import SineLane

import data_tools.highway.cut_ins as cut_ins


def test_the_anticipation_prefilter_keeps_a_car_on_a_sine_lane():
    """merge-v0's ramp is a SineLane, a StraightLane whose lateral coordinate follows the sine: the straight
    projection would put a car 4 m off its centre, where the sine is at its crest, 7.25 m away and drop it."""
    lane = SineLane([0.0, 0.0], [200.0, 0.0], amplitude=3.25, pulsation=2 * np.pi / 200.0, phase=np.pi / 2)
    s = 100.0                                               # sin(pi + pi/2) = -1: the crest of the offset
    car = SimpleNamespace(position=lane.position(s, -4.0))
    straight_lat = float((car.position - lane.start) @ lane.direction_lateral)
    assert abs(straight_lat) > 1.5 * lane.width and abs(lane.local_coordinates(car.position)[1] + 4.0) < 1e-9
    assert cut_ins._near_lane([car], lane, -np.inf, np.inf) == [car]
