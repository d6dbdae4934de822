"""data_tools.highway.fast_road: highway-env's neighbour search and collision loop, memoised and prefiltered, give
highway-env's own answers (every vehicle, every lane, ties, objects, landmarks, connected lanes, positions edited in
place) and the recorder's tables keep their bytes."""

from types import SimpleNamespace

import numpy as np
import pytest
from highway_env.road.lane import SineLane
from highway_env.vehicle.objects import Landmark, Obstacle

import data_tools.highway.cut_ins as cut_ins
from data_tools.highway import fast_road
from data_tools.highway.env import make_env
from data_tools.highway.lane_drop import ENV_ID as LANE_DROP
from data_tools.highway.record import HighwayRecordConfig, record_episode
from drivebet.config import default_config_path, load_config

ORIGINAL_SEARCH = fast_road.ORIGINAL["neighbour_vehicles"]
ORIGINAL_DISTANCE = fast_road.ORIGINAL["lane_distance_to"]


@pytest.fixture
def highway_envs_own():
    """highway-env's two methods on Road for the test, drivebet's back afterwards (installed by data_tools.env)."""
    fast_road.uninstall()
    yield
    fast_road.install()


def _lane_indices(road):
    return [(a, b, i) for a, tos in road.network.graph.items() for b, lanes in tos.items() for i in range(len(lanes))]


def _assert_same_answers(road):
    """For every vehicle and every lane of the road: drivebet's search answers highway-env's, and the distances
    along the lane to every other vehicle and object are highway-env's to the bit."""
    lanes = _lane_indices(road)
    for v in road.vehicles:
        for lane_index in [None, *lanes]:
            assert fast_road.neighbour_vehicles(road, v, lane_index) == ORIGINAL_SEARCH(road, v, lane_index), \
                (v, lane_index)
        for lane in [None, *(road.network.get_lane(i) for i in lanes)]:
            mine = [fast_road.lane_distance_to(v, u, lane) for u in road.vehicles + road.objects]
            assert mine == [ORIGINAL_DISTANCE(v, u, lane) for u in road.vehicles + road.objects]


@pytest.mark.parametrize("env_id", ["highway-fast-v0", "merge-v0", LANE_DROP])
def test_the_search_gives_highway_envs_answer_for_every_vehicle_and_lane_as_traffic_moves(env_id):
    env = make_env(env_id, {}, seed=3)
    road = env.unwrapped.road
    assert road.objects or env_id == "highway-fast-v0"  # merge-v0's obstacle and the lane drop's block are searched
    for step in range(30):
        if step % 10 == 0:
            _assert_same_answers(road)
        road.act()
        road.step(0.1)
    road.neighbour_vehicles_connected_lanes = True     # merge-v0's and the lane drop's segments: next / previous
    _assert_same_answers(road)
    env.close()


def test_ties_landmarks_and_positions_edited_in_place_give_highway_envs_answer():
    env = make_env("highway-fast-v0", {}, seed=4)
    road = env.unwrapped.road
    ego, a, b = road.vehicles[:3]
    road.vehicles = [ego, a, b]                         # nobody else between them
    lane = road.network.get_lane(ego.lane_index)
    a.position = lane.position(lane.local_coordinates(ego.position)[0] + 30.0, 0.0)
    b.position = a.position.copy()                      # two leaders at the same distance: highway-env keeps the last
    road.objects.append(Landmark(road, lane.position(lane.local_coordinates(ego.position)[0] + 10.0, 0.0)))
    road.objects.append(Obstacle(road, lane.position(lane.local_coordinates(ego.position)[0] - 10.0, 0.0)))
    _assert_same_answers(road)
    assert fast_road.neighbour_vehicles(road, ego)[0] is b    # the landmark nearer is not a leader
    b.position[0] += 5.0                                # moved in place, not reassigned: the memo must see it
    _assert_same_answers(road)
    assert fast_road.neighbour_vehicles(road, ego)[0] is a
    a.position[1] += 4.0                                # into the next lane, in place
    _assert_same_answers(road)
    assert fast_road.neighbour_vehicles(road, ego)[0] is b
    env.close()


def test_lane_coordinates_are_the_lanes_own_on_a_sine_lane():
    """merge-v0's ramp is a SineLane: its coordinates are the lane's own local_coordinates, not a straight line's."""
    lane = SineLane([0.0, 0.0], [200.0, 0.0], amplitude=3.25, pulsation=2 * np.pi / 200.0, phase=np.pi / 2)
    car = SimpleNamespace(position=lane.position(100.0, -4.0))
    road = SimpleNamespace()
    ((xy, s, lat, on),) = fast_road.lane_coordinates(road, lane, [car])
    assert (s, lat) == lane.local_coordinates(car.position) and lat == pytest.approx(-4.0)
    assert on == lane.on_lane(car.position, s, lat, margin=1) and xy == car.position.tolist()


def test_a_memo_of_another_lane_under_the_same_id_is_not_used():
    """A deep-copied road carries its original's memo, keyed by the original lanes' ids; an id freed and reused by
    another lane must not hand that lane the other's coordinates."""
    env = make_env("highway-fast-v0", {}, seed=6)
    road = env.unwrapped.road
    lane, other = road.network.get_lane(("0", "1", 0)), road.network.get_lane(("0", "1", 1))
    car = road.vehicles[1]
    road._lane_memo = {id(lane): ({id(car): (car.position.tolist(), 999.0, 9.0, True)}, other)}
    ((_, s, lat, on),) = fast_road.lane_coordinates(road, lane, [car])
    assert (s, lat) == lane.local_coordinates(car.position) and on == lane.on_lane(car.position, s, lat, margin=1)
    env.close()


def _state(road):
    return [(v.position.tolist(), float(v.speed), float(v.heading), v.crashed, np.asarray(v.impact).tolist())
            for v in road.vehicles]


def test_the_collision_loop_crashes_the_same_vehicles_at_the_same_steps(highway_envs_own):
    """Dense traffic of one seed stepped with highway-env's Road.step and with drivebet's: the same state every
    step, crashes included (a test that found none would prove nothing: at least one must happen)."""
    config = {"vehicles_density": 3.0, "vehicles_count": 40}
    env_a, env_b = make_env("highway-fast-v0", config, seed=1), make_env("highway-fast-v0", config, seed=1)
    road_a, road_b = env_a.unwrapped.road, env_b.unwrapped.road
    road_a.vehicles[0].speed = road_b.vehicles[0].speed = 40.0   # the ego (no policy) runs into the traffic ahead
    for _ in range(60):
        road_a.act()
        fast_road.ORIGINAL["step"](road_a, 0.1)
        road_b.act()
        fast_road.step(road_b, 0.1)
        assert _state(road_a) == _state(road_b)
    assert any(v.crashed for v in road_a.vehicles)
    env_a.close()
    env_b.close()


def _reference_anticipation(road, horizon_s, vehicle, lane_index=None):
    """The anticipation restated from its definition on the lane's own local_coordinates: the nearest of
    highway-env's neighbour and every car whose lateral offset moved on ``horizon_s`` s lies in the lane, on each
    side (the first in road order on a tie, highway-env's own neighbour on a tie with it)."""
    front, rear = ORIGINAL_SEARCH(road, vehicle, lane_index)
    lane = road.network.get_lane(lane_index or vehicle.lane_index)
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = np.inf if front is None else lane.local_coordinates(front.position)[0]
    s_rear = -np.inf if rear is None else lane.local_coordinates(rear.position)[0]
    moving_in = []
    for v in road.vehicles:
        s_v, lat_v = lane.local_coordinates(v.position)
        half, across = 0.5 * lane.width_at(s_v), v.speed * np.sin(v.heading - lane.heading_at(s_v))
        if all(v is not u for u in (vehicle, front, rear)) and abs(lat_v) <= 3.0 * half \
                and abs(lat_v + horizon_s * across) <= half:
            moving_in.append((s_v, v))
    ahead = [(s_v, v) for s_v, v in moving_in if s <= s_v < s_front]
    behind = [(s_v, v) for s_v, v in moving_in if s_rear < s_v < s]
    return (min(ahead, key=lambda c: c[0])[1] if ahead else front,
            max(behind, key=lambda c: c[0])[1] if behind else rear)


def test_the_cut_in_anticipation_on_memoised_coordinates_answers_as_before():
    env = make_env("merge-v0", {}, seed=5)
    road = env.unwrapped.road
    for step in range(40):
        road.act()
        road.step(0.1)
        if step % 8 == 0:
            for v in road.vehicles:
                for lane_index in [None, *_lane_indices(road)]:
                    got = cut_ins._neighbours_anticipating(road, 1.5, v, lane_index)
                    assert got == _reference_anticipation(road, 1.5, v, lane_index)
    env.close()


def test_a_recorded_episode_has_the_same_table_with_highway_envs_methods_and_with_drivebets():
    """One episode of the demo's scripted cut-ins (anticipation, forced cut-ins, slowdowns, noise bursts)."""
    cfg = load_config(default_config_path("highway-fast.yaml"), HighwayRecordConfig,
                      ["duration_s=12.0", "cut_in.fraction=0.3", "cut_in.forced_per_min=30",
                       "cut_in.brake_per_min=20", "anticipate_s=1.5", "traffic_speed=[25.0, 30.0]"])
    meta_fast, table_fast = record_episode(cfg, 5000, 0)
    fast_road.uninstall()
    try:
        meta_own, table_own = record_episode(cfg, 5000, 0)
    finally:
        fast_road.install()
    assert table_fast.equals(table_own) and len(table_fast) > 1000
    assert meta_fast.extra == meta_own.extra and meta_fast.n_frames == meta_own.n_frames
