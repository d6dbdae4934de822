"""Sample-and-select: rollout, scorer, choice, and the whole loop avoiding a stopped car."""

import dataclasses

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig
from drivebet.planner import Plan
from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import PlannerDriver
from eval.closed_loop.harness import run_episode
from eval.closed_loop.select import ProposalScores, choose, rollout_constant_velocity, score_proposals

T = 0.5 * np.arange(1, 13)


def test_rollout_constant_velocity_hand_checked():
    agents = np.array([[10.0, 2.0, 0.3, 4.0, -1.0, 5.0, 2.0]])
    boxes = rollout_constant_velocity(agents, np.array([0.5, 2.0]))
    np.testing.assert_allclose(boxes[0], [[12.0, 1.5, 0.3, 5.0, 2.0], [18.0, 0.0, 0.3, 5.0, 2.0]])


def _plans(speed=20.0):
    straight = np.stack([speed * T, np.zeros(12), np.zeros(12)], axis=1)
    left = straight.copy()
    left[:, 1] = 4.0 * np.clip(T / 3.0, 0.0, 1.0)
    off = straight.copy()
    off[:, 1] = 10.0 * np.clip(T / 3.0, 0.0, 1.0)
    slow = np.stack([10.0 * T, np.zeros(12), np.zeros(12)], axis=1)
    return np.stack([straight, left, off, slow])


def test_scorer_finds_collision_off_road_and_progress():
    road = Road(lanes=[Lane(0, np.array([[-100.0, 0.0], [1000.0, 0.0]]), 4.0),
                       Lane(1, np.array([[-100.0, 4.0], [1000.0, 4.0]]), 4.0)])
    stopped = rollout_constant_velocity(np.array([[60.0, 0.0, 0.0, 0.0, 0.0, 5.0, 2.0]]), T)
    s = score_proposals(_plans(), np.zeros(3), np.array([5.0, 2.0]), stopped, RoadGeometry(road))
    # straight at 20 m/s: boxes touch once the centre is within 5 m, at x = 55 m, t = 2.75 s -> waypoint 6 (3.0 s)
    np.testing.assert_array_equal(s.collides, [True, False, False, True])
    assert s.safe_fraction[0] == pytest.approx(5 / 12)
    # off-road: the road ends at y = 6 m; y = 5.0 at 1.5 s, 6.67 at 2.0 s -> the 4th waypoint is the first outside
    np.testing.assert_array_equal(s.off_road, [False, False, True, False])
    assert s.safe_fraction[2] == pytest.approx(3 / 12)
    np.testing.assert_allclose(s.progress, [120.0, 120.0, 120.0, 60.0])  # x at 6 s
    assert choose(s, None, 0.5) == 1


def test_choice_breaks_progress_ties_by_probability():
    s = ProposalScores(safe_fraction=np.array([1.0, 1.0, 1.0, 0.5]), collides=np.array([False] * 3 + [True]),
                       off_road=np.zeros(4, bool), progress=np.array([100.0, 99.8, 90.0, 150.0]))
    assert choose(s, np.array([0.1, 0.5, 0.9, 0.9]), 0.5) == 1   # 0 and 1 tie on progress, 1 is likelier
    assert choose(s, None, 0.5) == 0


class TwoModePlanner:
    """Keeps its lane (greedy, 60%) or changes one lane to the left (40%); samples alternate the two.

    Plans are laid out in the lane frame from the observation's lane offset and lane yaw
    (ego_state columns 3 and 4), so "keep" returns to the lane centre.
    """

    name = "vqbet"

    def plan(self, obs, num_samples=1, greedy=False, temperature=1.0, top_k=None, seed=None):
        speed, lateral, lane_yaw = (float(v) for v in obs["ego_state"][0, [0, 3, 4]])
        keep = lateral * (1.0 - np.clip(T / 2.0, 0.0, 1.0))
        left = lateral + (4.0 - lateral) * np.clip(T / 3.0, 0.0, 1.0)
        modes = np.zeros(num_samples, int) if greedy else np.arange(num_samples) % 2
        d = np.stack([keep, left])[modes]                                  # (S, T) lane-frame offsets
        # lane frame -> ego frame: shift by the ego's offset, rotate by minus its yaw to the lane
        px, py = np.broadcast_to(speed * T, d.shape), d - lateral
        c, s = np.cos(-lane_yaw), np.sin(-lane_yaw)
        traj = np.stack([c * px - s * py, s * px + c * py, np.full(d.shape, -lane_yaw)], axis=-1)
        return Plan(trajectories=traj[None].astype(np.float32), codes=modes[None, :, None],
                    probs=np.where(modes == 0, 0.6, 0.4)[None].astype(np.float32))


class StoppedCarAhead(PlannerDriver):
    def install(self, env, tracker, expert_seed):
        ego = super().install(env, tracker, expert_seed)
        s = ego.lane.local_coordinates(ego.position)[0]
        env.unwrapped.road.vehicles.append(Vehicle(env.unwrapped.road, ego.lane.position(s + 60.0, 0.0), 0.0, 0.0))
        return ego


def test_select_steers_around_a_stopped_car_that_the_greedy_plan_hits():
    cfg = dataclasses.replace(load_config(default_config_path("tiny/closed_loop.yaml"), ClosedLoopConfig),
                              duration_s=6.0)
    cfg.env.common = {"vehicles_count": 0, "initial_lane_id": 2}  # rightmost of 3 lanes: room on the left
    greedy = StoppedCarAhead(TwoModePlanner(), ObservationConfig(), cfg.planner, cfg.select, 0)
    log = run_episode(greedy, "highway-fast-v0", 0, 0, cfg)
    assert log.crashed
    select = StoppedCarAhead(TwoModePlanner(), ObservationConfig(), cfg.planner, cfg.select, 4)
    assert select.name == "vqbet+select4"
    log = run_episode(select, "highway-fast-v0", 0, 0, cfg)
    assert not log.crashed and log.end == "duration"
    assert log.state[-1, 1] == pytest.approx(log.state[0, 1] + 4.0, abs=0.3)  # one lane to the left, then straight
