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


def scalar_table(geom: RoadGeometry) -> list[list[tuple[float, ...]]] | None:
    """Per lane, its segments (start x, y, unit x, y, length, arc at the start, heading) as Python floats; None
    on a road with a grid or more than ``SCALAR_LIMIT`` segments (there one point takes the many-point path)."""
    if geom._grid is not None or len(geom._len) > SCALAR_LIMIT:
        return None
    columns = (geom._ax, geom._ay, geom._ux, geom._uy, geom._len, geom._s0, geom._heading)
    return [list(zip(*(c[f:f + n].tolist() for c in columns), strict=True))
            for f, n in zip(geom._first.tolist(), geom._nseg.tolist(), strict=True)]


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
            tc = min(max(t, 0.0), length)
            px, py = rx - tc * ux, ry - tc * uy
            d2 = px * px + py * py
            if near is None or d2 < best:
                best, near = d2, (ux * ry - uy * rx, s0 + t, h)
        dist.append(math.sqrt(best))
        lateral.append(near[0])
        s.append(near[1])
        heading.append(near[2])
    within = [d <= geom.reach for d in dist]            # ``_assign`` on the point's one run of entries
    if not any(within):
        within = [True] * len(dist)
    ends = geom._lane_end.tolist()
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
    pick = np.array([a], np.int64)
    out = {"lane": pick, "lateral": np.array([lateral[a]]), "s": np.array([s[a]]), "heading": np.array([heading[a]]),
           "overlaps": np.array([any(overlap)]), "lane_id": geom.lane_ids[pick], "width": geom.widths[pick]}
    cand = np.array([o and al for o, al in zip(overlap, aligned, strict=True)])
    return {**out, **carriageway_point(geom, np.arange(len(dist)), np.array(lateral), cand, a)}


def carriageway_point(geom: RoadGeometry, lanes: np.ndarray, lateral: np.ndarray, cand: np.ndarray, a: int
                      ) -> dict[str, np.ndarray]:
    """``geom._carriageway`` of one point assigned to lane ``a``, whose entries are ``lanes`` (G,) with ``lateral``
    and ``cand`` (G,): the same sort, spacings and runs as Python scalars over the L lanes."""
    L = len(geom.lane_ids)
    lat, valid = [0.0] * L, [False] * L
    for i, x, c in zip(lanes.tolist(), lateral.tolist(), cand.tolist(), strict=True):
        lat[i], valid[i] = x, c
    valid[a] = True
    order = sorted(range(L), key=lambda i: lat[i] if valid[i] else np.inf)   # stable, as argsort's
    widths = geom.widths.tolist()
    v, w, ok = [lat[i] for i in order], [widths[i] for i in order], [valid[i] for i in order]
    group, cluster = [0] * L, [1] * L
    for i in range(1, L):
        spacing = (v[i] - v[i - 1]) / (0.5 * (w[i] + w[i - 1])) if ok[i] else np.inf
        group[i] = group[i - 1] + (spacing > geom.gap_factor)
        cluster[i] = cluster[i - 1] + (spacing >= 0.5)
    pos_a = order.index(a)
    mine = [i for i in range(L) if ok[i] and group[i] == group[pos_a]]
    c_max, c_min = max(cluster[i] for i in mine), min(cluster[i] for i in mine)
    return {"lane_index": np.array([c_max - cluster[pos_a]], np.int64),
            "n_lanes": np.array([c_max - c_min + 1], np.int64),
            "dist_left_edge": np.array([max(0.5 * w[i] - v[i] for i in mine)]),
            "dist_right_edge": np.array([max(0.5 * w[i] + v[i] for i in mine)])}
