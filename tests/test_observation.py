import numpy as np
import pytest
from synthetic import known_scene, straight_road

from data_tools.build import scene_samples
from drivebet.errors import DataError
from drivebet.observation import (
    EGO_STATE_FEATURES,
    OBJECT_FEATURES,
    ObservationConfig,
    WorldSnapshot,
    build_observation,
    observation_features,
    to_ego_frame,
    to_world_frame,
)

EGO = {n: i for i, (n, _) in enumerate(EGO_STATE_FEATURES)}
OBJ = {n: i for i, (n, _) in enumerate(OBJECT_FEATURES)}


def _snapshot(agents_xy, cfg, agents_yaw=None, speed=25.0, sizes=(4.5, 2.0)):
    """One straight-driving ego at (100, 0) heading east and agents at the given world positions."""
    B, N = agents_xy.shape[:2]
    Th = cfg.track_len
    t = np.arange(Th) * cfg.dt - cfg.history_s
    track = np.zeros((B, Th, 4))
    track[:, :, 0] = 100.0 + speed * t
    track[:, :, 3] = speed
    agents = np.zeros((B, N, 7))
    agents[..., 0:2] = agents_xy
    agents[..., 2] = 0.0 if agents_yaw is None else agents_yaw
    agents[..., 3] = speed
    agents[..., 5], agents[..., 6] = sizes
    return WorldSnapshot(track, np.ones((B, Th), bool), np.tile([4.5, 1.9], (B, 1)), agents,
                         np.zeros((B, N), np.int8), np.ones((B, N), bool))


def test_ego_frame_round_trip_and_hand_values():
    rng = np.random.default_rng(0)
    pose = np.column_stack([rng.uniform(-1e3, 1e3, 50), rng.uniform(-1e3, 1e3, 50), rng.uniform(-4, 4, 50)])
    pts = rng.uniform(-500, 500, (50, 7, 2))
    np.testing.assert_allclose(to_world_frame(to_ego_frame(pts, pose), pose), pts, atol=1e-9)
    # ego at (10, 5) heading north: a point 10 m north is straight ahead, one 10 m west is on the left
    ego = to_ego_frame(np.array([[[10.0, 15.0], [0.0, 5.0]]]), np.array([[10.0, 5.0, np.pi / 2]]))
    np.testing.assert_allclose(ego[0], [[10.0, 0.0], [0.0, 10.0]], atol=1e-12)


@pytest.fixture(scope="module")
def known_samples():
    from data_tools.build import BuildConfig

    meta, df = known_scene()
    return scene_samples(meta, df, 0, BuildConfig(), "known")


def _pick(samples, ego_id, t):
    i = np.flatnonzero((samples["ego_id"] == ego_id) & np.isclose(samples["anchor_t"], t))
    assert len(i) == 1
    return {k: v[i[0]] for k, v in samples.items()}


def test_known_sample_objects_are_hand_computed(known_samples):
    s = _pick(known_samples, 0, 5.0)  # ego at (175, 0) heading east at 25 m/s
    assert s["objects_mask"].tolist() == [True] * 4 + [False] * 12  # agent 5 is 150 m away: not perceived
    ob = s["objects"][:4]
    # nearest first: agent 3 (-25, 3.5) 1 m/s slower, agent 1 (30, 0), truck 4 (40, 7), agent 2 (60, 0)
    np.testing.assert_allclose(ob[:, [OBJ["x"], OBJ["y"]]], [[-25, 3.5], [30, 0], [40, 7], [60, 0]], atol=1e-4)
    np.testing.assert_allclose(ob[:, OBJ["vx"]], [-1, 0, 0, 0], atol=1e-5)
    np.testing.assert_allclose(ob[:, OBJ["distance"]], [np.hypot(25, 3.5), 30, np.hypot(40, 7), 60], rtol=1e-6)
    np.testing.assert_allclose(ob[:, OBJ["is_truck"]], [0, 0, 1, 0])
    np.testing.assert_allclose(ob[:, [OBJ["length"], OBJ["width"]]], [[4.5, 1.9], [4.5, 1.9], [12, 2.5], [4.5, 1.9]])
    np.testing.assert_allclose(ob[:, OBJ["cos_yaw"]], 1.0)
    assert not s["objects"][4:].any()
    es = s["ego_state"]
    expected = {"speed": 25, "accel": 0, "yaw_rate": 0, "lane_lateral": 0, "lane_yaw": 0, "lane_index": 0,
                "n_lanes": 3, "dist_left_edge": 8.75, "dist_right_edge": 1.75, "length": 4.5, "width": 1.9}
    for name, v in expected.items():
        assert es[EGO[name]] == pytest.approx(v, abs=1e-5), name
    np.testing.assert_allclose(s["ego_history"], [[-50, 0, 0, 25], [-37.5, 0, 0, 25], [-25, 0, 0, 25],
                                                  [-12.5, 0, 0, 25]], atol=1e-5)
    assert s["ego_history_mask"].all() and s["command"] == 0


def test_known_sample_target_and_gt_boxes_are_hand_computed(known_samples):
    s = _pick(known_samples, 0, 5.0)
    k = np.arange(1, 13)
    np.testing.assert_allclose(s["target"][:, 0], 12.5 * k, atol=1e-4)
    # lane change from frame 100 over 40 frames: smoothstep at u = 0.125 and 0.25 (frames 105, 110)
    np.testing.assert_allclose(s["target"][:, 1], [0] * 10 + [3.5 * 0.04296875, 3.5 * 0.15625], atol=1e-5)
    vy = 3.5 * 6 * 0.125 * 0.875 / 4.0
    assert s["target"][10, 2] == pytest.approx(np.arctan2(vy, 25.0), abs=1e-6)
    assert s["target_mask"].all()
    # GT agents within 150 m at the anchor: 3, 1, 4, 2 (agent 5 is 150.16 m away)
    assert s["gt_boxes_mask"].any(axis=1).tolist() == [True] * 4 + [False] * 28
    # in the ego frame at the anchor: agent 3 drives 24 m/s from -25 m, agent 1 25 m/s from 30 m
    np.testing.assert_allclose(s["gt_boxes"][0, :, 0], -25.0 + 12.0 * k, atol=1e-4)
    np.testing.assert_allclose(s["gt_boxes"][1, :, :2], np.stack([30.0 + 12.5 * k, 0 * k], axis=1), atol=1e-4)
    np.testing.assert_allclose(s["gt_boxes"][2, 0, 3:], [12.0, 2.5])


def test_known_scene_commands_follow_the_lane_changes(known_samples):
    ego = known_samples["ego_id"] == 0
    t = known_samples["anchor_t"][ego]
    cmd = known_samples["command"][ego]
    # the ego crosses into lane 1 between frames 120 and 125: anchors 6.5 s .. 12.0 s see it within 6 s
    assert np.all(cmd[(t >= 6.5) & (t <= 12.0)] == 1)
    assert np.all(cmd[(t < 6.5) | (t > 12.0)] == 0)
    truck = known_samples["command"][known_samples["ego_id"] == 4]
    assert (truck == 2).sum() == 12 and (truck == 1).sum() == 0


def test_occlusion_hides_the_car_behind_the_nearer_one(known_samples):
    from data_tools.build import BuildConfig

    meta, df = known_scene()
    cfg = BuildConfig(observation=ObservationConfig(occlusion=True))
    s = _pick(scene_samples(meta, df, 0, cfg, "known"), 0, 5.0)
    # agent 2 (60, 0) is straight behind agent 1 (30, 0); the truck (40, 7) is off to the side
    assert s["objects_mask"].sum() == 3
    np.testing.assert_allclose(s["objects"][:3, [OBJ["x"], OBJ["y"]]], [[-25, 3.5], [30, 0], [40, 7]], atol=1e-4)


def test_occlusion_only_along_the_ray():
    cfg = ObservationConfig(occlusion=True)
    # ego at (100, 0): A 20 m ahead, B 40 m ahead behind A, C 40 m ahead one lane left (ray at y = 1.75 by A)
    snap = _snapshot(np.array([[[120.0, 0.0], [140.0, 0.0], [140.0, 3.5]]]), cfg)
    obs = build_observation(snap, straight_road(), cfg)
    assert obs["objects_mask"][0].sum() == 2
    np.testing.assert_allclose(obs["objects"][0, :2, [OBJ["x"], OBJ["y"]]].T, [[20, 0], [40, 3.5]], atol=1e-9)
    off = build_observation(snap, straight_road(), ObservationConfig(occlusion=False))
    assert off["objects_mask"][0].sum() == 3


def test_perception_range_and_max_objects_respected():
    rng = np.random.default_rng(1)
    cfg = ObservationConfig(max_objects=8, perception_range=50.0)
    xy = np.stack([rng.uniform(-50, 250, (64, 80)), rng.uniform(-20, 20, (64, 80))], axis=-1)
    snap = _snapshot(xy, cfg)
    snap.agents_mask[:, ::3] = False
    obs = build_observation(snap, straight_road(), cfg)
    d = np.hypot(xy[..., 0] - 100.0, xy[..., 1])
    inside = snap.agents_mask & (d <= 50.0)
    m = obs["objects_mask"]
    assert obs["objects"].shape == (64, 8, 10)
    np.testing.assert_array_equal(m.sum(axis=1), np.minimum(inside.sum(axis=1), 8))
    dist = obs["objects"][..., OBJ["distance"]]
    assert np.all(dist[m] <= 50.0)
    for b in range(64):  # the filled slots are exactly the nearest perceivable agents, nearest first
        expected = np.sort(d[b][inside[b]])[:8]
        np.testing.assert_allclose(dist[b][m[b]], expected, rtol=1e-5)


def test_fewer_agents_than_slots_are_padded():
    cfg = ObservationConfig()
    obs = build_observation(_snapshot(np.array([[[130.0, 0.0]]]), cfg), straight_road(), cfg)
    assert obs["objects"].shape == (1, 16, 10) and obs["objects_mask"][0].tolist() == [True] + [False] * 15


def test_kinematics_and_partial_history():
    cfg = ObservationConfig()
    Th = cfg.track_len
    t = np.arange(Th) * 0.1 - 2.0
    track = np.zeros((1, Th, 4))
    track[0, :, 0] = 100.0 + 20.0 * t
    track[0, :, 2] = 0.1 * t            # 0.1 rad/s
    track[0, :, 3] = 20.0 + 2.0 * t     # 2 m/s^2
    mask = np.zeros((1, Th), bool)
    mask[0, 15:] = True                 # the ego appeared 0.5 s ago
    snap = WorldSnapshot(track, mask, np.array([[4.5, 1.9]]), np.zeros((1, 0, 7)), np.zeros((1, 0), np.int8),
                         np.zeros((1, 0), bool))
    obs = build_observation(snap, straight_road(), cfg, command=np.array([1]))
    es = obs["ego_state"][0]
    assert es[EGO["accel"]] == pytest.approx(2.0, abs=1e-5)
    assert es[EGO["yaw_rate"]] == pytest.approx(0.1, abs=1e-5)
    assert obs["ego_history_mask"][0].tolist() == [False, False, False, True]
    assert not obs["ego_history"][0, :3].any()
    np.testing.assert_allclose(obs["ego_history"][0, 3], [-10.0, 0.0, -0.05, 19.0], atol=1e-5)
    assert obs["command"].tolist() == [1] and not obs["objects_mask"].any()


def test_bad_snapshot_shape_names_the_field():
    cfg = ObservationConfig()
    snap = _snapshot(np.zeros((2, 3, 2)), cfg)
    snap.ego_track = snap.ego_track[:, 1:]
    with pytest.raises(DataError, match=r"WorldSnapshot.ego_track: shape \[2, 20, 4\]"):
        build_observation(snap, straight_road(), cfg)


def test_features_match_array_widths():
    cfg = ObservationConfig()
    f = observation_features(cfg)
    obs = build_observation(_snapshot(np.array([[[130.0, 0.0]]]), cfg), straight_road(), cfg)
    for key in ("ego_history", "ego_state", "objects"):
        assert len(f[key]) == obs[key].shape[-1]
        assert all(set(x) == {"name", "unit"} for x in f[key])
