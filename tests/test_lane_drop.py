"""The lane-drop scenario: the ego's lane ends at a block; the road, off-road past the end, cv, the expert, the log."""

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from data_tools.highway.env import step_simulation
from data_tools.highway.lane_drop import ENV_ID, LaneEnd
from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig
from drivebet.scenelog import AGENT_TYPES
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ConstantVelocityDriver, ExpertDriver
from eval.closed_loop.harness import run_episode
from eval.closed_loop.metrics import episode_metrics
from eval.scenarios.config import load_scenario

CFG = load_config(default_config_path("closed_loop.yaml"), ClosedLoopConfig)
SEED = 6000
SCENARIO = load_scenario("lane-drop")


def world_of(episode: int):
    world, _, _ = SCENARIO.source(CFG).make(SEED, episode)
    return world


def drive(driver, episode: int):
    return run_episode(driver, SCENARIO.source(CFG), SEED, episode, SCENARIO.closed_loop_config(CFG))


def test_the_right_lane_of_three_ends_150_to_300_m_ahead_of_the_ego_at_a_lane_wide_block():
    world = world_of(0)
    env, ego = world.env, world.ego
    assert env.spec.id == ENV_ID and [ln.name for ln in world.road.lanes] == ["0->1#0", "0->1#1", "0->1#2"]
    assert ego.lane_index == ("0", "1", 2)
    (block,) = world.statics()
    assert isinstance(block, LaneEnd) and block.lane_index == ego.lane_index
    ahead = block.position[0] - ego.position[0]
    assert 150.0 <= ahead <= 300.0 and block.position[0] == pytest.approx(env.drop_x)
    np.testing.assert_allclose(world.road.lanes[2].centerline[-1], [env.drop_x, -8.0])   # world frame
    agents, types = world.agents()
    assert types[-1] == AGENT_TYPES["static"] and agents[-1, 3:].tolist() == [0.0, 0.0, 2.0, 4.0]
    # no traffic starts in the ending lane ahead of the ego (the scenario's clear_before_end)
    assert not [v for v in world.others() if v.lane_index == ego.lane_index]
    world.close()


def test_past_the_end_of_the_lane_is_off_road_and_beside_it_the_lanes_go_on():
    world = world_of(0)
    end = world.env.drop_x
    on = world.geometry.on_road(np.array([[end - 10.0, -8.0], [end + 10.0, -8.0], [end + 10.0, -4.0],
                                          [end + 500.0, 0.0]]))
    assert on.tolist() == [True, False, True, True]
    world.close()


def test_highway_envs_idm_and_the_experts_leader_is_the_block_and_an_idm_car_stops_before_it():
    world = world_of(1)
    road, ego = world.env.road, world.ego
    (block,) = world.statics()
    assert road.neighbour_vehicles(ego, ego.lane_index)[0] is block      # what IDM and MOBIL see ahead
    lane = road.network.get_lane(ego.lane_index)
    car = IDMVehicle(road, lane.position(block.position[0] - 120.0, 0.0), 0.0, 25.0,
                     target_lane_index=ego.lane_index, enable_lane_change=False)
    road.vehicles = [car]                         # alone with the block, no way out: it must stop
    world.env.vehicle = car
    for _ in range(200):
        step_simulation(world.env)
    gap = block.position[0] - car.position[0] - 0.5 * (car.LENGTH + block.LENGTH)
    assert not car.crashed and car.speed < 0.1 and 0.0 < gap < 10.0
    world.close()


@pytest.mark.parametrize("episode", [0, 1, 2])
def test_cv_drives_into_the_block_and_the_hazard_fires_in_its_lane(episode):
    log = drive(ConstantVelocityDriver(ObservationConfig()), episode)
    (event,) = log.events
    assert event["kind"] == "lane_drop" and event["fired"] and event["in_ending_lane"]
    assert 150.0 - 3.5 <= event["ahead_m"] <= 300.0
    # what it hit is the block: speed 0, 2 m long, a lane wide
    assert log.crashed and log.partner[3:].tolist() == [0.0, 0.0, 2.0, 4.0]
    assert episode_metrics(log, CFG.metrics)["at_fault"]


# episode 8: a lane-1 car abreast of the ego keeps MOBIL's gap unsafe until the ego has slowed below min_speed
@pytest.mark.parametrize("episode", [0, 8])
def test_the_expert_merges_out_of_the_ending_lane_and_the_hazard_fires_for_it_too(episode):
    log = drive(ExpertDriver(CFG.expert, ObservationConfig()), episode)
    m = episode_metrics(log, CFG.metrics)
    assert log.events[0]["fired"] and not log.crashed and not m["off_road"] and m["lane_changes"] >= 1
    assert log.state[-1, 1] > -6.0          # in a lane that goes on (world y of lane 1's right edge: -6 m)


def test_an_episode_repeats_from_scenario_seed_and_episode_and_another_episode_differs():
    runs = [episode_metrics(drive(ConstantVelocityDriver(ObservationConfig()), ep), CFG.metrics) for ep in (3, 3, 4)]
    for m in runs:
        for k in ("plan_s", "sim_s", "wall_s"):
            m.pop(k)
    assert runs[0] == runs[1] and runs[0]["events"][0]["ahead_m"] != runs[2]["events"][0]["ahead_m"]
