"""The expert ego and the 10 Hz env factory."""

import dataclasses

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from data_tools.highway.env import SIM_DT, make_env, step_simulation
from data_tools.highway.expert import (
    LEFT,
    RIGHT,
    ExpertConfig,
    install_expert,
    lane_change_side,
    sample_params,
)
from drivebet.errors import ConfigError

# Wants a change at (almost) every step, never on MOBIL incentive, no cooldown: only safety decides.
ALWAYS_WISHING = ExpertConfig(discretionary_rate=(1e6, 1e6), min_acc_gain=1e9, min_interval_s=0.0,
                              desired_speed=(25.0, 25.0))


def _two_lane_road_with_expert(cfg, lane=0):
    """A 2-lane road (highway-env lane 0 is the left one) with the expert alone in ``lane``, 200 m along it."""
    env = make_env("highway-fast-v0", {"lanes_count": 2, "vehicles_count": 0}, seed=0)
    ego = install_expert(env, np.random.default_rng(0), cfg)
    road = env.unwrapped.road
    ego.position = road.network.get_lane(("0", "1", lane)).position(200.0, 0.0)
    ego.heading, ego.speed = 0.0, 25.0
    ego.on_state_update()
    ego.target_lane_index = ego.lane_index
    return env, ego, road


def test_discretionary_change_waits_until_the_adjacent_lane_is_safe():
    env, ego, road = _two_lane_road_with_expert(ALWAYS_WISHING)
    blocker = IDMVehicle(road, road.network.get_lane(("0", "1", 1)).position(197.0, 0.0), speed=25.0)
    road.vehicles.append(blocker)
    for _ in range(5):
        step_simulation(env)
        blocker.position[0] = ego.position[0] - 3.0  # keep it alongside: the gap never opens
    assert ego.target_lane_index == ("0", "1", 0)
    assert ego.stats["discretionary"] == 0 and ego.stats["wishes"] >= 1

    road.vehicles.remove(blocker)
    step_simulation(env)
    assert ego.target_lane_index == ("0", "1", 1)  # the only adjacent lane is to the right
    ego.cfg = dataclasses.replace(ALWAYS_WISHING, min_interval_s=100.0)  # no wish back once it is there
    lateral = [ego.position[1]]
    for _ in range(60):
        step_simulation(env)
        lateral.append(ego.position[1])
    assert ego.lane_index == ("0", "1", 1) and ego.stats["right"] == 1
    assert lateral[-1] == pytest.approx(4.0, abs=0.2)
    assert np.abs(np.diff(lateral)).max() < 0.6  # a smooth change over seconds, no 4 m jump
    env.close()


def test_expert_decides_once_per_step_under_env_step_as_under_step_simulation():
    # env.step forwards the action to the ego and road.act() calls it again: the expert must
    # not draw twice per step, so both ways of stepping drive the same trajectory.
    cfg = dataclasses.replace(ALWAYS_WISHING, discretionary_rate=(0.5, 0.5), min_interval_s=1.0)
    tracks = []
    for use_env_step in (False, True):
        env = make_env("highway-fast-v0", {"lanes_count": 3, "vehicles_count": 6}, seed=3)
        ego = install_expert(env, np.random.default_rng(5), cfg)
        track = []
        for _ in range(80):
            if use_env_step:
                env.step(env.action_space.sample())
            else:
                step_simulation(env)
            track.append((*ego.position, ego.heading))
        tracks.append(np.array(track))
        assert env.unwrapped.time == pytest.approx(80 * SIM_DT)
        env.close()
    np.testing.assert_array_equal(tracks[0], tracks[1])


def test_install_expert_replaces_the_ego_in_its_road_slot():
    env = make_env("highway-fast-v0", {"vehicles_count": 5}, seed=1)
    base = env.unwrapped
    old = base.vehicle
    slot = next(i for i, v in enumerate(base.road.vehicles) if v is old)
    ego = install_expert(env, np.random.default_rng(0), ExpertConfig())
    assert base.vehicle is ego and base.road.vehicles[slot] is ego
    assert all(v is not old for v in base.road.vehicles) and len(base.road.vehicles) == 6
    np.testing.assert_array_equal(ego.position, old.position)
    assert ego.target_speed == ego.params.desired_speed
    env.close()


def test_sample_params_are_seeded_and_inside_the_ranges():
    cfg = ExpertConfig(desired_speed=(20.0, 24.0), politeness=(0.1, 0.2))
    a = sample_params(np.random.default_rng(7), cfg)
    assert a == sample_params(np.random.default_rng(7), cfg)
    assert a != sample_params(np.random.default_rng(8), cfg)
    assert 20.0 <= a.desired_speed <= 24.0 and 0.1 <= a.politeness <= 0.2


def test_lane_change_side_left_is_towards_lane_zero_and_segments_do_not_count():
    assert lane_change_side(("0", "1", 2), ("0", "1", 1)) == LEFT
    assert lane_change_side(("0", "1", 0), ("0", "1", 1)) == RIGHT
    assert lane_change_side(("a", "b", 1), ("b", "c", 1)) == 0
    assert lane_change_side(("k", "b", 0), ("b", "c", 2)) == 0


def test_expert_config_rejects_an_inverted_range():
    with pytest.raises(ConfigError, match="desired_speed"):
        ExpertConfig(desired_speed=(30.0, 20.0))


def test_make_env_is_10hz_and_rejects_bad_ids_and_keys():
    env = make_env("highway-v0", {"vehicles_count": 3}, seed=0)
    assert env.unwrapped.config["simulation_frequency"] == 10 and env.unwrapped.config["policy_frequency"] == 10
    env.close()
    with pytest.raises(ConfigError, match="'nope-v0'"):
        make_env("nope-v0", {}, seed=0)
    with pytest.raises(ConfigError, match="vehicle_count"):
        make_env("highway-v0", {"vehicle_count": 3}, seed=0)
    with pytest.raises(ConfigError, match="simulation_frequency"):
        make_env("highway-v0", {"simulation_frequency": 15}, seed=0)
