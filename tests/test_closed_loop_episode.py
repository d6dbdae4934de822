"""The closed-loop episode loop: collisions, the braking fallback, seeding, and the recorder's episodes."""

import dataclasses

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle

from data_tools.highway.record import HighwayRecordConfig, record_episode
from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ConstantVelocityDriver, Decision, ExpertDriver
from eval.closed_loop.evaluate import DriverSpec, evaluate
from eval.closed_loop.harness import log_stride, run_episode, start_track
from eval.closed_loop.metrics import aggregate, episode_metrics
from eval.closed_loop.world import HighwaySource

TINY = default_config_path("tiny/closed_loop.yaml")


def tiny_cfg(**over) -> ClosedLoopConfig:
    return dataclasses.replace(load_config(TINY, ClosedLoopConfig), **over)


class StoppedCarAhead(ConstantVelocityDriver):
    """Constant velocity in lane, with a car standing still 30 m ahead in the ego's lane: a scripted crash."""

    name = "cv-into-stopped-car"

    def install(self, world, tracker, expert_seed):
        super().install(world, tracker, expert_seed)
        env, ego = world.env, world.ego
        lane = ego.lane
        s = lane.local_coordinates(ego.position)[0]
        env.unwrapped.road.vehicles.append(Vehicle(env.unwrapped.road, lane.position(s + 30.0, 0.0),
                                                   lane.heading_at(s + 30.0), 0.0))


class NaNPlanner(ConstantVelocityDriver):
    """Every plan is NaN: the harness must brake in lane instead."""

    name = "nan"

    def decide(self, scene, track, replan, seed):
        return Decision(trajectory=np.full((12, 3), np.nan))


def test_scripted_crash_is_counted_as_a_collision():
    cfg = tiny_cfg()
    log = run_episode(StoppedCarAhead(ObservationConfig()), "highway-fast-v0", 0, 0, cfg)
    assert log.crashed and log.end == "crash"
    # 30 m centre to centre, 5 m of car lengths: contact after (30 - 5) / 25 = 1.0 s
    assert log.crash_time == pytest.approx(1.0, abs=0.15)
    m = episode_metrics(log, cfg.metrics)
    assert m["collided"] and m["collision_time_s"] == log.crash_time
    assert m["min_ttc_s"] == 0.0 and not m["ttc_ok"]
    agg = aggregate([m], {0: 200.0}, cfg.metrics)
    assert agg["collisions"] == 1 and agg["collision_rate"] == 1.0
    assert m["score"]["score"] == 0.0


def test_nan_plan_falls_back_to_braking_in_lane():
    cfg = tiny_cfg()
    log = run_episode(NaNPlanner(ObservationConfig()), "highway-fast-v0", 0, 1, cfg)
    assert log.fallbacks == log.replans == 16  # 8 s at 2 Hz, every plan replaced
    v0 = log.state[0, 3]
    # braking at 4 m/s^2 from 25 m/s stops after 6.25 s and stays stopped
    assert v0 == pytest.approx(25.0)
    assert log.state[-1, 3] == pytest.approx(0.0, abs=0.3)
    assert log.state[20, 3] == pytest.approx(v0 - 4.0 * 2.0, abs=1.0)
    assert np.ptp(log.state[:, 1]) < 0.05  # stayed on its lane's centre line
    m = episode_metrics(log, cfg.metrics)
    assert m["fallbacks"] == 16 and m["lane_changes"] == 0


def test_seeded_episodes_repeat_exactly():
    cfg = tiny_cfg()
    for driver in (ExpertDriver(cfg.expert, ObservationConfig()), ConstantVelocityDriver(ObservationConfig())):
        a = run_episode(driver, "highway-fast-v0", 3, 2, cfg)
        b = run_episode(driver, "highway-fast-v0", 3, 2, cfg)
        np.testing.assert_array_equal(a.state, b.state)
        np.testing.assert_array_equal(a.ttc, b.ttc)
        ma, mb = episode_metrics(a, cfg.metrics), episode_metrics(b, cfg.metrics)
        for m in (ma, mb):
            m.pop("plan_s"), m.pop("sim_s"), m.pop("wall_s")
        assert ma == mb
    other = run_episode(ConstantVelocityDriver(ObservationConfig()), "highway-fast-v0", 3, 3, cfg)
    assert not np.array_equal(other.state[:5], a.state[:5])  # another episode, other traffic


def test_figures_do_not_depend_on_workers():
    cfg = tiny_cfg(duration_s=4.0)
    one = evaluate([DriverSpec("cv")], "highway-fast-v0", 2, 5, cfg, workers=1, progress=False)
    two = evaluate([DriverSpec("cv")], "highway-fast-v0", 2, 5, cfg, workers=2, progress=False)
    for label in ("expert", "cv"):
        assert one["drivers"][label]["episodes"] == two["drivers"][label]["episodes"]
        assert one["drivers"][label]["aggregate"] == two["drivers"][label]["aggregate"]


def test_expert_episode_is_the_recorded_scene():
    rec = load_config(default_config_path("tiny/highway.yaml"), HighwayRecordConfig)
    rec = dataclasses.replace(rec, duration_s=5.0)
    meta, df = record_episode(rec, 7, 0)
    cfg = tiny_cfg(duration_s=5.0, expert=rec.expert)
    cfg.env.common = dict(rec.env_config)
    log = run_episode(ExpertDriver(cfg.expert, ObservationConfig()), rec.env_id, 7, 0, cfg)
    ego = df[df["agent_id"] == meta.recorded_ego].sort_values("frame")
    np.testing.assert_array_equal(log.state, ego[["x", "y", "yaw", "speed"]].to_numpy())


def test_steady_past_gives_a_highway_env_ego_the_history_of_driving_steadily_into_the_episode():
    obs = ObservationConfig()                                    # 2 s of history, a pose every 0.1 s
    n, stride = obs.track_len, log_stride(obs)
    world, _, _ = HighwaySource("highway-fast-v0", {"vehicles_count": 0}).make(0, 0)
    try:
        world.start()
        now = world.ego_state()
        assert start_track(world, obs, stride).arrays()[1].tolist() == [False] * (n - 1) + [True]
        states, mask = start_track(world, obs, stride, steady_past=True).arrays()
        assert n == 21 and mask.all() and np.array_equal(states[-1], now)
        back = (n - 1 - np.arange(n - 1)) * obs.dt                # s before now, oldest first: 2.0 .. 0.1
        heading = np.array([np.cos(now[2]), np.sin(now[2])])
        assert np.allclose(states[:-1, :2], now[:2] - back[:, None] * now[3] * heading, atol=1e-9)
        assert np.allclose(states[:-1, 2:], now[2:])              # same heading and speed
        # a world with a short logged past (a replay's): the steady poses go before its oldest one
        logged = np.array([[10.0, 1.0, 0.0, 20.0], [12.0, 1.0, 0.0, 20.0]])
        short = type("Short", (), {"history": lambda self, k: logged, "ego_state": lambda self: now})()
        states, mask = start_track(short, obs, stride, steady_past=True).arrays()
        assert mask.all() and np.array_equal(states[-3:-1], logged) and np.allclose(states[-4], [8.0, 1.0, 0.0, 20.0])
    finally:
        world.close()
