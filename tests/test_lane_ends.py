"""observation.lane_ends: the distance along the road to where the ego's lane and the lanes beside it end, on
highway-env's merge-v0, drivebet's lane drop, stock highway-fast-v0 and a SUMO on-ramp; online equals offline."""

from __future__ import annotations

import dataclasses
import importlib.util

import gymnasium as gym
import numpy as np
import pytest
from test_closed_loop_observation import ObservingExpert

from data_tools.build.config import BuildConfig, SplitConfig
from data_tools.build.pipeline import build_samples
from data_tools.highway.convert import env_to_world_xy, lane_keys, road_from_env
from data_tools.highway.lane_drop import ENV_ID as LANE_DROP
from data_tools.highway.record import HighwayRecordConfig, record_highway
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.lane_ends import LANE_END_FEATURES, lane_end_table
from drivebet.observation import EGO_STATE_FEATURES, ObservationConfig, WorldSnapshot, build_observation
from drivebet.road import RoadGeometry
from drivebet.samples import OBS_KEYS, feature_names, load_samples, read_manifest
from drivebet.scenelog import read_scenes_index
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.harness import run_episode
from eval.closed_loop.world import EgoTrack, HighwaySource, snapshot

E = len(EGO_STATE_FEATURES)   # the lane-end columns follow the 11 of before
CFG = ObservationConfig(lane_ends=True)
FAR = ObservationConfig(lane_ends=True, lane_ends_range=400.0)


def ends_at(geom: RoadGeometry, xy, yaw: float = 0.0, cfg: ObservationConfig = CFG) -> np.ndarray:
    """The lane-end columns (3,) of an ego standing at world ``xy`` heading ``yaw`` on an empty road."""
    track = np.tile([xy[0], xy[1], yaw, 20.0], (cfg.track_len, 1))[None]
    snap = WorldSnapshot(track, np.ones((1, cfg.track_len), bool), np.array([[5.0, 2.0]]), np.zeros((1, 0, 7)),
                         np.zeros((1, 0), np.int8), np.zeros((1, 0), bool))
    return build_observation(snap, geom, cfg)["ego_state"][0, E:]


def live_ends(env_id: str, episode: int, cfg: ObservationConfig = FAR):
    """(world, lane-end columns (3,)) of episode ``episode``'s first state, the ego standing still in history."""
    world, _, _ = HighwaySource(env_id, ClosedLoopConfig().env.for_env(env_id)).make(0, episode)
    track = EgoTrack(cfg.track_len)
    for _ in range(cfg.track_len):
        track.push(world.ego_state())
    obs = build_observation(snapshot(world, track), world.geometry, cfg)
    return world, obs["ego_state"][0, E:]


@pytest.mark.parametrize("episode", [0, 1, 2, 3])
def test_lane_drop_the_right_lane_ends_at_the_drawn_distance_and_the_lanes_beside_go_on(episode):
    world, ends = live_ends(LANE_DROP, episode)
    drawn = world.env.unwrapped.drop_x - world.ego.position[0]          # the ego's centre to the lane's end
    assert 150.0 <= drawn <= 300.0
    assert abs(ends[0] - drawn) < 0.5
    assert ends[1:].tolist() == [400.0, 0.0]                            # the middle lane goes on; none to the right
    # the default range (200 m): an end farther than that reads 200
    assert build_observation(snapshot(world, _still(world, CFG)), world.geometry, CFG)["ego_state"][0, E] == \
        pytest.approx(min(drawn, 200.0), abs=0.5)
    world.close()


def _still(world, cfg):
    track = EgoTrack(cfg.track_len)
    for _ in range(cfg.track_len):
        track.push(world.ego_state())
    return track


def test_merge_v0_the_ramp_lane_ends_where_highway_env_ends_it_and_the_main_lanes_do_not():
    env = gym.make("merge-v0")
    env.reset(seed=0)
    net = env.unwrapped.road.network
    geom = RoadGeometry(road_from_env(env.unwrapped.road))
    ramp, sine, accel = (net.get_lane(k) for k in (("j", "k", 0), ("k", "b", 0), ("b", "c", 2)))
    x0 = float(accel.position(0.0, 0.0)[0])                           # where the acceleration lane starts (230 m)
    # on the acceleration lane, 20 m in: its end is highway-env's lane length on; left the main lane goes on
    assert ends_at(geom, (x0 + 20.0, -8.0)) == pytest.approx([accel.length - 20.0, 200.0, 0.0], abs=0.5)
    # on the ramp's S-bend, 40 m into it: the rest of it, then the acceleration lane (its lane ids change on the way)
    p = env_to_world_xy(sine.position(40.0, 0.0))
    yaw = -sine.heading_at(40.0)
    assert ends_at(geom, p, yaw)[0] == pytest.approx(sine.length - 40.0 + accel.length, abs=0.5)
    # on the straight ramp 50 m in: 310 m to go, beyond 200 m
    assert ends_at(geom, (50.0, -14.5)).tolist() == [200.0, 0.0, 0.0]
    assert ends_at(geom, (50.0, -14.5), cfg=FAR)[0] == pytest.approx(ramp.length - 50.0 + sine.length + accel.length,
                                                                      abs=0.5)
    # in the right main lane beside the acceleration lane: the lane on the right ends, the ego's does not
    assert ends_at(geom, (x0 + 10.0, -4.0)) == pytest.approx([200.0, 200.0, accel.length - 10.0], abs=0.5)
    # the map's end (every lane stops at 460 m) is no lane end
    assert ends_at(geom, (400.0, -4.0)).tolist() == [200.0, 200.0, 0.0]
    to_end = lane_end_table(geom).to_end
    names = [f"{a}->{b}#{i}" for a, b, i in lane_keys(env.unwrapped.road)]
    assert {n for n, d in zip(names, to_end, strict=True) if np.isfinite(d)} == {"j->k#0", "k->b#0", "b->c#2"}
    env.close()


@pytest.mark.parametrize("episode", [0, 1])
def test_highway_fast_no_lane_ends_within_range(episode):
    world, ends = live_ends("highway-fast-v0", episode)
    assert not np.isfinite(lane_end_table(world.geometry).to_end).any()
    lane = world.ego.lane_index[2]                                    # highway-env counts lanes from the left
    n = len(world.env.unwrapped.road.network.graph["0"]["1"])
    assert ends.tolist() == [400.0, 400.0 if lane > 0 else 0.0, 400.0 if lane < n - 1 else 0.0]
    world.close()


def test_off_leaves_ego_state_and_its_names_as_before_and_on_names_three_more():
    world, _ = live_ends(LANE_DROP, 0)
    snap = snapshot(world, _still(world, CFG))
    off = build_observation(snap, world.geometry, ObservationConfig())
    on = build_observation(snap, world.geometry, CFG)
    assert off["ego_state"].shape == (1, E) and on["ego_state"].shape == (1, E + 3)
    assert on["ego_state"][:, :E].tobytes() == off["ego_state"].tobytes()
    assert all(on[k].tobytes() == off[k].tobytes() for k in off if k != "ego_state")
    world.close()


@pytest.mark.skipif(importlib.util.find_spec("libsumo") is None, reason="libsumo not installed")
def test_sumo_on_ramp_the_acceleration_lane_ends_and_samples_show_it(tmp_path):
    tiny = default_config_path("tiny")
    assert main(["data", "record-sumo", "--config", str(tiny / "sumo.yaml"), "--out", str(tmp_path / "sumo")]) == 0
    (meta,) = read_scenes_index(tmp_path / "sumo")
    geom = RoadGeometry(meta.road)
    names = [ln.name for ln in meta.road.lanes]
    to_end = dict(zip(names, lane_end_table(geom).to_end, strict=True))
    accel = names.index("main1_0")          # the on-ramp edge's lane 0 goes on in the acceleration lane, which ends
    assert {n for n, d in to_end.items() if np.isfinite(d)} == {"on_ramp_0", "main1_0"}
    assert to_end["main1_0"] == pytest.approx(geom.lane_len[accel])
    assert to_end["on_ramp_0"] == pytest.approx(geom.lane_len[names.index("on_ramp_0")] + geom.lane_len[accel])
    assert main(["data", "build", "--config", str(tiny / "samples.yaml"), "--logs", str(tmp_path / "sumo"),
                 "--out", str(tmp_path / "samples"), "--set", "observation.lane_ends=true", "--set",
                 "splits={train: 1.0, val: 0.0, test: 0.0}", "--no-progress"]) == 0
    manifest = read_manifest(tmp_path / "samples")
    assert feature_names(manifest, "ego_state")[E:] == [n for n, _ in LANE_END_FEATURES]
    assert manifest["stats"]["ego_state"]["std"][E] >= 10.0
    s = load_samples(tmp_path / "samples", "train")
    pose = s["anchor_pose"]
    lane = geom.project(pose[:, :2], pose[:, 2])
    on_accel = lane["lane"] == accel
    assert on_accel.sum() > 10
    want = np.clip(geom.lane_len[accel] - lane["s"][on_accel], 0.0, 200.0)
    np.testing.assert_allclose(s["ego_state"][on_accel, E], want, atol=1e-3)
    assert (s["ego_state"][on_accel, E] < geom.lane_len[accel]).all()


def test_online_equals_offline_on_the_lane_drop(tmp_path):
    rec = load_config(default_config_path("tiny/highway.yaml"), HighwayRecordConfig)
    rec = dataclasses.replace(rec, env_id=LANE_DROP, env_config={"vehicles_count": 8}, duration_s=9.0)
    record_highway(rec, 1, 11, tmp_path / "logs", progress=False)
    obs_cfg = ObservationConfig(lane_ends=True, max_objects=4)
    build = BuildConfig(observation=obs_cfg, splits=SplitConfig(train=1.0, val=0.0, test=0.0))
    build_samples([tmp_path / "logs"], tmp_path / "samples", build, progress=False)
    offline = load_samples(tmp_path / "samples", "train")
    mine = np.flatnonzero(offline["ego_id"] == 0)
    assert len(mine) == 7
    cfg = dataclasses.replace(load_config(default_config_path("tiny/closed_loop.yaml"), ClosedLoopConfig),
                              duration_s=3.5, expert=rec.expert)
    cfg.env.common = dict(rec.env_config)
    driver = ObservingExpert(cfg.expert, obs_cfg)
    run_episode(driver, rec.env_id, 11, 0, cfg)
    for i in mine:
        seen = driver.seen[round(float(offline["anchor_t"][i]), 6)]
        for key in OBS_KEYS:
            if key != "command":
                np.testing.assert_array_equal(seen[key][0], offline[key][i], err_msg=key)
    ends = offline["ego_state"][mine, E]
    assert 0.0 < ends.min() < 200.0                  # the lane's end came within range and was compared
