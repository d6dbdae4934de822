"""The plan tracker: pure pursuit + speed profile inside the plan-tracking highway-env ego."""

import numpy as np
import pytest

from data_tools.highway.env import SIM_DT, make_env, step_simulation
from eval.closed_loop.config import MetricsConfig, TrackerConfig
from eval.closed_loop.ego import PlanTrackingVehicle, install_tracking_ego
from eval.closed_loop.frames import ego_to_world, world_to_ego
from eval.closed_loop.metrics import comfort
from eval.closed_loop.tracker import control, reference_from_plan, speed_target, steering_for_curvature

SPEED = 25.0
DURATION = 4.0  # s of the lane change
WIDTH = 4.0  # m, highway-env lane width


def lane_change_path(p0: np.ndarray, t: np.ndarray) -> np.ndarray:
    """World (x, y, yaw) of a smooth (cosine) change one lane to the left at SPEED, from pose p0 (yaw 0)."""
    t = np.asarray(t, dtype=np.float64)
    phase = np.clip(t / DURATION, 0.0, 1.0)
    y = 0.5 * WIDTH * (1.0 - np.cos(np.pi * phase))
    dy = np.where(t < DURATION, 0.5 * WIDTH * np.pi / DURATION * np.sin(np.pi * phase), 0.0)
    return np.stack([p0[0] + SPEED * t, p0[1] + y, np.arctan2(dy, SPEED)], axis=-1)


def test_tracker_follows_lane_change_plan_within_0_3_m():
    env = make_env("highway-fast-v0", {"vehicles_count": 0}, seed=0)
    ego = install_tracking_ego(env, TrackerConfig())
    ego.speed = SPEED
    p0 = ego.world_pose
    lane_before = ego.lane_index
    dense = lane_change_path(p0, np.linspace(0.0, 8.0, 4001))
    times = 0.5 * np.arange(1, 13)
    errors = []
    for step in range(60):  # 6 s, replanning at 2 Hz as the harness does
        if step % 5 == 0:
            # the plan the harness would hand over: the path's next 6 s, in the ego frame at the anchor
            pose = ego.world_pose
            plan = world_to_ego(lane_change_path(p0, step * SIM_DT + times), pose)
            ego.follow(reference_from_plan(ego_to_world(plan, pose), pose, ego.speed, 0.5))
        step_simulation(env)
        xy = ego.world_pose[:2]
        errors.append(np.min(np.hypot(*(dense[:, :2] - xy).T)))
    assert max(errors) < 0.3
    # it really changed lane: one lane to the left (world +y; highway-env lane index - 1) at the plan's speed
    assert ego.world_pose[1] == pytest.approx(p0[1] + WIDTH, abs=0.3)
    assert ego.lane_index[2] == lane_before[2] - 1
    assert ego.speed == pytest.approx(SPEED, abs=0.2)
    env.close()


def test_steering_for_curvature_gives_that_yaw_rate_in_highway_env():
    env = make_env("highway-fast-v0", {"vehicles_count": 0}, seed=0)
    ego = install_tracking_ego(env, TrackerConfig())
    kappa = 0.02  # 1/m, a left turn in the world frame
    delta = steering_for_curvature(kappa, ego.LENGTH)
    # by hand: sin(beta) = kappa L / 2 = 0.05, delta = atan(2 tan(beta))
    assert delta == pytest.approx(np.arctan(2 * np.tan(np.arcsin(0.05))), rel=1e-12)
    yaw0 = -ego.heading
    ego.action = {"steering": -delta, "acceleration": 0.0}  # highway-env's frame is mirrored
    ego.step(0.1)
    assert (-ego.heading - yaw0) / 0.1 == pytest.approx(ego.speed * kappa, rel=1e-9)
    env.close()


def test_reference_speed_profile_from_waypoint_spacing():
    # waypoints 10 m apart every 0.5 s -> 20 m/s; the anchor drives at 10 m/s
    wp = np.stack([10.0 * np.arange(1, 13), np.zeros(12), np.zeros(12)], axis=1)
    ref = reference_from_plan(wp, np.zeros(3), 10.0, 0.5)
    # profile: 10 m/s at t = 0, then 20 m/s at every segment's mid time (0.25, 0.75, ...)
    assert speed_target(ref, 0.0) == pytest.approx(10.0)
    assert speed_target(ref, 0.125) == pytest.approx(15.0)
    assert speed_target(ref, 3.0) == pytest.approx(20.0)
    assert speed_target(ref, 99.0) == pytest.approx(20.0)


def test_a_backward_segment_is_a_stop_not_a_forward_speed():
    # a standstill plan whose waypoints jitter 0.3 m back and forth along x: the backward segments ask 0 m/s,
    # the forward ones 0.3 / 0.5 = 0.6 m/s (before: every segment |0.3| / 0.5 m/s forwards)
    x = 0.3 * (np.arange(1, 13) % 2)
    wp = np.stack([x, np.zeros(12), np.zeros(12)], axis=1)
    ref = reference_from_plan(wp, np.zeros(3), 0.0, 0.5)
    np.testing.assert_allclose(ref.profile_v, [0.0] + [0.6, 0.0] * 6)
    # a plan curling back behind a stopped ego (heading 0), its poses turned round: every segment runs against the
    # ego's heading -> 0 m/s throughout (the anchor's own speed first)
    back = np.stack([-0.2 * np.arange(1, 13), 0.05 * np.arange(1, 13), np.full(12, np.pi - 0.2)], axis=1)
    ref = reference_from_plan(back, np.zeros(3), 0.5, 0.5)
    assert ref.profile_v[0] == 0.5 and (ref.profile_v[1:] == 0.0).all()
    # forwards is the ego's heading: a plan driving along yaw pi (a road run right to left) keeps its speed
    west = np.stack([-10.0 * np.arange(1, 13), np.zeros(12), np.full(12, np.pi)], axis=1)
    ref = reference_from_plan(west, np.array([0.0, 0.0, np.pi]), 20.0, 0.5)
    np.testing.assert_allclose(ref.profile_v[1:], 20.0)


def test_tracking_ego_replaces_the_env_ego_in_place():
    env = make_env("highway-fast-v0", {"vehicles_count": 3}, seed=1)
    old = env.unwrapped.vehicle
    index = env.unwrapped.road.vehicles.index(old)
    ego = install_tracking_ego(env, TrackerConfig())
    assert isinstance(ego, PlanTrackingVehicle)
    assert env.unwrapped.vehicle is ego and env.unwrapped.road.vehicles[index] is ego
    np.testing.assert_array_equal(ego.position, old.position)
    assert (ego.heading, ego.speed) == (old.heading, old.speed)
    env.close()


def test_control_moves_the_acceleration_by_at_most_max_jerk_dt():
    # a plan at 30 m/s for an ego at 20 m/s: P control alone asks 2 * 10 = 20 -> max_accel 3 m/s^2
    wp = np.stack([15.0 * np.arange(1, 13), np.zeros(12), np.zeros(12)], axis=1)
    ref = reference_from_plan(wp, np.zeros(3), 30.0, 0.5)
    cfg = TrackerConfig(max_accel=3.0, max_jerk=4.0, emergency_decel=0.0)   # the jerk limit alone
    pose = np.zeros(3)
    _, free = control(ref, pose, 20.0, 0.0, 5.0, cfg)
    assert free == pytest.approx(3.0)
    # from a 0 m/s^2 command: 0.4 m/s^2 per 0.1 s step, so 0.4, 0.8, 1.2 and then the 3.0 cap
    _, a1 = control(ref, pose, 20.0, 0.0, 5.0, cfg, previous_accel=0.0, dt=0.1)
    assert a1 == pytest.approx(0.4)
    _, braking = control(ref, pose, 20.0, 0.0, 5.0, cfg, previous_accel=-2.0, dt=0.1)
    assert braking == pytest.approx(-1.6)
    _, capped = control(ref, pose, 20.0, 0.0, 5.0, cfg, previous_accel=2.9, dt=0.1)
    assert capped == pytest.approx(3.0)
    # emergency_decel: a command braking harder than it drops at once (a stop 10 m ahead from 20 m/s: -6 capped)
    stop = reference_from_plan(np.stack([np.minimum(2.0 * np.arange(1, 13), 10.0), np.zeros(12), np.zeros(12)], 1),
                               np.zeros(3), 20.0, 0.5)
    _, ramped = control(stop, pose, 20.0, 0.0, 5.0, cfg, previous_accel=0.0, dt=0.1)
    _, at_once = control(stop, pose, 20.0, 0.0, 5.0, TrackerConfig(max_accel=3.0, max_jerk=4.0, emergency_decel=4.05),
                         previous_accel=0.0, dt=0.1)
    assert ramped == pytest.approx(-0.4) and at_once == pytest.approx(-6.0)
    _, rising = control(ref, pose, 20.0, 0.0, 5.0, TrackerConfig(max_accel=3.0, max_jerk=4.0, emergency_decel=4.05),
                        previous_accel=-6.0, dt=0.1)
    assert rising == pytest.approx(-5.6)                       # its way back up stays limited
    # max_jerk 0 turns the limit off
    _, off = control(ref, pose, 20.0, 0.0, 5.0, TrackerConfig(max_accel=3.0, max_jerk=0.0), previous_accel=0.0, dt=0.1)
    assert off == pytest.approx(3.0)


def drive_alternating_plans(cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray]:
    """8 s of a tracking ego at 2 Hz replans alternating a plan at 30 m/s with a stop in 10 m:
    every replan asks for a step in acceleration. -> ((F,) commands m/s^2, (F, 4) world x, y, yaw, speed)."""
    env = make_env("highway-fast-v0", {"vehicles_count": 0}, seed=0)
    ego = install_tracking_ego(env, cfg)
    ego.speed = 20.0
    commands, states = [], []
    for step in range(80):
        if step % 5 == 0:
            pose = ego.world_pose
            d = 15.0 * np.arange(1, 13) if step % 10 == 0 else np.minimum(2.0 * np.arange(1, 13), 10.0)
            plan = np.stack([d, np.zeros(12), np.zeros(12)], axis=1)
            ego.follow(reference_from_plan(ego_to_world(plan, pose), pose, ego.speed, 0.5))
        step_simulation(env)
        commands.append(ego.accel_command)
        states.append(np.append(ego.world_pose, ego.speed))
    env.close()
    return np.array(commands), np.array(states)


def test_tracking_ego_never_steps_its_acceleration_by_more_than_max_jerk_dt():
    commands, _ = drive_alternating_plans(TrackerConfig(max_jerk=4.0, emergency_decel=0.0))
    steps = np.abs(np.diff(commands))
    assert steps.max() <= 4.0 * SIM_DT + 1e-9
    assert steps.max() == pytest.approx(4.0 * SIM_DT)   # the limit was reached, so it was what held


def test_a_spawned_tracking_ego_ramps_from_zero_and_brakes_at_once_for_an_emergency():
    # the defaults: the ego is spawned at constant speed, so its first command is 0 + max_jerk * dt (the plan at 30
    # m/s asks for max_accel); the stop in 10 m at the second replan asks -6, beyond emergency_decel 4.05: at once
    commands, _ = drive_alternating_plans(TrackerConfig())
    assert commands[0] == pytest.approx(4.0 * SIM_DT)
    assert commands[5] == pytest.approx(-6.0)
    assert np.all(np.diff(commands[:5]) <= 4.0 * SIM_DT + 1e-9)


def test_jerk_limited_tracker_keeps_the_nuplan_jerk_and_accel_bounds():
    bounds = MetricsConfig()
    _, states = drive_alternating_plans(TrackerConfig(emergency_decel=0.0))   # the jerk limit alone
    verdict = comfort(states, SIM_DT, bounds)["within"]
    assert verdict["lon_jerk"] and verdict["lon_accel"]
    # the same replans without the jerk limit (and with the old 3 m/s^2 cap) break the jerk bound
    _, states = drive_alternating_plans(TrackerConfig(max_accel=3.0, max_jerk=0.0))
    assert not comfort(states, SIM_DT, bounds)["within"]["lon_jerk"]


def test_max_lat_accel_bounds_the_lateral_acceleration_of_a_sharp_lane_change():
    # a plan 2.2 m to the left after 12 m (the expert's own lane change at a start): pure pursuit alone steers
    # v^2 * 2 y / d^2 ~ 625 * 2 * 2 / 123 ~ 20 m/s^2 of lateral acceleration at 25 m/s; with the bound, 4
    env = make_env("highway-fast-v0", {"vehicles_count": 0}, seed=0)
    ego = install_tracking_ego(env, TrackerConfig())
    ego.speed = SPEED
    pose = ego.world_pose
    plan = np.array([[12.1, 2.2, 0.17], [24.0, 3.45, 0.07], [36.2, 3.85, 0.02], [48.4, 3.96, 0.0]])
    ref = reference_from_plan(ego_to_world(plan, pose), pose, SPEED, 0.5)
    free, _ = control(ref, pose, SPEED, 0.0, ego.LENGTH, TrackerConfig())
    bounded, _ = control(ref, pose, SPEED, 0.0, ego.LENGTH, TrackerConfig(max_lat_accel=4.0))
    yaw0 = -ego.heading
    ego.action = {"steering": -bounded, "acceleration": 0.0}
    ego.step(0.1)
    lateral = ego.speed * (-ego.heading - yaw0) / 0.1            # v * yaw rate, the comfort metric's
    assert 3.8 < lateral <= 4.0 + 1e-6
    assert free > 4 * bounded > 0                                   # unbounded: over 16 m/s^2, same side
    with pytest.raises(Exception, match="tracker.max_lat_accel"):
        TrackerConfig(max_lat_accel=-1.0)
    env.close()
