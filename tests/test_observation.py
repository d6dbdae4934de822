import numpy as np
import pytest
from synthetic import known_scene, straight_road

from data_tools.build.sample import scene_samples
from drivebet.errors import ConfigError, DataError
from drivebet.observation import (
    EGO_STATE_FEATURES,
    NEIGHBOUR_SLOTS,
    OBJECT_FEATURES,
    ObservationConfig,
    WorldSnapshot,
    build_observation,
    observation_features,
    to_ego_frame,
    to_world_frame,
)
from drivebet.samples import LEGACY_OBSERVATION
from drivebet.scenelog import Lane, Road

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
    from data_tools.build.config import BuildConfig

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
    from data_tools.build.config import BuildConfig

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


LANES_ON = {"lanes_ahead": True, "neighbours": True, "lanes_ahead_points": 10}  # 10 .. 100 m
SLOT = {n: i for i, n in enumerate(NEIGHBOUR_SLOTS)}


def _four_metre_road(n: int = 3) -> Road:
    """n eastbound lanes 4 m wide at y = 0, 4, 8, ... (position 0 rightmost), x = 0 .. 1000."""
    return Road([Lane(i, np.array([[0.0, 4.0 * i], [1000.0, 4.0 * i]]), 4.0) for i in range(n)])


def _ego_at(snap, y):
    snap.ego_track[..., 1] = y
    return snap


def test_lanes_ahead_on_a_straight_road_are_hand_computed():
    cfg = ObservationConfig(**LANES_ON)
    k = 10.0 * np.arange(1, 11)
    middle = build_observation(_ego_at(_snapshot(np.zeros((1, 0, 2)), cfg), 4.0), _four_metre_road(), cfg)
    assert middle["lanes_ahead"].shape == (1, 3, 10, 2) and middle["lanes_ahead"].dtype == np.float32
    for row, y in enumerate([0.0, 4.0, -4.0]):  # ego, left, right lane
        np.testing.assert_allclose(middle["lanes_ahead"][0, row], np.stack([k, np.full(10, y)], 1), atol=1e-5)
    assert middle["lanes_ahead_mask"].all()
    # in the rightmost lane there is no right lane: mask False and zeros
    right = build_observation(_snapshot(np.zeros((1, 0, 2)), cfg), _four_metre_road(), cfg)
    assert right["lanes_ahead_mask"][0].all(axis=1).tolist() == [True, True, False]
    assert not right["lanes_ahead_mask"][0, 2].any() and not right["lanes_ahead"][0, 2].any()
    # 0.3 m left of the centre: the lane is 0.3 m to the right of the ego
    off = build_observation(_ego_at(_snapshot(np.zeros((1, 0, 2)), cfg), 4.3), _four_metre_road(), cfg)
    np.testing.assert_allclose(off["lanes_ahead"][0, 0, :, 1], -0.3, atol=1e-5)


def test_lanes_ahead_bend_with_a_circular_lane():
    R, cfg = 200.0, ObservationConfig(**LANES_ON)
    th = np.linspace(0.0, 1.0, 2001)  # 0.5 mm chord sagitta: the polyline is the arc to ~1e-4 m
    lanes = [Lane(i, np.stack([r * np.sin(th), R - r * np.cos(th)], 1), 4.0) for i, r in enumerate([R + 4, R, R - 4])]
    snap = _snapshot(np.zeros((1, 0, 2)), cfg)
    snap.ego_track[0, :, 0] -= 100.0  # ego at (0, 0) heading east: the arc's start, turning left about (0, R)
    obs = build_observation(snap, Road(lanes), cfg)
    a = 10.0 * np.arange(1, 11) / R
    for row, r in enumerate([R, R - 4, R + 4]):   # ego lane, left (inner), right (outer) abreast of it
        np.testing.assert_allclose(obs["lanes_ahead"][0, row], np.stack([r * np.sin(a), R - r * np.cos(a)], 1),
                                   atol=2e-3)
    assert obs["lanes_ahead_mask"].all()
    assert obs["lanes_ahead"][0, 0, -1, 1] == pytest.approx(R * (1 - np.cos(0.5)), abs=2e-3)  # 24.5 m left at 100 m


def test_lanes_ahead_follow_a_joint_and_end_with_their_lane():
    # the ego lane continues onto the next edge at x = 150; the right lane ends at x = 140
    lanes = [Lane(0, np.array([[0.0, 0.0], [150.0, 0.0]]), 4.0), Lane(1, np.array([[150.0, 0.0], [500.0, 0.0]]), 4.0),
             Lane(2, np.array([[0.0, -4.0], [140.0, -4.0]]), 4.0)]
    cfg = ObservationConfig(**LANES_ON)
    obs = build_observation(_snapshot(np.zeros((1, 0, 2)), cfg), Road(lanes), cfg)   # ego at x = 100
    k = 10.0 * np.arange(1, 11)
    np.testing.assert_allclose(obs["lanes_ahead"][0, 0], np.stack([k, 0 * k], 1), atol=1e-6)
    assert obs["lanes_ahead_mask"][0, 0].all() and not obs["lanes_ahead_mask"][0, 1].any()
    assert obs["lanes_ahead_mask"][0, 2].tolist() == [True] * 4 + [False] * 6   # 110 .. 140 m exist


def test_leader_and_neighbours_are_hand_computed():
    cfg = ObservationConfig(**LANES_ON)
    # ego (100, 4) at 25 m/s in the middle lane: leader 30 m ahead 5 m/s slower (length 4.5, ego 4.5);
    # a truck 20 m behind in the left lane 3 m/s faster; a car 12 m ahead in the right lane at the same speed
    snap = _ego_at(_snapshot(np.array([[[130.0, 4.0], [80.0, 8.0], [112.0, 0.3]]]), cfg), 4.0)
    snap.agents[0, :, 3] = [20.0, 28.0, 25.0]
    snap.agents[0, 1, 5] = 12.0
    obs = build_observation(snap, _four_metre_road(), cfg)
    nb, m = obs["neighbours"][0], obs["neighbours_mask"][0]
    assert m.tolist() == [True, False, False, True, True, False]
    assert nb[SLOT["ego_ahead"]].tolist() == pytest.approx([30.0 - (4.5 + 4.5) / 2, 5.0], abs=1e-4)
    assert nb[SLOT["left_behind"]].tolist() == pytest.approx([20.0 - (4.5 + 12.0) / 2, 3.0], abs=1e-4)
    assert nb[SLOT["right_ahead"]].tolist() == pytest.approx([12.0 - 4.5, 0.0], abs=1e-4)
    assert not nb[~m].any()
    # nearest wins: a second car 50 m ahead in the ego lane does not replace the leader
    snap2 = _ego_at(_snapshot(np.array([[[150.0, 4.0], [130.0, 4.0]]]), cfg), 4.0)
    assert build_observation(snap2, _four_metre_road(), cfg)["neighbours"][0, SLOT["ego_ahead"], 0] == \
        pytest.approx(25.5, abs=1e-4)


def test_neighbour_lateral_offset_and_speed_are_hand_computed():
    # ego (100, 4) at 25 m/s in the middle lane: a car 20 m ahead in the right lane 1 m towards the ego lane
    # (y = 1; its lane centre y = 0), moving across at 1 m/s, 4 m/s slower: a cut-in starting; a left-lane car
    # 10 m behind 0.3 m left of its lane centre; a leader 50 m ahead on the ego lane's centre
    on = ObservationConfig(neighbour_lateral=True, neighbour_lookahead_s=0.0, **LANES_ON)
    snap = _ego_at(_snapshot(np.array([[[120.0, 1.0], [90.0, 8.3], [150.0, 4.0]]]), on), 4.0)
    snap.agents[0, 0, 3:5] = 21.0, 1.0
    obs = build_observation(snap, _four_metre_road(), on)
    nb = obs["neighbours"][0]
    assert nb.shape == (6, 4)
    assert nb[SLOT["right_ahead"]].tolist() == pytest.approx([20.0 - 4.5, 4.0, -3.0, 1.0], abs=1e-4)
    assert nb[SLOT["left_behind"]].tolist() == pytest.approx([10.0 - 4.5, 0.0, 4.3, 0.0], abs=1e-4)
    assert nb[SLOT["ego_ahead"]].tolist() == pytest.approx([50.0 - 4.5, 0.0, 0.0, 0.0], abs=1e-4)
    assert not nb[~obs["neighbours_mask"][0]].any()
    # the first two features are the plain neighbours' own, and the feature names follow the width
    plain = build_observation(snap, _four_metre_road(), ObservationConfig(neighbour_lookahead_s=0.0, **LANES_ON))
    assert np.array_equal(plain["neighbours"][0], nb[:, :2])
    assert [f["name"] for f in observation_features(on)["neighbours"]] == ["gap", "closing", "lateral",
                                                                         "lateral_speed"]
    with pytest.raises(ConfigError, match="neighbour_lateral"):
        ObservationConfig(neighbours=False, neighbour_lateral=True)


def test_an_occluded_car_is_not_a_neighbour_and_oncoming_cars_are_not_leaders():
    # ego (100, 4): a car at (120, 2.7) in the ego lane hides a right-lane car at (160, 0) (the ray
    # passes y = 4 - 4 * 20/60 = 2.67 at x = 120)
    on = ObservationConfig(occlusion=True, **LANES_ON)
    snap = _ego_at(_snapshot(np.array([[[120.0, 2.7], [160.0, 0.0]]]), on), 4.0)
    hidden = build_observation(snap, _four_metre_road(), on)
    assert hidden["neighbours_mask"][0].tolist() == [True, False, False, False, False, False]
    seen = build_observation(snap, _four_metre_road(), ObservationConfig(**LANES_ON))
    assert seen["neighbours_mask"][0, SLOT["right_ahead"]]
    assert seen["neighbours"][0, SLOT["right_ahead"], 0] == pytest.approx(60.0 - 4.5, abs=1e-4)
    # a car heading the other way 30 m ahead in the ego lane is no leader
    snap = _ego_at(_snapshot(np.array([[[130.0, 4.0]]]), on, agents_yaw=np.pi), 4.0)
    assert not build_observation(snap, _four_metre_road(), on)["neighbours_mask"].any()


def test_neighbours_follow_a_curved_lane():
    # on a left arc of radius 200 a leader 45 m of arc ahead sits 5 m left of the ego's heading line,
    # yet is in the ego lane: the gap is measured along the lane (chord ~ arc at this curvature)
    R, cfg = 200.0, ObservationConfig(**LANES_ON)
    th = np.linspace(0.0, 1.0, 2001)
    lanes = [Lane(i, np.stack([r * np.sin(th), R - r * np.cos(th)], 1), 4.0) for i, r in enumerate([R + 4, R, R - 4])]
    a = 45.0 / R
    snap = _snapshot(np.array([[[R * np.sin(a), R - R * np.cos(a)]]]), cfg, agents_yaw=a)
    snap.agents[0, 0, 3:5] = 20.0 * np.cos(a), 20.0 * np.sin(a)   # 20 m/s along the lane: its x speed is 19.5
    snap.ego_track[0, :, 0] -= 100.0
    obs = build_observation(snap, Road(lanes), cfg)
    assert obs["neighbours_mask"][0].tolist() == [True, False, False, False, False, False]
    assert obs["neighbours"][0, 0, 0] == pytest.approx(45.0 - 4.5, abs=0.05)
    assert obs["neighbours"][0, 0, 1] == pytest.approx(5.0, abs=0.01)  # 25 - 20 m/s, along the lane


def test_lane_and_neighbour_features_are_named_and_off_in_a_config_stored_before_them():
    cfg = ObservationConfig(**LANES_ON)
    f = observation_features(cfg)
    obs = build_observation(_snapshot(np.array([[[130.0, 0.0]]]), cfg), _four_metre_road(), cfg)
    for key in ("lanes_ahead", "neighbours"):
        assert len(f[key]) == obs[key].shape[-1] and f"{key}_mask" in f
    assert "[10.0, 20.0, 30.0" in f["lanes_ahead"][0]["unit"]
    legacy = ObservationConfig(**LEGACY_OBSERVATION)
    plain = build_observation(_snapshot(np.array([[[130.0, 0.0]]]), legacy), _four_metre_road(), legacy)
    assert not set(plain) & {"lanes_ahead", "lanes_ahead_mask", "neighbours", "neighbours_mask"}
    assert "lanes_ahead" not in observation_features(legacy)


def test_neighbour_lookahead_puts_a_car_cutting_in_into_the_ego_lane_slot_before_it_crosses():
    # the cut-in of the test above: 3 m from the ego lane's centre, moving in at 1 m/s, 20 m ahead; the leader 50 m
    # ahead. Predicted 1.5 s on it is 1.5 m from the centre (inside the 2 m half-width): the ego lane's car ahead;
    # 0.9 s on, 2.1 m: still the right lane's
    snap = _ego_at(_snapshot(np.array([[[120.0, 1.0], [150.0, 4.0]]]), ObservationConfig(**LANES_ON)), 4.0)
    snap.agents[0, 0, 3:5] = 21.0, 1.0
    for look, slot, other in ((1.5, "ego_ahead", "right_ahead"), (0.9, "right_ahead", "ego_ahead")):
        cfg = ObservationConfig(neighbour_lookahead_s=look, **LANES_ON)
        obs = build_observation(snap, _four_metre_road(), cfg)
        nb, m = obs["neighbours"][0], obs["neighbours_mask"][0]
        assert nb[SLOT[slot]].tolist() == pytest.approx([20.0 - 4.5, 4.0], abs=1e-4)
        assert m[SLOT[other]] == (other == "ego_ahead")     # the leader 50 m ahead, or no right-lane car at all
        if other == "ego_ahead":
            assert nb[SLOT[other]].tolist() == pytest.approx([50.0 - 4.5, 0.0], abs=1e-4)
    # moving out of its lane away from the ego (-1 m/s) it stays where it is, whatever the lookahead
    snap.agents[0, 0, 4] = -1.0
    obs = build_observation(snap, _four_metre_road(), ObservationConfig(neighbour_lookahead_s=1.5, **LANES_ON))
    assert obs["neighbours_mask"][0, SLOT["right_ahead"]] and obs["neighbours"][0, SLOT["ego_ahead"], 0] == \
        pytest.approx(45.5, abs=1e-4)
    # the lookahead is part of the feature layout: a run trained with it is refused samples built without it
    units = [f["unit"] for f in observation_features(ObservationConfig(neighbour_lookahead_s=1.5, **LANES_ON))["neighbours"]]
    plain = [f["unit"] for f in observation_features(ObservationConfig(neighbour_lookahead_s=0.0, **LANES_ON))
             ["neighbours"]]
    assert all("1.5 s on" in u for u in units) and units != plain and not any("s on" in u for u in plain)
    with pytest.raises(ConfigError, match="neighbour_lookahead_s"):
        ObservationConfig(neighbour_lookahead_s=-1.0, **LANES_ON)
    with pytest.raises(ConfigError, match="neighbour_lookahead_s"):
        ObservationConfig(neighbours=False, neighbour_lookahead_s=1.0)
