"""The closed loop's one-sample paths of the observation builder (issue 24: ``road_point.along_lane``,
``road_abreast.chain_abreast`` with its per-road table of candidates, ``lane_features._neighbours_one`` /
``_place_one``, ``perception._perceived_one``, ``observation._ego_arrays_one``, ``HighwayWorld.agents``) give the bytes
of the general paths: each against the same function on a batch of two copies (the batched code) or against the
general function it stands in for, on live highway-env states and on hand-made roads, chains and scenes (links, loops,
lanes ending, points on the chain's points and past its ends, agents hidden by the mask or out of range); the per-road
tables belong to their road (a table built for another road gives other lanes)."""

from __future__ import annotations

import numpy as np
import pytest

from drivebet.ego_frame import EgoFrame
from drivebet.lane_features import (
    LaneChain,
    _place_on_chain,
    _place_one,
    _slots,
    ego_lane_chain,
    lanes_ahead,
    neighbours,
)
from drivebet.observation import ObservationConfig, WorldSnapshot, _ego_arrays, build_observation
from drivebet.perception import perceived_objects
from drivebet.road import RoadGeometry
from drivebet.road_abreast import beside_table, chain_abreast
from drivebet.road_point import along_lane
from drivebet.scenelog import Lane, Road


def _live(env_id: str, states: int = 10):
    """(snapshot, geometry, ``agents()``, the recorder's full ``vehicle_rows`` of the same agents) of live states."""
    from data_tools.highway.convert import vehicle_rows
    from eval.bench.latency import live_states
    from eval.closed_loop.world import snapshot

    out = []
    for world, track in live_states(ObservationConfig(), env_id=env_id, states=states):
        rows = vehicle_rows(world.others() + world.statics(), world.lane_id_of)
        out.append((snapshot(world, track), world.geometry, world.agents(), rows))
    return out


def _twice(snap: WorldSnapshot) -> WorldSnapshot:
    return WorldSnapshot(*(np.concatenate([a, a]) for a in (snap.ego_track, snap.ego_track_mask, snap.ego_size,
                                                            snap.agents, snap.agents_type, snap.agents_mask)))


def _same(one, many) -> None:
    """``one`` (arrays of B = 1) are row 0 of ``many`` (B = 2), byte for byte."""
    for a, b in zip(one, many, strict=True):
        assert a.dtype == b.dtype and a.shape == b[:1].shape and a.tobytes() == b[:1].tobytes()


@pytest.mark.parametrize("env_id", ["highway-fast-v0", "merge-v0", "drivebet-lane-drop-v0"])
def test_one_sample_parts_equal_the_batched_parts_on_live_states(env_id):
    from eval.closed_loop.world import AGENT_COLUMNS

    cfg = ObservationConfig(lane_ends=True, neighbour_lateral=True)
    fast = 0
    for snap, geom, (boxes, types), rows in _live(env_id):
        # agents(): the recorder's full conversion, its boxes and types
        assert boxes.tobytes() == np.stack([rows[k] for k in AGENT_COLUMNS], axis=1).tobytes()
        assert types.tobytes() == rows["agent_type"].tobytes() and boxes.flags.c_contiguous
        two = _twice(snap)
        pose1, pose2 = snap.ego_track[:, -1, :3], two.ego_track[:, -1, :3]
        f1, f2 = EgoFrame(pose1), EgoFrame(pose2)
        lane1, lane2 = geom.project(pose1[:, :2], pose1[:, 2]), geom.project(pose2[:, :2], pose2[:, 2])
        e1, e2 = _ego_arrays(snap, f1, lane1, cfg), _ego_arrays(two, f2, lane2, cfg)
        _same([e1[k] for k in sorted(e1)], [e2[k] for k in sorted(e2)])
        o1, o2 = perceived_objects(snap, f1, snap.ego_track[:, -1, 3], cfg), perceived_objects(
            two, f2, two.ego_track[:, -1, 3], cfg)
        _same(o1, o2)
        c1, c2 = ego_lane_chain(geom, lane1, f1, cfg), ego_lane_chain(geom, lane2, f2, cfg)
        _same([c1.xy, c1.heading, c1.width, c1.valid, c1.seg, c1.x, c1.y],
              [c2.xy, c2.heading, c2.width, c2.valid, c2.seg, c2.x, c2.y])
        fast += bool(c1.valid[0, c1.j0 + 1:c1.j0 + 1 + cfg.lanes_ahead_points].all())
        _same(lanes_ahead(geom, c1, f1, cfg.lanes_ahead_points), lanes_ahead(geom, c2, f2, cfg.lanes_ahead_points))
        args = (snap.ego_size[:, 0], snap.ego_track[:, -1, 3], geom.align_cos, True, 1.5)
        _same(neighbours(c1, o1[0], o1[1], f1, *args),
              neighbours(c2, o2[0], o2[1], f2, two.ego_size[:, 0], two.ego_track[:, -1, 3], geom.align_cos, True, 1.5))
        # the one-sample neighbours against the general placement and slots at B = 1 itself
        idx = o1[1].ravel().nonzero()[0]
        o, b = o1[0].reshape(-1, o1[0].shape[-1])[idx].T, np.zeros(len(idx), np.int64)
        placed = (c1, o, idx, *_place_on_chain(c1, o[0], o[1], b, f1.yaw))
        for lateral, ahead in ((False, 0.0), (True, 1.5), (False, 1.5)):
            one = neighbours(c1, o1[0], o1[1], f1, *args[:3], lateral, ahead)
            _same(one, _slots(placed, b, o1[1].shape[1], f1, *args[:3], lateral, ahead))
    if env_id != "drivebet-lane-drop-v0":   # there the ego's lane ends within the points ahead: the general path
        assert fast >= 3                    # elsewhere the chain's own path ran


def _linked_road() -> Road:
    """a -> b -> c along x (b curved a little), a lane beside b that ends, a lane the other way, and a ring of twelve
    lanes each leading to the next (a loop)."""
    bend = np.stack([np.linspace(100.0, 300.0, 21), 0.002 * (np.linspace(0.0, 200.0, 21) ** 1.5)], axis=1)
    lanes = [Lane(0, np.array([[0.0, 0.0], [100.0, 0.0]]), 4.0), Lane(1, bend, 4.0),
             Lane(2, np.array([bend[-1], bend[-1] + [250.0, 0.0]]), 4.0),
             Lane(3, bend[:12] + [0.0, 4.0], 4.0), Lane(4, np.array([[550.0, -12.0], [0.0, -12.0]]), 3.5)]
    th = np.arange(12) * np.pi / 6
    ring = np.stack([60.0 * np.cos(th), 200.0 + 60.0 * np.sin(th)], axis=1)
    lanes += [Lane(5 + i, np.array([ring[i], ring[(i + 1) % 12]]), 3.5) for i in range(12)]
    return Road(lanes)


def test_along_one_lane_walks_the_links_as_along_does():
    geom = RoadGeometry(_linked_road())
    assert (geom.successor[:3] == [1, 2, -1]).all() and (geom.successor[5:] == 5 + (np.arange(1, 13) % 12)).all()
    rng = np.random.default_rng(0)
    for a in range(len(geom.lane_len)):
        for lo, step, n in ((-700.0, 10.0, 150), (-5.0, 1e-3, 20), (0.0, 10.0, 1)):
            s = np.sort(rng.uniform(lo, lo + step * n, n)) if step != 10.0 else lo + step * np.arange(n)
            one, many = along_lane(geom, a, s), geom.along(np.full(len(s), a), s)
            assert list(one) == list(many)
            for k in one:
                assert one[k].dtype == many[k].dtype and one[k].tobytes() == many[k].tobytes(), (a, lo, k)


@pytest.mark.parametrize("cell", [10.0, None])
def test_chain_abreast_equals_abreast_on_roads_of_one_and_many_segments(cell):
    rng = np.random.default_rng(1)
    for road in (_linked_road(), Road([Lane(i, np.array([[0.0, 3.5 * i], [900.0, 3.5 * i]]), 3.5) for i in range(4)])):
        geom = RoadGeometry(road, cell=cell)
        for a in range(len(geom.lane_len)):
            w = along_lane(geom, a, np.sort(rng.uniform(0.0, geom.lane_len[a], 30)))
            assert w["valid"].all()
            x, y, valid = chain_abreast(geom, w["xy"], w["seg"])
            c, v = geom.abreast(np.concatenate([w["xy"], w["xy"]]), np.concatenate([w["heading"], w["heading"]]),
                                np.concatenate([w["width"], -w["width"]]))
            assert valid.tobytes() == v.tobytes() and x.tobytes() == c[:, 0].copy().tobytes()
            assert y.tobytes() == c[:, 1].copy().tobytes()


def test_the_beside_table_is_its_roads_own():
    # the same three lanes in the other order: lane 0 leftmost instead of rightmost, so each segment's lanes
    # beside swap sides; a table of the first road used on the second would find the lanes on the wrong side
    first = Road([Lane(i, np.array([[0.0, 4.0 * i], [500.0, 4.0 * i]]), 4.0) for i in range(3)])
    second = Road([Lane(i, np.array([[0.0, -4.0 * i], [500.0, -4.0 * i]]), 4.0) for i in range(3)])
    g1, g2 = RoadGeometry(first), RoadGeometry(second)
    w1, w2 = (along_lane(g, 0, np.arange(10.0, 210.0, 10.0)) for g in (g1, g2))
    _, _, v1 = chain_abreast(g1, w1["xy"], w1["seg"])
    _, _, v2 = chain_abreast(g2, w2["xy"], w2["seg"])
    assert v1[:20].all() and not v1[20:].any() and v2[20:].all() and not v2[:20].any()   # left of 0 / right of 0
    assert beside_table(g1) is beside_table(g1) and beside_table(g2) is not beside_table(g1)
    g2._beside_table = beside_table(g1)           # what a cache keyed on anything but the road would give
    _, _, wrong = chain_abreast(g2, w2["xy"], w2["seg"])
    assert wrong.tobytes() != v2.tobytes()


def test_one_sample_without_agents_or_history_equals_the_batched_build():
    road = Road([Lane(i, np.array([[0.0, 4.0 * i], [800.0, 4.0 * i]]), 4.0) for i in range(2)])
    cfg = ObservationConfig(lane_ends=True, neighbour_lateral=True)
    track = np.zeros((1, cfg.track_len, 4))
    track[0, :, 0], track[0, :, 3] = 100.0 + np.arange(cfg.track_len), 10.0
    mask = np.zeros((1, cfg.track_len), bool)
    mask[0, -3:] = True                                                       # a track just started
    for n in (0, 3):
        agents = np.zeros((1, n, 7))
        agents[0, :, 0], agents[0, :, 1], agents[0, :, 5:] = 130.0 + 20.0 * np.arange(n), 4.0, (4.5, 1.9)
        snap = WorldSnapshot(track, mask, np.array([[4.5, 1.9]]), agents, np.ones((1, n), np.int8),
                             np.ones((1, n), bool))
        one, many = build_observation(snap, RoadGeometry(road), cfg), build_observation(_twice(snap), road, cfg)
        assert sorted(one) == sorted(many)
        _same([one[k] for k in sorted(one)], [many[k] for k in sorted(many)])


def _chain(rng: np.random.Generator, J: int, yaw: float) -> LaneChain:
    """A one-sample chain of J points about 10 m apart in the ego frame, curving, one pair of repeated points."""
    heading = np.cumsum(rng.normal(0.0, 0.2, J))
    x, y = np.cumsum(10.0 * np.cos(heading)) - 50.0, np.cumsum(10.0 * np.sin(heading))
    if J > 4:
        x[3], y[3] = x[2], y[2]                                                 # a segment of length 0
    width = rng.uniform(3.0, 4.0, J)
    return LaneChain(10.0 * np.arange(-2, J - 2), 2, np.zeros((1, J, 2)), (heading + yaw)[None], width[None],
                     np.ones((1, J), bool), np.zeros((1, J), np.int64), x[None], y[None])


def test_place_one_equals_the_general_placement_on_chain_points_ends_and_ties():
    rng = np.random.default_rng(3)
    for J in (2, 3, 12, 31):
        for yaw in (0.0, -0.0, 0.7, -3.1):
            chain = _chain(rng, J, yaw)
            cx, cy = chain.x[0], chain.y[0]
            mid_x, mid_y = 0.5 * (cx[1:] + cx[:-1]), 0.5 * (cy[1:] + cy[:-1])
            x = np.concatenate([cx, mid_x, cx + rng.normal(0.0, 3.0, J), [cx[0] - 40.0, cx[-1] + 40.0, 0.0],
                                rng.uniform(cx.min() - 30.0, cx.max() + 30.0, 40)])
            y = np.concatenate([cy, mid_y, cy + rng.normal(0.0, 3.0, J), [cy[0], cy[-1], 0.0],
                                rng.uniform(-10.0, 10.0, 40)])
            s, lat, w, hd = _place_one(chain, x, y, yaw)
            ref = _place_on_chain(chain, x, y, np.zeros(len(x), np.int64), np.array([yaw]))
            for got, want in zip((s, lat, w, np.cos(hd), np.sin(hd)), ref, strict=True):
                assert np.array(got).tobytes() == want.tobytes(), (J, yaw)
    s, lat, w, hd = _place_one(chain, x[:0], y[:0], 0.0)
    assert s == lat == w == hd == []


def test_one_sample_perception_equals_the_batched_with_masked_far_and_few_agents():
    rng = np.random.default_rng(4)
    cfg = ObservationConfig(max_objects=5, perception_range=60.0)
    track = np.zeros((1, cfg.track_len, 4))
    track[0, :, 0], track[0, :, 2], track[0, :, 3] = 100.0 + np.arange(cfg.track_len), 0.3, 12.0
    for n in (0, 2, 5, 12):
        agents = np.zeros((1, n, 7))
        agents[0, :, 0:2] = track[0, -1, 0:2] + rng.uniform(-90.0, 90.0, (n, 2))   # some beyond the range
        agents[0, :, 2:5] = rng.uniform(-3.0, 3.0, (n, 3))
        agents[0, :, 5:] = (4.5, 1.9)
        agents[0, :2, 0:2] = track[0, -1, 0:2] + (5.0, 0.0)                    # two at the same distance
        present = rng.random((1, n)) < 0.7                                      # some hidden by the mask
        snap = WorldSnapshot(track, np.ones((1, cfg.track_len), bool), np.array([[4.5, 1.9]]), agents,
                             rng.integers(0, 3, (1, n)).astype(np.int8), present)
        f1, f2 = EgoFrame(track[:, -1, :3]), EgoFrame(_twice(snap).ego_track[:, -1, :3])
        one = perceived_objects(snap, f1, track[:, -1, 3], cfg)
        _same(one, perceived_objects(_twice(snap), f2, _twice(snap).ego_track[:, -1, 3], cfg))
        assert one[1].sum() == min(5, ((np.hypot(*(agents[0, :, :2] - track[0, -1, :2]).T) <= 60.0) & present[0]).sum())
