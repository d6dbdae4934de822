"""``RoadGeometry.project`` of one point (the closed loop's ego, B = 1): the operations of the many-point path,
on Python floats where they run over a small road's segments and lanes, so that one point costs few numpy calls
and gets the very bytes its row of a many-point call gets.

IEEE arithmetic (+, -, *, /, sqrt) gives the same double on a Python float as in a numpy loop; Python's ``min`` /
``max`` of two keep the first of equals as ``np.minimum`` / ``np.maximum`` do; the cosines stay ``np.cos`` calls.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from drivebet.road import RoadGeometry

SCALAR_LIMIT = 64  # segments up to which a road without a grid projects one point on Python floats
KEY_SPAN = 1e7  # m: longer than any lane, so (lane, arc) search keys of different lanes never mix (``along``)


def scalar_table(geom: RoadGeometry) -> list[list[tuple[float, ...]]] | None:
    """Per lane, its segments (start x, y, unit x, y, length, arc at the start, heading) as Python floats; None
    on a road with a grid or more than ``SCALAR_LIMIT`` segments (there one point takes the many-point path)."""
    if geom._grid is not None or len(geom._len) > SCALAR_LIMIT:
        return None
    columns = (geom._ax, geom._ay, geom._ux, geom._uy, geom._len, geom._s0, geom._heading)
    return [list(zip(*(c[f:f + n].tolist() for c in columns), strict=True))
            for f, n in zip(geom._first.tolist(), geom._nseg.tolist(), strict=True)]


def lane_lists(geom: RoadGeometry) -> tuple[list[float], list[float], list[int]]:
    """Per lane of ``geom`` as Python numbers: the arc up to which it overlaps a point, its width and its lane id; built
    on first use and kept on the geometry (its lanes are fixed at its construction), so never another road's."""
    lists = geom.__dict__.get("_lane_lists")
    if lists is None:
        lists = geom._lane_lists = (geom._lane_end.tolist(), geom.widths.tolist(), geom.lane_ids.tolist())
    return lists


def project_point(geom: RoadGeometry, xy: np.ndarray, yaw: np.ndarray | None) -> dict[str, np.ndarray]:
    """``geom.project`` of one point xy (1, 2), yaw (1,) or None: on Python floats (``scalar_table``), else the
    many-point lane assignment with the carriageway of ``carriageway_point``."""
    if geom._table is None:
        out, near, cand = geom._assigned(xy, yaw)
        return {**out, **carriageway_point(geom, near.lane, near.lateral, cand, int(out["lane"][0]))}
    x, y = float(xy[0, 0]), float(xy[0, 1])
    dist, lateral, s, heading = [], [], [], []
    for lane in geom._table:        # ``_nearest_pairs``: every segment of the lane, its first nearest
        best = near = None
        for ax, ay, ux, uy, length, s0, h in lane:
            rx, ry = x - ax, y - ay
            t = rx * ux + ry * uy
            tc = 0.0 if 0.0 > t else t              # min(max(t, 0.0), length): the first of equals
            tc = length if length < tc else tc
            px, py = rx - tc * ux, ry - tc * uy
            d2 = px * px + py * py
            if near is None or d2 < best:
                best, near = d2, (ux * ry - uy * rx, s0 + t, h)
        dist.append(math.sqrt(best))
        lateral.append(near[0])
        s.append(near[1])
        heading.append(near[2])
    ends, widths, lane_ids = lane_lists(geom)
    within = [d <= geom.reach for d in dist]            # ``_assign`` on the point's one run of entries
    if not any(within):
        within = [True] * len(dist)
    overlap = [w and si >= -1e-6 and si <= e for w, si, e in zip(within, s, ends, strict=True)]
    if yaw is None:
        score = [d + 1e6 * (not o) + 1e8 * (not w) for d, o, w in zip(dist, overlap, within, strict=True)]
        ref = heading[score.index(min(score))]
    else:
        ref = float(np.asarray(yaw, dtype=np.float64).reshape(-1)[0])
    aligned = (np.cos(np.array(heading) - ref) > geom.align_cos).tolist()
    score = [d + 1e6 * (not o) + 1e7 * (not al) + 1e8 * (not w)
             for d, o, al, w in zip(dist, overlap, aligned, within, strict=True)]
    a = score.index(min(score))
    cand = [o and al for o, al in zip(overlap, aligned, strict=True)]
    index, count, left, right = _carriageway(geom, range(len(dist)), lateral, cand, a, widths)
    f = np.array([lateral[a], s[a], heading[a], widths[a], left, right])    # one array each of floats and ints,
    i = np.array([a, lane_ids[a], index, count], np.int64)                   # the (1,) outputs its slices
    return {"lane": i[0:1], "lateral": f[0:1], "s": f[1:2], "heading": f[2:3], "overlaps": np.array([any(overlap)]),
            "lane_id": i[1:2], "width": f[3:4], "lane_index": i[2:3], "n_lanes": i[3:4], "dist_left_edge": f[4:5],
            "dist_right_edge": f[5:6]}


def carriageway_point(geom: RoadGeometry, lanes: np.ndarray, lateral: np.ndarray, cand: np.ndarray, a: int
                      ) -> dict[str, np.ndarray]:
    """``geom._carriageway`` of one point assigned to lane ``a``, whose entries are ``lanes`` (G,) with ``lateral``
    and ``cand`` (G,): the same sort, spacings and runs as Python scalars over the L lanes."""
    index, count, left, right = _carriageway(geom, lanes.tolist(), lateral.tolist(), cand.tolist(), a,
                                             lane_lists(geom)[1])
    return {"lane_index": np.array([index], np.int64), "n_lanes": np.array([count], np.int64),
            "dist_left_edge": np.array([left]), "dist_right_edge": np.array([right])}


def _carriageway(geom: RoadGeometry, lanes, lateral: list[float], cand: list[bool], a: int, widths: list[float]
                 ) -> tuple[int, int, float, float]:
    """``carriageway_point`` on Python lists (``widths``: every lane's): lane index, lane count, left and right edge
    distance."""
    L = len(widths)
    lat, valid = [0.0] * L, [False] * L
    for i, x, c in zip(lanes, lateral, cand, strict=True):
        lat[i], valid[i] = x, c
    valid[a] = True
    order = sorted(range(L), key=lambda i: lat[i] if valid[i] else math.inf)   # stable, as argsort's
    v, w, ok = [lat[i] for i in order], [widths[i] for i in order], [valid[i] for i in order]
    group, cluster = [0] * L, [1] * L
    for i in range(1, L):
        spacing = (v[i] - v[i - 1]) / (0.5 * (w[i] + w[i - 1])) if ok[i] else math.inf
        group[i] = group[i - 1] + (spacing > geom.gap_factor)
        cluster[i] = cluster[i - 1] + (spacing >= 0.5)
    pos_a = order.index(a)
    mine = [i for i in range(L) if ok[i] and group[i] == group[pos_a]]
    c_max, c_min = cluster[mine[-1]], cluster[mine[0]]      # cluster never falls along the order
    return (c_max - cluster[pos_a], c_max - c_min + 1, max([0.5 * w[i] - v[i] for i in mine]),
            max([0.5 * w[i] + v[i] for i in mine]))


def along_tail(geom: RoadGeometry, lane: np.ndarray, s: np.ndarray) -> dict[str, np.ndarray]:
    """``geom.along``'s points at arc ``s`` (M,) on lanes ``lane`` (M,) once the links are walked: the segment of
    each (``seg``), its point (extrapolated past a lane end without a link) and whether it lies on the lane."""
    first = geom._first[lane]
    j = first + np.minimum(np.maximum(geom._seg_key.searchsorted(lane * KEY_SPAN + s, side="right") - 1 - first,
                                      0), geom._nseg[lane] - 1)
    d = s - geom._s0[j]
    xy = np.empty((len(s), 2))
    xy[:, 0], xy[:, 1] = geom._ax[j] + geom._ux[j] * d, geom._ay[j] + geom._uy[j] * d
    valid = (s >= -1e-6) & (s <= geom._lane_end[lane])
    return {"xy": xy, "heading": geom._heading[j], "width": geom.widths[lane], "lane": lane, "s": s,
            "valid": valid, "seg": j}


def along_lane(geom: RoadGeometry, a: int, s: np.ndarray) -> dict[str, np.ndarray]:
    """``geom.along(full(M, a), s)`` of points at ascending arcs ``s`` (M,) m along one lane position ``a`` (a lane
    chain, the closed loop's B = 1): the same hops, each point's the same subtractions, walked as slices - the
    points past a lane's end are a suffix, those before its start a prefix - and on one lane its scalars."""
    s = np.array(s, dtype=np.float64)
    M = len(s)
    length, succ, pred = geom.lane_len, geom.successor, geom.predecessor
    pieces = []                     # (start, stop, lane) after the hops
    cur, start = a, 0               # forward: the suffix past the lane's end goes on to its successor
    while succ[cur] >= 0:
        k = start + int(s[start:].searchsorted(length[cur], side="right"))
        if k == M:
            break
        s[k:] -= length[cur]
        pieces.append((start, k, cur))
        start, cur = k, int(succ[cur])
    pieces.append((start, M, cur))
    start, stop, cur = pieces[0]    # backward: the prefix before lane a's start goes back to its predecessor
    while pred[cur] >= 0:
        k = int(s[:stop].searchsorted(0.0, side="left"))
        if k == 0:
            break
        prev = int(pred[cur])
        s[:k] += length[prev]
        pieces[0] = (k, stop, cur)
        pieces.insert(0, (0, k, prev))
        stop, cur = k, prev
    if len(pieces) > 1:
        lane = np.empty(M, np.int64)
        for i, j, ln in pieces:
            lane[i:j] = ln
        return along_tail(geom, lane, s)
    first, n = int(geom._first[a]), int(geom._nseg[a])
    j = first if n == 1 else first + np.minimum(np.maximum(
        geom._seg_key.searchsorted(a * KEY_SPAN + s, side="right") - 1 - first, 0), n - 1)
    d = s - geom._s0[j]
    xy = np.empty((M, 2))
    xy[:, 0], xy[:, 1] = geom._ax[j] + geom._ux[j] * d, geom._ay[j] + geom._uy[j] * d
    heading = _filled(M, geom._heading[j], np.float64) if n == 1 else geom._heading[j]
    return {"xy": xy, "heading": heading, "width": _filled(M, geom.widths[a], np.float64),
            "lane": _filled(M, a, np.int64), "s": s, "valid": (s >= -1e-6) & (s <= geom._lane_end[a]),
            "seg": _filled(M, j, np.int64) if n == 1 else j}


def _filled(n: int, value, dtype: type) -> np.ndarray:
    """``np.full(n, value, dtype)`` at half its cost (a chain on one lane segment: its constant columns)."""
    out = np.empty(n, dtype)
    out.fill(value)
    return out
