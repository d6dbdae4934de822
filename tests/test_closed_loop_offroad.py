"""Off-road in the closed loop: the live road's drivable area is highway-env's, in the world frame."""

import dataclasses

import numpy as np
import pytest

from data_tools.highway.env import make_env
from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ConstantVelocityDriver, Decision
from eval.closed_loop.frames import world_to_ego
from eval.closed_loop.harness import run_episode
from eval.closed_loop.metrics import episode_metrics
from eval.closed_loop.world import HighwayWorld

DRIFT = 1.0  # m/s to the right of the rightmost lane's centre


def tiny_cfg(**over) -> ClosedLoopConfig:
    cfg = dataclasses.replace(load_config(default_config_path("tiny/closed_loop.yaml"), ClosedLoopConfig), **over)
    cfg.env.common = {"vehicles_count": 0, "initial_lane_id": 2}  # rightmost of highway-fast-v0's 3 lanes
    return cfg


def test_live_drivable_area_is_highway_envs_road_mirrored():
    env = make_env("highway-fast-v0", {"vehicles_count": 5}, 0)
    scene = HighwayWorld(env)
    lanes = [env.unwrapped.road.network.get_lane(key) for key in sorted(scene.lane_id_of)]
    s = np.array([50.0, 400.0, 3000.0])
    for lane in lanes:
        # highway-env lateral +d is d m to the right of travel; in the world frame that is y = -(y_env)
        inside = np.array([lane.position(si, d) for si in s for d in (-1.9, 0.0, 1.9)]) * [1.0, -1.0]
        assert scene.geometry.on_road(inside).all()
    outside = np.array([lanes[0].position(si, -2.1) for si in s] + [lanes[-1].position(si, 2.1) for si in s])
    assert not scene.geometry.on_road(outside * [1.0, -1.0]).any()
    # every vehicle highway-env put on a lane is on the road where the harness sees it
    agents, _ = scene.agents()
    assert len(agents) and scene.geometry.on_road(agents[:, :2]).all()
    assert scene.geometry.on_road(scene.ego_state()[None, :2]).all()
    env.close()


class DriftRight(ConstantVelocityDriver):
    """Along its first lane at its speed, moving ``DRIFT`` m/s to the right of that lane's centre."""

    name = "drift-right"

    def install(self, world, tracker, expert_seed):
        super().install(world, tracker, expert_seed)
        self.lane = world.ego.lane

    def decide(self, scene, track, replan, seed):
        state = scene.ego_state()
        s0 = self.lane.local_coordinates(scene.ego.position)[0]
        t_abs = replan * 0.5 + self.times                  # replans every 0.5 s
        xy_env = np.array([self.lane.position(s0 + state[3] * t, DRIFT * ta) for t, ta in zip(self.times, t_abs, strict=True)])
        world = np.column_stack([xy_env[:, 0], -xy_env[:, 1], np.full(len(t_abs), -np.arctan2(DRIFT, state[3]))])
        return Decision(trajectory=world_to_ego(world, state[:3]))


def test_driving_off_the_right_edge_is_timed_from_when_the_centre_crosses_it():
    cfg = tiny_cfg(duration_s=6.0)
    log = run_episode(DriftRight(ObservationConfig()), "highway-fast-v0", 0, 0, cfg)
    assert not log.crashed and log.end == "duration"
    m = episode_metrics(log, cfg.metrics)
    # the centre passes the edge, 2 m right of the lane centre, after 2 s: off the road for the last ~4 s
    assert m["off_road"] and m["off_road_s"] == pytest.approx(4.0, abs=0.3)
    assert log.state[0, 1] == pytest.approx(-8.0)              # world y of highway-env's y = 8 lane
    assert log.state[-1, 1] == pytest.approx(-8.0 - DRIFT * 6.0, abs=0.5)
    assert m["lane_changes"] == 0
