"""The one-anchor paths of the observation builder (issue 24: B = 1 fast paths of ``RoadGeometry.project``,
``EgoFrame``, ``lane_features`` and ``perception``) give the bytes the batched paths give: live highway-env states
built one at a time against the same states built as one batch (the sample builder's way), under configs that
switch every optional part on, and ``project`` of one point against the same point inside a many-point call on
roads of 5 and 48 segments (``drivebet.road_point``'s Python floats) and of 358, bucketed and not."""

from __future__ import annotations

import numpy as np
import pytest

from drivebet.observation import ObservationConfig, WorldSnapshot, build_observation
from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road

CONFIGS = [
    {},
    {"lane_ends": True, "neighbour_lateral": True, "occlusion": True, "max_objects": 8},
    {"lane_ends": True, "neighbour_lookahead_s": 0.0, "lanes_ahead_step": 4.0, "lanes_ahead_points": 30,
     "perception_range": 60.0},
    {"lanes_ahead": False, "neighbours": False, "neighbour_lookahead_s": 0.0, "occlusion": True},
]


def _live(env_id: str, states: int) -> tuple[list[WorldSnapshot], RoadGeometry]:
    from eval.bench.latency import live_states
    from eval.closed_loop.world import snapshot

    snaps, geom = [], None
    for world, track in live_states(ObservationConfig(), env_id=env_id, states=states):
        snaps.append(snapshot(world, track))
        geom = world.geometry
    return snaps, geom


def _stack(snaps: list[WorldSnapshot]) -> WorldSnapshot:
    """One batch of one-anchor snapshots, their agents padded (mask False) to the largest count."""
    n = max(s.agents.shape[1] for s in snaps)

    def pad(a: np.ndarray) -> np.ndarray:
        out = np.zeros((1, n, *a.shape[2:]), a.dtype)
        out[:, :a.shape[1]] = a
        return out

    return WorldSnapshot(*(np.concatenate(x) for x in zip(*[
        (s.ego_track, s.ego_track_mask, s.ego_size, pad(s.agents), pad(s.agents_type), pad(s.agents_mask))
        for s in snaps], strict=True)))


@pytest.mark.parametrize("env_id", ["highway-fast-v0", "merge-v0", "drivebet-lane-drop-v0"])
def test_one_anchor_builds_equal_the_rows_of_a_batched_build(env_id):
    snaps, geom = _live(env_id, 12)
    assert len(snaps) >= 5
    batch = _stack(snaps)
    for kw in CONFIGS:
        cfg = ObservationConfig(**kw)
        many = build_observation(batch, RoadGeometry(geom.road), cfg)
        for i, snap in enumerate(snaps):
            one = build_observation(snap, geom, cfg)
            assert sorted(one) == sorted(many)
            for k, v in one.items():
                assert v.dtype == many[k].dtype and v.flags.c_contiguous, (kw, i, k)
                assert v.tobytes() == many[k][i:i + 1].tobytes(), (kw, i, k)


def _roads() -> dict[str, Road]:
    straight = [Lane(i, np.array([[0.0, 4.0 * i], [300.0, 4.0 * i], [600.0, 4.0 * i + 0.5]]), 4.0) for i in range(3)]
    straight.append(Lane(9, np.array([[600.0, 0.5], [0.0, 0.5]]) + [0.0, -14.0], 3.5))      # the other way
    straight.append(Lane(5, np.array([[300.0, 12.0], [400.0, 12.0]]), 4.0))              # a lane beside, ending
    th = np.linspace(0.0, np.pi / 2, 13)
    arcs = [Lane(i, np.stack([(200 - 3.5 * i) * np.sin(th), 200 - (200 - 3.5 * i) * np.cos(th)], axis=1), 3.5)
            for i in range(4)]
    th = np.linspace(0.0, np.pi / 2, 120)
    curved = [Lane(i, np.stack([(500 - 3.5 * i) * np.sin(th), 500 - (500 - 3.5 * i) * np.cos(th)], axis=1), 3.5)
              for i in range(3)] + [Lane(7, np.array([[100.0, -30.0], [400.0, 20.0]]), 3.5)]
    return {"small": Road(straight), "arcs": Road(arcs), "bucketed": Road(curved), "unbucketed": Road(curved)}


@pytest.mark.parametrize("kind", ["small", "arcs", "bucketed", "unbucketed"])
def test_project_of_one_point_equals_its_row_of_many(kind):
    geom = RoadGeometry(_roads()[kind], cell=None if kind == "unbucketed" else 10.0)
    # Python floats on roads of few segments, the many-point assignment elsewhere (with or without a grid)
    assert (geom._table is not None, geom._grid is not None) == {"small": (True, False), "arcs": (True, False),
                                                                 "bucketed": (False, True),
                                                                 "unbucketed": (False, False)}[kind]
    rng = np.random.default_rng(3)
    pts = np.concatenate([ln.centerline for ln in geom.road.lanes])
    xy = np.concatenate([pts[rng.integers(0, len(pts), 300)] + rng.normal(0.0, 4.0, (300, 2)),
                         rng.uniform(pts.min(0) - 80.0, pts.max(0) + 80.0, (100, 2)),       # off the road, far off
                         np.round(pts[rng.integers(0, len(pts), 50)])])                    # ties
    yaw = rng.uniform(-np.pi, np.pi, len(xy))
    for y in (yaw, None):
        many = geom.project(xy, y)
        for i in range(len(xy)):
            one = geom.project(xy[i:i + 1], None if y is None else y[i:i + 1])
            assert list(one) == list(many)
            for k, v in one.items():
                assert v.dtype == many[k].dtype and v.tobytes() == many[k][i:i + 1].tobytes(), (i, k)
