"""The flat (point, segment) pair machinery of drivebet.road against straightforward loops."""

import numpy as np

from drivebet.road import RoadGeometry
from drivebet.road_search import Buckets, run_argmin, run_starts
from drivebet.scenelog import Lane, Road


def _curved_road() -> Road:
    """3 concentric quarter circles (R = 500, 496.5, 493 m; 119 segments each) and a straight lane
    crossing them: 358 segments, so the geometry is bucketed."""
    th = np.linspace(0.0, np.pi / 2, 120)
    lanes = [Lane(i, np.stack([(500 - 3.5 * i) * np.sin(th), 500 - (500 - 3.5 * i) * np.cos(th)], axis=1), 3.5)
             for i in range(3)]
    return Road(lanes + [Lane(7, np.array([[100.0, -30.0], [400.0, 20.0]]), 3.5)])


def _points(road: Road, n: int, spread: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    pts = np.concatenate([ln.centerline for ln in road.lanes])
    return pts[rng.integers(0, len(pts), n)] + rng.normal(0.0, spread, (n, 2))


def test_run_starts_and_run_argmin_match_a_loop():
    key = np.array([3, 3, 3, 1, 1, 7, 2, 2, 2, 2])
    v = np.array([5.0, 2.0, 2.0, 9.0, -1.0, 4.0, 0.5, 0.25, 0.25, 3.0])
    starts = run_starts(key)
    assert starts.tolist() == [0, 3, 5, 6]
    # first minimum of each run: ties go to the earlier entry, as np.argmin does row by row
    assert run_argmin(v, starts).tolist() == [1, 4, 5, 7]
    rng = np.random.default_rng(1)
    key = np.sort(rng.integers(0, 300, 2000))
    v = rng.integers(0, 4, 2000).astype(float)          # many ties
    starts = run_starts(key)
    ref = [s + int(np.argmin(v[s:e])) for s, e in zip(starts, [*starts[1:], len(v)], strict=True)]
    assert run_argmin(v, starts).tolist() == ref
    assert run_argmin(v[:0], run_starts(key[:0])).tolist() == []


def test_buckets_hold_the_cells_each_segment_box_reaches():
    g = RoadGeometry(_curved_road())
    size, reach = 20.0, 30.0
    end = np.stack([g._ax + g._ux * g._len, g._ay + g._uy * g._len], -1)
    start = np.stack([g._ax, g._ay], -1)
    lo, hi = np.minimum(start, end), np.maximum(start, end)
    b = Buckets.grid(lo, hi, size, reach)
    ref: dict[tuple[int, int], list[int]] = {}
    for k in range(len(lo)):
        c0, c1 = np.floor((lo[k] - reach) / size).astype(int), np.floor((hi[k] + reach) / size).astype(int)
        for cx in range(c0[0], c1[0] + 1):
            for cy in range(c0[1], c1[1] + 1):
                ref.setdefault((cx, cy), []).append(k)
    assert int((b.index >= 0).sum()) == len(ref)
    for (cx, cy), segs in ref.items():
        c = b.index[cx - b.origin[0], cy - b.origin[1]]
        assert b.seg[b.ptr[c]:b.ptr[c + 1]].tolist() == segs
    # every segment within reach of a point is in its bucket
    xy = _points(_curved_road(), 400, 8.0)
    bucket = b.of(xy)
    for i in range(len(xy)):
        rx, ry = xy[i, 0] - g._ax, xy[i, 1] - g._ay
        t = np.clip(rx * g._ux + ry * g._uy, 0.0, g._len)
        close = np.flatnonzero(np.hypot(rx - t * g._ux, ry - t * g._uy) <= reach)
        assert set(close) <= set(b.seg[b.ptr[bucket[i]]:b.ptr[bucket[i] + 1]])
    assert b.of(np.array([[1e5, 1e5]])).tolist() == [-1]


def _nearest_loop(g: RoadGeometry, p: np.ndarray, lane: int) -> tuple[float, float, float, float]:
    """dist, lateral, s, heading of ``lane``'s nearest segment to point p, one segment at a time."""
    best = None
    for j in np.flatnonzero(g._lane == lane):
        rx, ry = p[0] - g._ax[j], p[1] - g._ay[j]
        t = rx * g._ux[j] + ry * g._uy[j]
        tc = min(max(t, 0.0), g._len[j])
        px, py = rx - tc * g._ux[j], ry - tc * g._uy[j]
        d2 = px * px + py * py
        if best is None or d2 < best[0]:
            best = (d2, g._ux[j] * ry - g._uy[j] * rx, g._s0[j] + t, g._heading[j])
    return float(np.sqrt(best[0])), float(best[1]), float(best[2]), float(best[3])


def test_nearest_segment_of_each_lane_matches_a_loop_bit_for_bit():
    road = _curved_road()
    g = RoadGeometry(road)
    xy = _points(road, 300, 3.0, seed=2)
    near = g._nearest(xy, g._every)
    assert near.point.tolist() == np.repeat(np.arange(300), 4).tolist()
    assert near.lane.tolist() == np.tile(np.arange(4), 300).tolist()
    for k in range(len(near.point)):
        got = (near.dist[k], near.lateral[k], near.s[k], near.heading[k])
        assert got == _nearest_loop(g, xy[near.point[k]], near.lane[k])
    # the grid buckets give the same entries for the lanes they hold
    grid = g._nearest(xy, g._grid)
    full = {(p, ln): k for k, (p, ln) in enumerate(zip(near.point, near.lane, strict=True))}
    k = np.array([full[(p, ln)] for p, ln in zip(grid.point, grid.lane, strict=True)])
    for f in ("dist", "lateral", "s", "heading"):
        assert np.array_equal(getattr(grid, f), getattr(near, f)[k])
    # ``within`` keeps exactly the lanes with a segment that close
    w = g._nearest(xy, g._every, within=g._half2)
    assert np.array_equal(w.dist, near.dist[near.dist < 1.75 * (1 + 1e-9)])


def test_abreast_matches_a_loop_over_lanes():
    road = _curved_road()
    g = RoadGeometry(road)
    rng = np.random.default_rng(3)
    on = g.along(rng.integers(0, 3, 500), rng.uniform(-20.0, 800.0, 500))
    offset = 3.5 * rng.choice([-1.0, 1.0, 0.6], 500)
    centre, valid = g.abreast(on["xy"], on["heading"], offset)
    for i in range(500):
        q = on["xy"][i] + offset[i] * np.array([-np.sin(on["heading"][i]), np.cos(on["heading"][i])])
        best = None
        for lane in range(4):
            d, lat, s, h = _nearest_loop(g, q, lane)
            inside = (d < 0.5 * g.widths[lane] and -1e-6 <= s <= g.lane_len[lane] + 1e-6
                      and np.cos(h - on["heading"][i]) > g.align_cos)
            if inside and (best is None or abs(lat) < abs(best[0])):
                best = (lat, h)
        assert valid[i] == (best is not None)
        if best is not None:
            assert centre[i].tolist() == (q - best[0] * np.array([-np.sin(best[1]), np.cos(best[1])])).tolist()
    assert 0.2 < valid.mean() < 0.9


def test_lane_of_is_the_projection_without_the_carriageway():
    road = _curved_road()
    g = RoadGeometry(road)
    xy = _points(road, 2000, 5.0, seed=4)
    xy[:20] += 5000.0                                  # far from every lane: every segment is tested
    yaw = g.project(xy)["heading"]
    full, lane = g.project(xy, yaw), g.lane_of(xy, yaw)
    assert set(full) - set(lane) == {"lane_index", "n_lanes", "dist_left_edge", "dist_right_edge"}
    for k, v in lane.items():
        assert np.array_equal(v, full[k]), k
    assert len(np.unique(full["lane"][:20])) >= 1 and len(np.unique(full["n_lanes"])) >= 2


def test_pruned_cells_keep_the_nearest_segment_of_each_lane_they_hold():
    road = _curved_road()
    g = RoadGeometry(road)
    end = np.stack([g._ax + g._ux * g._len, g._ay + g._uy * g._len], -1)
    start = np.stack([g._ax, g._ay], -1)
    full = Buckets.grid(np.minimum(start, end), np.maximum(start, end), 10.0, 30.0)
    assert len(g._grid.seg) < 0.8 * len(full.seg)                       # pruning leaves out many segments
    xy = _points(road, 300, 6.0, seed=6)
    bucket, cell = g._grid.of(xy), full.of(xy)
    close = 0
    for i in range(len(xy)):
        kept = g._grid.seg[g._grid.ptr[bucket[i]]:g._grid.ptr[bucket[i] + 1]]
        every = full.seg[full.ptr[cell[i]]:full.ptr[cell[i] + 1]]
        rx, ry = xy[i, 0] - g._ax, xy[i, 1] - g._ay
        t = np.clip(rx * g._ux + ry * g._uy, 0.0, g._len)
        d = np.hypot(rx - t * g._ux, ry - t * g._uy)
        assert set(np.unique(g._lane[kept])) == set(np.unique(g._lane[every]))
        for lane in np.unique(g._lane[every]):
            mine = every[g._lane[every] == lane]
            assert mine[np.argmin(d[mine])] in kept                        # the lane's nearest in the cell
            nearest = np.flatnonzero(g._lane == lane)[np.argmin(d[g._lane == lane])]
            if d[nearest] <= 30.0:                                          # within reach: the nearest of all
                close += 1
                assert nearest in kept
    assert close > 300
