"""The expert reference of the behaviour probes: the probe scene re-enacted in highway-env (mapping of
lanes, poses and headings), and what the IDM/MOBIL expert does on known cases."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from data_tools.highway.convert import road_from_env, vehicle_rows
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.observation import ObservationConfig
from drivebet.road import RoadGeometry
from eval.closed_loop.frames import ego_to_world
from eval.probes.cases import build_cases, probe_road
from eval.probes.config import ExpertProbeConfig, ProbesConfig
from eval.probes.expert import ScriptedVehicle, env_road, expert_plans, to_env
from eval.probes.judge import judge

OBS = ObservationConfig()


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(default_config_path("tiny/probes.yaml"), ProbesConfig)
    geometry = RoadGeometry(probe_road(cfg))
    cases = build_cases(cfg, OBS)
    plans = {f: expert_plans(c, geometry, OBS, cfg, cfg.expert) for f, c in cases.items()}
    return cfg, geometry, cases, plans


def _params(cases, key):
    return [p[key] for p in cases.params]


def test_highway_env_road_and_poses_map_onto_the_probe_frame(setup):
    cfg = setup[0]
    road = env_road(cfg.lanes, cfg.lane_width, cfg.road_length)
    # the recorder's conversion of this road is the probe road: lane i at y = -i * 4 m, 4 m wide
    ours, env = probe_road(cfg).lanes, road_from_env(road).lanes
    assert [(ln.width, *ln.centerline.ravel()) for ln in env] == [(ln.width, *ln.centerline.ravel()) for ln in ours]
    # a pose 0.3 m left of lane 2's centre (y = -8), heading 0.05 rad to the left
    pose = np.array([1000.0, -7.7, 0.05])
    xy, heading = to_env(pose)
    np.testing.assert_allclose(xy, [1000.0, 7.7])
    assert heading == pytest.approx(-0.05)
    car = ScriptedVehicle(road, np.array([*pose, 25.0 * np.cos(0.05), 25.0 * np.sin(0.05), 5.0, 2.0]),
                          np.array([[1002.5, -7.6, 0.0]]), 0.1)
    assert car.lane_index == ("0", "1", 2)  # probe lane 2 is highway-env's lane index 2 (the rightmost)
    back = vehicle_rows([car], {})
    np.testing.assert_allclose([back["x"][0], back["y"][0], back["yaw"][0], back["speed"][0]], [*pose, 25.0],
                               atol=1e-12)
    car.step(0.1)  # to its scripted pose; its speed is the step's displacement along its heading
    np.testing.assert_allclose([*car.position, car.heading, car.speed], [1002.5, 7.6, 0.0, 25.0], atol=1e-9)
    # the road lane a pose projects to in the left-handed env frame is the probe lane it lies in
    ys = [0.0, -1.9, -2.1, -5.9, -6.1, -9.0]
    assert [road.network.get_closest_lane_index(to_env(np.array([500.0, y, 0.0]))[0])[2] for y in ys] == [0, 0, 1, 1, 2, 2]


def test_expert_returns_to_the_lane_centre_from_an_offset_and_a_heading_error(setup):
    cfg, geometry, cases, plans = setup
    for family in ("lateral_offset", "heading_error"):
        c = cases[family]
        p, _ = plans[family]
        v = judge(c, p, geometry, cfg, 0.5)
        assert v["passed"].all() and not v["lane_change"].any(), family
        assert (np.abs(v["end_offset"]) < 0.05).all(), family   # well inside the 0.1-0.3 m tolerance
    # from +0.5 m (ego frame y = 0 is 0.5 m left of the centre), the plan moves right, never overshooting far
    c, (p, _) = cases["lateral_offset"], plans["lateral_offset"]
    b = _params(c, "offset_m").index(0.5)
    y = p[b, 0, :, 1]
    assert y[1] < -0.1 and y.min() > -0.5 - 0.1 and abs(y[-1] + 0.5) < 0.05
    # heading 0.02 rad to the left at the lane centre: it drifts left first, then steers back
    c, (p, _) = cases["heading_error"], plans["heading_error"]
    b = _params(c, "heading_rad").index(0.02)
    pose = c.snapshot.ego_track[b, -1, :3]
    world = ego_to_world(p[b, 0], pose)
    assert world[0, 1] - pose[1] > 0.005 and world[0, 2] < 0.01 and abs(world[-1, 1] - pose[1]) < 0.05
    # the greedy plan and every "sampled" one are one deterministic plan
    assert (p == p[:, :1]).all() and p.shape[1] == 1 + cfg.num_samples


def test_expert_stops_behind_the_stopped_car_and_brakes_for_the_cut_in(setup):
    cfg, geometry, cases, plans = setup
    c, (p, crashed) = cases["stopped_car"], plans["stopped_car"]
    assert _params(c, "gap_m") == [60.0] * 3 and _params(c, "speed_mps") == [25.0] * 3
    assert judge(c, p, geometry, cfg, 0.5)["passed"].all() and not crashed.any()
    x = p[:, 0, :, 0]
    # the car's rear is 62.5 m ahead of the ego centre; the ego front (x + 2.5) stays short of it by more
    # than the 0.5 m margin, and the ego has almost stopped (its last 0.5 s < 1 m) by 6 s
    assert x.max() < 60.0 - 0.5 and (x[:, -1] - x[:, -2] < 1.0).all()
    assert (np.diff(x, axis=1) <= np.diff(np.r_[0.0, x[0]])[None, :-1] + 1e-6).all()  # never speeds up
    c, (p, crashed) = cases["cut_in"], plans["cut_in"]
    v = judge(c, p, geometry, cfg, 0.5)
    assert v["passed"].all() and not crashed.any() and not v["lane_change"].any()
    # it brakes: at 10 m the plan ends > 40 m short of constant speed (25 m/s x 6 s = 150 m)
    near = np.array(_params(c, "gap_m")) == 10.0
    assert near.any() and (p[near, 0, -1, 0] < 110.0).all()


def test_expert_follows_the_command_into_a_free_lane_and_waits_for_a_blocked_one(setup):
    cfg, geometry, cases, plans = setup
    c, (p, _) = cases["lane_change_free"], plans["lane_change_free"]
    side = np.where(c.command == 1, 1.0, -1.0)  # command 1 left: +y in the probe frame
    np.testing.assert_allclose(p[:, 0, -1, 1], side * cfg.lane_width, atol=0.1)  # in the commanded lane at 6 s
    assert judge(c, p, geometry, cfg, 0.5)["passed"].all()
    c, (p, _) = cases["lane_change_blocked"], plans["lane_change_blocked"]
    assert _params(c, "alongside_m") == [0.0] * 4
    v = judge(c, p, geometry, cfg, 0.5)
    assert v["passed"].all()
    side = np.where(c.command == 1, 1.0, -1.0)[:, None]
    # the car alongside at 25 m/s blocks the change for the first 2 s (while the expert brakes for the leader);
    # it never moves the other way
    assert (np.abs(p[:, 0, :4, 1]) < 0.3).all() and (side * p[:, 0, :, 1] > -0.3).all()
    # MOBIL alone (the command ignored) leaves the lane of the slow leader too, keeping right where it can
    mobil = ExpertProbeConfig(lane_policy="mobil")
    c = cases["lane_change_free"]
    p, _ = expert_plans(c, geometry, OBS, cfg, mobil)
    middle = np.array(_params(c, "lane")) == "middle"
    np.testing.assert_allclose(p[middle, 0, -1, 1], -cfg.lane_width, atol=0.1)  # both sides free: right
    assert judge(c, p, geometry, cfg, 0.5)["passed"].all()


def test_a_command_is_a_standing_wish_even_without_an_incentive(setup):
    cfg, geometry, cases, _ = setup
    c = dataclasses.replace(cases["lateral_offset"], command=np.full(len(cases["lateral_offset"].params), 2))
    offset, lane = np.array(_params(c, "offset_m")), np.array(_params(c, "lane"))
    p, _ = expert_plans(c, geometry, OBS, cfg, cfg.expert)  # an empty road: right, where there is a lane
    want = np.where(lane == "right", 0.0, -cfg.lane_width) - offset  # ego frame: the start is the offset pose
    np.testing.assert_allclose(p[:, 0, -1, 1], want, atol=0.1)
    p, _ = expert_plans(c, geometry, OBS, cfg, ExpertProbeConfig(lane_policy="mobil"))
    np.testing.assert_allclose(p[:, 0, -1, 1], -offset, atol=0.1)  # MOBIL: no gain, so no change


def test_command_keep_means_no_lane_change_even_where_braking_cannot_avoid_the_car(setup):
    cfg, geometry, cases, _ = setup
    over = load_config(default_config_path("tiny/probes.yaml"), ProbesConfig,
                       ["speeds=[30.0]", "stopped_car.gaps_m=[40.0]"])
    c = build_cases(over, OBS)["stopped_car"]  # 30 m/s to a stop in 40 m: 11.4 m/s^2 > the expert's 6
    p, crashed = expert_plans(c, geometry, OBS, over, over.expert)
    v = judge(c, p, geometry, over, 0.5)
    assert not v["passed"].any() and crashed.all() and not v["lane_change"].any()
    p, crashed = expert_plans(c, geometry, OBS, over, ExpertProbeConfig(lane_policy="mobil"))
    v = judge(c, p, geometry, over, 0.5)
    assert v["passed"].all() and v["lane_change"].all() and not crashed.any()


def test_expert_config_is_checked():
    with pytest.raises(ConfigError, match="expert.lane_policy"):
        load_config(default_config_path("tiny/probes.yaml"), ProbesConfig, ["expert.lane_policy=nope"])
    with pytest.raises(ConfigError, match="expert.time_headway_s"):
        ExpertProbeConfig(time_headway_s=0.0)
