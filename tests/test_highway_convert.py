"""highway-env (x right, y down, heading towards +y) -> drivebet world frame (y mirrored, yaw = -heading)."""

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from data_tools.highway.convert import lane_keys, road_from_env, vehicle_rows
from data_tools.highway.env import make_env


@pytest.fixture(scope="module")
def highway_road():
    env = make_env("highway-v0", {"lanes_count": 3, "vehicles_count": 0}, seed=0)
    yield env.unwrapped.road
    env.close()


def test_vehicle_at_env_10_4_heading_0p1_becomes_world_10_minus4_yaw_minus0p1(highway_road):
    lane_id_of = {k: i for i, k in enumerate(lane_keys(highway_road))}
    v = Vehicle(highway_road, [10.0, 4.0], heading=0.1, speed=20.0)
    rows = vehicle_rows([v], lane_id_of)
    assert rows["x"][0] == pytest.approx(10.0)
    assert rows["y"][0] == pytest.approx(-4.0)
    assert rows["yaw"][0] == pytest.approx(-0.1)
    assert rows["vx"][0] == pytest.approx(20.0 * np.cos(0.1))
    assert rows["vy"][0] == pytest.approx(-20.0 * np.sin(0.1))  # turning towards env +y = towards world -y
    assert rows["speed"][0] == pytest.approx(20.0)
    assert (rows["length"][0], rows["width"][0], rows["agent_type"][0]) == (5.0, 2.0, 0)
    assert rows["lane_id"][0] == 1  # env y = 4 is the centre of lane ("0", "1", 1)


def test_straight_lanes_are_mirrored_below_the_x_axis(highway_road):
    road = road_from_env(highway_road)
    assert [ln.name for ln in road.lanes] == ["0->1#0", "0->1#1", "0->1#2"]
    for i, lane in enumerate(road.lanes):
        assert lane.lane_id == i
        assert lane.width == pytest.approx(4.0)
        np.testing.assert_allclose(lane.centerline, [[0.0, -4.0 * i], [10000.0, -4.0 * i]])


def test_curved_merge_ramp_polyline_lies_on_the_env_lane():
    env = make_env("merge-v0", {}, seed=0)
    net = env.unwrapped.road.network
    road = road_from_env(env.unwrapped.road)
    ramp = next(ln for ln in road.lanes if ln.name == "k->b#0")
    env_lane = net.get_lane(("k", "b", 0))
    assert len(ramp.centerline) > 10  # a sine lane is sampled, not just its end points
    for x, y in ramp.centerline:
        s, lateral = env_lane.local_coordinates(np.array([x, -y]))
        assert abs(lateral) < 1e-6
    # The ramp joins from the right of travel: in the world frame it lies below (south of) the main lanes.
    assert ramp.centerline[:, 1].max() < -4.0
    env.close()
