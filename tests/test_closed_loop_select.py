"""Sample-and-select: rollouts, scorer, choice, and the whole loop avoiding a stopped car and a cut-in."""

import dataclasses

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig
from drivebet.planner import Plan
from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import PlannerDriver
from eval.closed_loop.harness import run_episode
from eval.closed_loop.select import (
    ProposalScores,
    check_times,
    choose,
    rollout_constant_velocity,
    rollout_lane_aware,
    score_proposals,
)

T = 0.5 * np.arange(1, 13)
TD = check_times(T, 5)  # every 0.1 s
EGO = np.array([5.0, 2.0])


def straight_road(centres=(0.0, 4.0)) -> RoadGeometry:
    """Lanes 4 m wide along +x (world frame) with the given centre ys, m."""
    return RoadGeometry(Road(lanes=[Lane(i, np.array([[-100.0, y], [1000.0, y]]), 4.0)
                                    for i, y in enumerate(centres)]))


def test_check_times_split_each_waypoint_interval():
    np.testing.assert_allclose(TD[:6], [0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
    assert len(TD) == 60 and TD[-1] == pytest.approx(6.0)
    np.testing.assert_allclose(check_times(T, 1), T)


def test_rollout_constant_velocity_hand_checked():
    agents = np.array([[10.0, 2.0, 0.3, 4.0, -1.0, 5.0, 2.0]])
    boxes = rollout_constant_velocity(agents, np.array([0.5, 2.0]))
    np.testing.assert_allclose(boxes[0], [[12.0, 1.5, 0.3, 5.0, 2.0], [18.0, 0.0, 0.3, 5.0, 2.0]])


def test_rollout_lane_aware_finishes_the_lane_change_it_has_begun():
    geometry = straight_road((0.0, 4.0, 8.0))
    agents = np.array([
        [50.0, 1.0, np.arctan2(2.0, 20.0), 20.0, 2.0, 5.0, 2.0],    # left of lane 0's centre, moving left
        [0.0, -1.0, np.arctan2(1.0, 20.0), 20.0, 1.0, 5.0, 2.0],    # right of lane 0's centre, returning to it
        [30.0, 4.0, 0.0, 0.0, 0.0, 5.0, 2.0],                       # stopped
    ])
    boxes = rollout_lane_aware(agents, np.array([0.5, 1.0, 2.0, 6.0]), geometry)
    # 2 m/s to the left until lane 1's centre (y = 4) at 1.5 s, then along it; x at the speed along the lane
    np.testing.assert_allclose(boxes[0, :, :2], [[60.0, 2.0], [70.0, 3.0], [90.0, 4.0], [170.0, 4.0]])
    np.testing.assert_allclose(boxes[1, :, 1], [-0.5, 0.0, 0.0, 0.0])   # back on lane 0's centre after 1 s
    np.testing.assert_allclose(boxes[2, :, :2], [[30.0, 4.0]] * 4)
    np.testing.assert_allclose(boxes[..., 2], 0.0)                         # aligned with the lanes
    np.testing.assert_allclose(boxes[..., 3:], np.broadcast_to([5.0, 2.0], (3, 4, 2)))
    assert rollout_lane_aware(np.zeros((0, 7)), T, geometry).shape == (0, 12, 5)


def _plans(speed=20.0):
    straight = np.stack([speed * T, np.zeros(12), np.zeros(12)], axis=1)
    left = straight.copy()
    left[:, 1] = 4.0 * np.clip(T / 3.0, 0.0, 1.0)
    off = straight.copy()
    off[:, 1] = 10.0 * np.clip(T / 3.0, 0.0, 1.0)
    slow = np.stack([10.0 * T, np.zeros(12), np.zeros(12)], axis=1)
    return np.stack([straight, left, off, slow])


def test_scorer_finds_collision_off_road_and_progress():
    geometry = straight_road()                                   # drivable from y = -2 to y = 6
    stopped = np.array([[60.0, 0.0, 0.0, 0.0, 0.0, 5.0, 2.0]])
    s = score_proposals(_plans(), np.zeros(3), EGO, rollout_constant_velocity(stopped, TD), geometry, 5)
    # straight at 20 m/s: the 5 m boxes overlap once the centre passes x = 55 m at 2.75 s -> first check 2.8 s
    np.testing.assert_array_equal(s.collides, [True, False, False, True])
    assert s.safe_fraction[0] == pytest.approx(27 / 60)
    assert s.safe_fraction[3] == pytest.approx(55 / 60)          # 10 m/s: x = 55 m at 5.5 s -> check 5.6 s
    # grown 3 m in length the box reaches the car once the centre passes 53.5 m (2.675 s -> check 2.7 s)
    grown = score_proposals(_plans(), np.zeros(3), EGO, rollout_constant_velocity(stopped, TD), geometry, 5,
                            (3.0, 0.0))
    assert grown.safe_fraction[0] == pytest.approx(26 / 60)
    # "off" ramps to y = 10 m with heading atan(10/3/20): its left front corner, 1.397 m left of the centre,
    # leaves the road (y = 6) once the centre passes 4.603 m, at 1.381 s: off from check 1.4 s to 6.0 s
    np.testing.assert_array_equal(s.off_road, [False, False, True, False])
    np.testing.assert_allclose(s.off_road_fraction, [0.0, 0.0, 47 / 60, 0.0])
    np.testing.assert_allclose(s.progress, [120.0, 120.0, 120.0, 60.0])  # x at 6 s
    assert choose(s, None, 0.5) == 1
    # with one check per waypoint the coarse check sees the overlap only at the 3.0 s waypoint
    coarse = score_proposals(_plans(), np.zeros(3), EGO, rollout_constant_velocity(stopped, T), geometry)
    assert coarse.safe_fraction[0] == pytest.approx(5 / 12)


def test_dense_checks_catch_an_overtaker_passing_between_two_waypoints():
    # a car 15 m behind at 40 m/s passes the 20 m/s ego: the centres are 5 m apart (touching) at the 0.5 s
    # and 1.0 s waypoints, and overlap in between
    car = np.array([[-15.0, 0.0, 0.0, 40.0, 0.0, 5.0, 2.0]])
    plan = _plans()[:1]
    coarse = score_proposals(plan, np.zeros(3), EGO, rollout_constant_velocity(car, T), straight_road())
    assert not coarse.collides[0]
    dense = score_proposals(plan, np.zeros(3), EGO, rollout_constant_velocity(car, TD), straight_road(), 5)
    assert dense.collides[0] and dense.safe_fraction[0] == pytest.approx(5 / 60)   # first overlap at 0.6 s


def test_plans_and_agents_meet_in_the_world_frame():
    # the ego at world (100, -8) heading 0.2 rad; a stopped car 30 m ahead and 4 m to the left in its frame
    pose = np.array([100.0, -8.0, 0.2])
    c, s_ = np.cos(0.2), np.sin(0.2)
    car_xy = pose[:2] + np.array([30.0 * c - 4.0 * s_, 30.0 * s_ + 4.0 * c])
    car = np.array([[car_xy[0], car_xy[1], 0.2, 0.0, 0.0, 5.0, 2.0]])
    road = RoadGeometry(Road(lanes=[Lane(0, np.array([[0.0, -28.0], [1000.0, 175.0]]), 60.0)]))
    left, right = _plans()[0].copy(), _plans()[0].copy()
    left[:, 1] = 4.0 * np.clip(T, 0.0, 1.0)
    right[:, 1] = -left[:, 1]
    s = score_proposals(np.stack([left, right]), pose, EGO, rollout_constant_velocity(car, TD), road, 5)
    # moving 4 m left it reaches the car (25 m of gap at 20 m/s: 1.25 s -> check 1.3 s); to the right it never does
    np.testing.assert_array_equal(s.collides, [True, False])
    assert s.safe_fraction[0] == pytest.approx(12 / 60)


def _scores(safe, off, progress, short=None, deviation=None, crossed=None):
    zeros = np.zeros(len(safe))
    return ProposalScores(safe_fraction=np.array(safe, float), off_road_fraction=np.array(off, float),
                          collides=np.array(safe) < 1.0, off_road=np.array(off) > 0.0,
                          progress=np.array(progress, float),
                          short_gap_fraction=zeros if short is None else np.array(short, float),
                          deviation=zeros if deviation is None else np.array(deviation, float),
                          lanes_crossed=zeros if crossed is None else np.array(crossed, float))


def test_choice_ranks_collision_then_off_road_then_progress_and_probability():
    s = _scores([1.0, 1.0, 1.0, 0.5], [0.0, 0.0, 0.0, 0.0], [100.0, 99.8, 90.0, 150.0])
    assert choose(s, np.array([0.1, 0.5, 0.9, 0.9]), 0.5) == 1   # 0 and 1 tie on progress, 1 is likelier
    assert choose(s, None, 0.5) == 0
    # off the road already (every plan starts off it): the one back on it soonest wins, not the fastest
    s = _scores([1.0, 1.0, 1.0], [1.0, 0.3, 0.6], [140.0, 120.0, 130.0])
    assert choose(s, np.array([0.8, 0.1, 0.1]), 0.5) == 1
    # a collision-free plan that grazes the road edge beats one that stays on the road and collides
    s = _scores([0.4, 1.0], [0.0, 0.1], [120.0, 110.0])
    assert choose(s, None, 0.5) == 1
    # less time under the headway beats progress; it ranks after off-road
    s = _scores([1.0, 1.0, 1.0], [0.0, 0.0, 0.1], [120.0, 100.0, 90.0], short=[0.5, 0.0, 0.0])
    assert choose(s, None, 0.5) == 1
    # consistency: 5 m of progress per m of deviation; 101 - 5 * 3 < 100 - 0
    s = _scores([1.0, 1.0], [0.0, 0.0], [100.0, 101.0], deviation=[0.0, 3.0])
    assert choose(s, None, 0.5, consistency_weight=5.0) == 0
    assert choose(s, None, 0.5, consistency_weight=0.0) == 1
    # a lane change must pay for itself: 112 - 10 * 1 = 102 > 100 pays, 108 - 10 < 100 does not
    s = _scores([1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [100.0, 108.0, 112.0], crossed=[0, 1, 1])
    assert choose(s, None, 0.5, lane_change_cost=10.0) == 2
    s = _scores([1.0, 1.0], [0.0, 0.0], [100.0, 108.0], crossed=[0, 1])
    assert choose(s, None, 0.5, lane_change_cost=10.0) == 0
    assert choose(s, None, 0.5, lane_change_cost=0.0) == 1


def test_scores_count_the_lanes_between_the_ego_and_a_plans_end():
    road = straight_road((0.0, 4.0, 8.0))
    keep = np.stack([20.0 * T, np.zeros(12), np.zeros(12)], axis=1)
    one = np.stack([20.0 * T, 4.0 * np.clip(T / 4.0, 0.0, 1.0), np.zeros(12)], axis=1)
    two = np.stack([20.0 * T, 8.0 * np.clip(T / 5.0, 0.0, 1.0), np.zeros(12)], axis=1)
    s = score_proposals(np.stack([keep, one, two]), np.zeros(3), EGO, np.zeros((0, len(TD), 5)), road, 5)
    np.testing.assert_array_equal(s.lanes_crossed, [0, 1, 2])


def test_selection_refuses_to_merge_into_a_car_cutting_into_the_same_lane():
    # The failure of scoring against constant velocity only: the ego (lane y = 0) may stay or change to
    # lane y = 4 at 22 m/s; a car 20 m ahead in lane y = 8 is changing into lane y = 4 (2 m/s to the right).
    # Constant velocity carries the car on across lane y = 4 and out of the ego's way, so the faster
    # lane change looks safe; finishing its lane change, the car is in lane y = 4 ahead of the ego.
    geometry = straight_road((0.0, 4.0, 8.0))
    keep = np.stack([20.0 * T, np.zeros(12), np.zeros(12)], axis=1)
    left = np.stack([22.0 * T, 4.0 * np.clip(T / 3.0, 0.0, 1.0), np.zeros(12)], axis=1)
    plans = np.stack([keep, left])
    car = np.array([[20.0, 6.5, np.arctan2(-2.0, 18.0), 18.0, -2.0, 5.0, 2.0]])
    cv = score_proposals(plans, np.zeros(3), EGO, rollout_constant_velocity(car, TD), geometry, 5)
    assert not cv.collides.any()
    assert choose(cv, np.array([0.6, 0.4]), 0.5) == 1                     # constant velocity alone: merge
    both = np.concatenate([rollout_constant_velocity(car, TD), rollout_lane_aware(car, TD, geometry)])
    s = score_proposals(plans, np.zeros(3), EGO, both, geometry, 5)
    # in lane y = 4 the ego gains 4 m/s on the car: 20 m - 5 m of lengths gone at 3.75 s -> check 3.8 s
    np.testing.assert_array_equal(s.collides, [False, True])
    assert s.safe_fraction[1] == pytest.approx(37 / 60)
    assert choose(s, np.array([0.6, 0.4]), 0.5) == 0


class TwoModePlanner:
    """Keeps its lane (60%) or changes one lane to the left (40%); samples alternate the two, greedy
    gives ``greedy_mode`` (0 keep, 1 left).

    Plans are laid out in the lane frame from the observation's lane offset and lane yaw
    (ego_state columns 3 and 4), so "keep" returns to the lane centre. The lane change
    drives ``left_speedup`` m/s faster (more progress: the choice prefers it when both are safe).
    """

    name = "vqbet"

    def __init__(self, left_speedup: float = 0.0, greedy_mode: int = 0) -> None:
        self.left_speedup = left_speedup
        self.greedy_mode = greedy_mode

    def plan(self, obs, num_samples=1, greedy=False, temperature=1.0, top_k=None, seed=None):
        speed, lateral, lane_yaw = (float(v) for v in obs["ego_state"][0, [0, 3, 4]])
        keep = lateral * (1.0 - np.clip(T / 2.0, 0.0, 1.0))
        left = lateral + (4.0 - lateral) * np.clip(T / 3.0, 0.0, 1.0)
        modes = np.full(num_samples, self.greedy_mode) if greedy else np.arange(num_samples) % 2
        d = np.stack([keep, left])[modes]                                  # (S, T) lane-frame offsets
        along = np.stack([speed * T, (speed + self.left_speedup) * T])[modes]
        # lane frame -> ego frame: shift by the ego's offset, rotate by minus its yaw to the lane
        px, py = along, d - lateral
        c, s = np.cos(-lane_yaw), np.sin(-lane_yaw)
        traj = np.stack([c * px - s * py, s * px + c * py, np.full(d.shape, -lane_yaw)], axis=-1)
        return Plan(trajectories=traj[None].astype(np.float32), codes=modes[None, :, None],
                    probs=np.where(modes == 0, 0.6, 0.4)[None].astype(np.float32))


def tiny_cfg(duration_s: float) -> ClosedLoopConfig:
    cfg = dataclasses.replace(load_config(default_config_path("tiny/closed_loop.yaml"), ClosedLoopConfig),
                              duration_s=duration_s)
    cfg.env.common = {"vehicles_count": 0, "initial_lane_id": 2}  # rightmost of 3 lanes: room on the left
    return cfg


class StoppedCarAhead(PlannerDriver):
    def install(self, world, tracker, expert_seed):
        super().install(world, tracker, expert_seed)
        env, ego = world.env, world.ego
        s = ego.lane.local_coordinates(ego.position)[0]
        env.unwrapped.road.vehicles.append(Vehicle(env.unwrapped.road, ego.lane.position(s + 60.0, 0.0), 0.0, 0.0))


def test_select_steers_around_a_stopped_car_that_the_greedy_plan_hits():
    cfg = tiny_cfg(6.0)
    greedy = StoppedCarAhead(TwoModePlanner(), ObservationConfig(), cfg.planner, cfg.select, 0)
    log = run_episode(greedy, "highway-fast-v0", 0, 0, cfg)
    assert log.crashed
    select = StoppedCarAhead(TwoModePlanner(), ObservationConfig(), cfg.planner, cfg.select, 4)
    assert select.name == "vqbet+select4"
    log = run_episode(select, "highway-fast-v0", 0, 0, cfg)
    assert not log.crashed and log.end == "duration"
    assert log.state[-1, 1] == pytest.approx(log.state[0, 1] + 4.0, abs=0.3)  # one lane to the left, then straight


class CutInBeside(PlannerDriver):
    """A car 15 m ahead of the ego, two lanes to its left, at its speed, changing into the lane between:
    1 m and 0.08 rad (2 m/s) on its way there (highway-env's y points to the right of travel)."""

    def install(self, world, tracker, expert_seed):
        super().install(world, tracker, expert_seed)
        env, ego = world.env, world.ego
        road = env.unwrapped.road
        far_left = road.network.get_lane((ego.lane_index[0], ego.lane_index[1], ego.lane_index[2] - 2))
        s = far_left.local_coordinates(ego.position)[0] + 15.0
        car = IDMVehicle(road, far_left.position(s, 1.0), far_left.heading_at(s) + 0.08, ego.speed,
                         target_lane_index=(ego.lane_index[0], ego.lane_index[1], ego.lane_index[2] - 1),
                         target_speed=ego.speed, enable_lane_change=False)
        road.vehicles.append(car)


def test_select_keeps_its_lane_when_a_car_cuts_into_the_target_lane():
    # The lane change is 2 m/s faster, so it wins whenever it looks collision-free; executed, it meets
    # the car finishing its own lane change in the middle lane.
    cfg = tiny_cfg(5.0)
    # the braking this test times is the jerk-limited ramp; with emergency_decel's harder braking the headway opens
    # and the ego moves over behind the car at 2.5 s instead of 3.5 s (no collision either way)
    cfg.tracker = dataclasses.replace(cfg.tracker, emergency_decel=0.0)
    merge = CutInBeside(TwoModePlanner(4.0, greedy_mode=1), ObservationConfig(), cfg.planner, cfg.select, 0)
    assert run_episode(merge, "highway-fast-v0", 0, 0, cfg).crashed
    chosen = []
    select = CutInBeside(TwoModePlanner(4.0), ObservationConfig(), cfg.planner, cfg.select, 4)
    log = run_episode(select, "highway-fast-v0", 0, 0, cfg,
                      on_step=lambda env, decision, anchor, plan: chosen.append(decision.chosen))
    assert not log.crashed and log.end == "duration"
    # while the car cuts in (3 s), every replan keeps the lane: an even sample, or (from index 4) one of
    # them braked, which opens the 1 s headway to the car; past it the middle lane behind the car is free
    # (with the tracker's jerk limit the braking ramps in from 0, and the ego moves over behind the car at 3.5 s)
    assert all(c % 2 == 0 for c in chosen[:30]) and 4 in chosen
    assert log.state[30, 1] == pytest.approx(log.state[0, 1], abs=0.3)   # still in its lane
