"""Static obstacles (highway-env's ``road.objects``) are agents: in the world, the observation, TTC and the scene log."""

import dataclasses

import numpy as np
import pytest

from data_tools.build.config import BuildConfig, SplitConfig
from data_tools.build.pipeline import build_samples
from data_tools.highway.record import HighwayRecordConfig, record_highway
from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig, build_observation
from drivebet.samples import load_samples
from drivebet.scenelog import AGENT_TYPES, read_scene_log
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.harness import run_episode
from eval.closed_loop.world import EgoTrack, HighwaySource, snapshot
from tests.test_closed_loop_observation import ObservingExpert

STATIC = AGENT_TYPES["static"]


@pytest.fixture()
def merge_world():
    world, _, _ = HighwaySource("merge-v0").make(6000, 0)
    yield world
    world.close()


def test_merge_v0s_obstacle_is_an_agent_at_speed_0_with_its_size(merge_world):
    (block,) = merge_world.env.road.objects
    agents, types = merge_world.agents()
    assert len(agents) == len(merge_world.others()) + 1 and types.tolist().count(STATIC) == 1
    row = agents[types == STATIC][0]
    # world frame: highway-env's y mirrored; speed 0; highway-env's Obstacle box 2 x 2 m
    np.testing.assert_allclose(row, [block.position[0], -block.position[1], 0.0, 0.0, 0.0, 2.0, 2.0], atol=1e-12)
    assert (types[types != STATIC] == AGENT_TYPES["car"]).all()


def test_the_obstacle_is_the_leader_ttc_and_crash_partner_of_an_ego_driving_into_it(merge_world):
    (block,) = merge_world.env.road.objects
    ego = merge_world.ego
    lane = merge_world.env.road.network.get_lane(block.lane_index)
    merge_world.env.road.vehicles = [ego]                  # nobody else: the block is the only one ahead
    ego.position = lane.position(lane.local_coordinates(block.position)[0] - 43.5, 0.0)
    ego.heading, ego.speed = lane.heading_at(0.0), 20.0
    ego.lane_index, ego.lane = block.lane_index, lane
    assert merge_world.leader_ttc() == pytest.approx((43.5 - 0.5 * (5.0 + 2.0)) / 20.0)   # 40 m gap at 20 m/s
    merge_world.install_tracker(load_config(default_config_path("closed_loop.yaml"), ClosedLoopConfig).tracker)
    # no plan to follow: the tracking ego holds its heading and speed, straight into the block
    for _ in range(40):
        merge_world.step()
        if merge_world.crashed:
            break
    assert merge_world.crashed and merge_world.crash_partner()[5:].tolist() == [2.0, 2.0]


def test_the_observation_sees_the_obstacle_as_a_stationary_non_truck_object(merge_world):
    (block,) = merge_world.env.road.objects
    ego = merge_world.ego
    ego.position = block.position + np.array([-30.0, -4.0])  # 30 m behind it, one lane to its left
    track = EgoTrack(ObservationConfig().track_len)
    track.push(merge_world.ego_state())
    obs = build_observation(snapshot(merge_world, track), merge_world.geometry, ObservationConfig())
    objects = obs["objects"][0][obs["objects_mask"][0]]
    seen = objects[(objects[:, 6] == 2.0) & (objects[:, 7] == 2.0)]      # length, width of the block
    assert len(seen) == 1
    x, y, vx, vy, cos_yaw, sin_yaw, _, _, is_truck, distance = seen[0]
    assert (x, y) == pytest.approx((30.0, -4.0)) and distance == pytest.approx(np.hypot(30.0, 4.0))
    assert (vx, vy) == pytest.approx((-float(ego.speed), 0.0), abs=1e-9)   # closing at the ego's speed
    assert (cos_yaw, sin_yaw, is_truck) == (1.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def merge_log(tmp_path_factory):
    rec = HighwayRecordConfig(env_id="merge-v0", duration_s=12.0)
    out = tmp_path_factory.mktemp("merge") / "logs"
    record_highway(rec, 1, 11, out, progress=False)
    return rec, out


def test_the_recorder_writes_the_obstacle_as_one_static_agent_never_an_ego(merge_log):
    _, out = merge_log
    (meta,), tables = read_scene_log(out)
    df = tables[meta.scene_id]
    static = df[df["agent_type"] == STATIC]
    assert static["agent_id"].nunique() == 1 and len(static) == meta.n_frames       # one id, every frame
    assert (static["speed"] == 0.0).all() and (static[["length", "width"]] == 2.0).all().all()
    assert int(static["agent_id"].iloc[0]) not in meta.ego_candidates and meta.recorded_ego == 0
    # the vehicles keep the ids of road order: the ego 0, the obstacle after every vehicle of the first frame
    first = df[df["frame"] == 0]
    assert static["agent_id"].iloc[0] == first["agent_id"].max()


def test_online_observation_of_merge_v0_equals_the_offline_sample_with_the_obstacle(merge_log, tmp_path):
    rec, out = merge_log
    obs_cfg = ObservationConfig()
    # anchors up to 1 s before the end of the merge section (the episode ends there): the obstacle comes in range
    build = BuildConfig(observation=obs_cfg, splits=SplitConfig(train=1.0, val=0.0, test=0.0), min_future_s=1.0)
    build_samples([out], tmp_path / "samples", build, progress=False)
    offline = load_samples(tmp_path / "samples", "train")
    mine = np.flatnonzero(offline["ego_id"] == 0)
    cfg = dataclasses.replace(load_config(default_config_path("tiny/closed_loop.yaml"), ClosedLoopConfig),
                              duration_s=float(offline["anchor_t"][mine].max()) + 0.5, expert=rec.expert)
    cfg.env.common = {}
    driver = ObservingExpert(cfg.expert, obs_cfg)
    run_episode(driver, rec.env_id, 11, 0, cfg)
    for i in mine:
        online = driver.seen[round(float(offline["anchor_t"][i]), 6)]
        for key in ("objects", "objects_mask"):     # (merge-v0's curved ramp: road features differ by ~1e-5)
            np.testing.assert_array_equal(online[key][0], offline[key][i], err_msg=key)
    # the obstacle came into range: some anchor perceives a 2 x 2 m object
    blocks = (offline["objects"][mine][..., 6] == 2.0) & (offline["objects"][mine][..., 7] == 2.0)
    assert (blocks & offline["objects_mask"][mine]).any()
