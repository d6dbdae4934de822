"""Road geometry: vectorised projection of world points onto a scene's lanes.

``RoadGeometry(road)`` packs every lane's centre polyline into padded segment arrays
(L lanes x P segments) once, so that projecting M points costs a few (M, L, P) array
operations and no Python loop over points.

Definitions used by every caller (sample builder, open-loop metrics, closed-loop harness):

- Only lanes within ``reach`` m of a point take part (all lanes when none is that close).
- A point is assigned to the nearest lane among those that *overlap it longitudinally*
  (its projection falls between the lane's two ends) and whose direction *aligns* with the
  given yaw (cos of the angle > ``align_cos``); without a yaw, the direction of the nearest
  (preferably overlapping) lane is used. If no lane overlaps, the nearest aligned lane
  (then the nearest lane) is used.
- The carriageway at the point is the set of overlapping, aligned lanes laterally
  contiguous with the assigned lane (a lateral gap of more than ``gap_factor`` lane widths
  between neighbouring lane centres separates carriageways, e.g. a ramp running beside the
  main road). Lanes whose centres lie within half a lane width of each other (consecutive
  lanes meeting at a joint, overlapping junction lanes) count once.
- ``lane_index`` 0 is the rightmost lane of that carriageway in the direction of travel.
- ``lateral`` is positive when the point is left of the lane centre (CCW normal of travel).
- Lanes follow on from one another where a lane's end meets another lane's start (within
  ``link_tol`` m, directions aligned): its *successor*, and that lane's *predecessor*. ``along``
  walks those links to reach an arc length beyond a lane's ends (SUMO edges, highway-env
  segments); where a lane ends without a successor (the road's end, an acceleration lane,
  an off-ramp's end) points past it are extrapolated along its last segment and not valid.
"""

from __future__ import annotations

import numpy as np
import shapely

from drivebet.errors import DataError
from drivebet.road_point import KEY_SPAN, along_tail, project_point, scalar_table
from drivebet.road_search import Buckets, Near, lane_links, run_argmin, run_sizes, run_starts
from drivebet.scenelog import Road

_PAIRS = 1 << 16  # (point, segment) pairs per block: bounds the temporaries to a few MB
_INT_MAX = np.iinfo(np.int64).max
_FEW_PAIRS = 4096    # (point, segment) pairs up to which ``beside`` tests every segment of a road without a grid
_NEAR_CELL = 2.0  # m: the fine grid of ``abreast`` (only lanes within half their width of a point count)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def box_corners(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: np.ndarray,
                width: np.ndarray) -> np.ndarray:
    """Corners (..., 4, 2) of boxes given by centre, yaw (rad) and size, counter-clockwise."""
    c, s = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([0.5, -0.5, -0.5, 0.5]) * np.asarray(length)[..., None]
    ly = np.array([0.5, 0.5, -0.5, -0.5]) * np.asarray(width)[..., None]
    return np.stack([np.asarray(x)[..., None] + c * lx - s * ly, np.asarray(y)[..., None] + s * lx + c * ly], axis=-1)


class RoadGeometry:
    """Precomputed lane segment arrays of one ``Road`` for vectorised projection and off-road tests.

    Every lane's segments sit in one flat table (lane by lane, along each lane). A point is tested
    against the segments of its bucket: every segment on small roads; on roads with many segments
    (curved SUMO lanes) the segments passing within ``reach`` m of its grid cell of ``cell`` m
    (None: never bucket) that can be the nearest of their lane to a point of the cell, so the
    cost per point stays flat as the road grows. Lanes farther than
    ``reach`` from a point do not take part in its lane assignment or carriageway (``reach`` >> road
    width). The work runs on flat (point, segment) pairs: no padding, no loop over points.
    """

    _FULL_LIMIT = 64  # segments below which bucketing does not pay

    def __init__(self, road: Road, align_cos: float = 0.5, gap_factor: float = 1.5,
                 cell: float | None = 10.0, reach: float = 30.0, link_tol: float = 0.5):
        self.road = road
        self.align_cos = float(align_cos)
        self.gap_factor = float(gap_factor)
        self.cell = cell
        self.reach = float(reach)
        lanes = road.lanes
        self.lane_ids = np.array([ln.lane_id for ln in lanes], dtype=np.int64)
        self.widths = np.array([ln.width for ln in lanes], dtype=np.float64)
        a, u, length, s0 = [], [], [], []
        for ln in lanes:
            pts = np.asarray(ln.centerline, dtype=np.float64).reshape(-1, 2)
            d = np.diff(pts, axis=0)
            seg_len = np.hypot(d[:, 0], d[:, 1])
            keep = seg_len > 1e-9  # repeated points would give undefined directions
            if not keep.any():
                raise DataError(f"road lane {ln.lane_id} ({ln.name!r}): field 'centerline' needs at least "
                                f"2 distinct points, has {len(pts)}")
            a.append(pts[:-1][keep])
            u.append(d[keep] / seg_len[keep, None])
            length.append(seg_len[keep])
            s0.append(np.concatenate([[0.0], np.cumsum(seg_len[keep])[:-1]]))
        self.lane_len = np.array([x.sum() for x in length])
        self._lane_end = self.lane_len + 1e-6     # arc up to which a lane overlaps a point
        self._half_width = 0.5 * self.widths
        # the flat segment table (S,): start point, unit direction, length, lane arc at its start, lane
        start, unit = np.concatenate(a), np.concatenate(u)
        self._ax, self._ay, self._ux, self._uy = start[:, 0], start[:, 1], unit[:, 0], unit[:, 1]
        self._len, self._s0 = np.concatenate(length), np.concatenate(s0)
        self._heading = np.arctan2(self._uy, self._ux)
        nseg = np.array([len(x) for x in length])
        self._lane = np.repeat(np.arange(len(lanes)), nseg)
        self._first = np.cumsum(nseg) - nseg        # first segment of each lane
        self._nseg = nseg
        self._one_segment = bool((nseg == 1).all())
        self._seg_key = self._lane * KEY_SPAN + self._s0   # ascending: ``along``'s search keys
        # a pair farther than half its lane's width from a point cannot make the point lie inside that lane
        self._half2 = (0.5 * self.widths[self._lane]) ** 2 * (1.0 + 1e-9)
        self._reach2 = np.full(len(self._len), self.reach ** 2 * (1.0 + 1e-9))
        self._every = Buckets.every(len(self._len))
        end = start + unit * self._len[:, None]
        self._box = np.minimum(start, end), np.maximum(start, end)   # (S, 2) each: segment bounding boxes
        self._grid: Buckets | None = None
        if cell is not None and len(self._len) > self._FULL_LIMIT:
            self._grid = self._prune(Buckets.grid(*self._box, cell, reach))
        self._near: Buckets | None = None     # built on first use by ``abreast``
        self._table = scalar_table(self)    # ``project_point``'s Python floats (None: a grid or too many segments)
        self._area = None
        self.successor, self.predecessor = lane_links(a, u, length, self.align_cos, float(link_tol))

    @property
    def drivable_area(self) -> shapely.Geometry:
        """Union of lane polygons (centre line buffered by width/2, flat caps), world frame."""
        if self._area is None:
            polys = [shapely.LineString(np.asarray(ln.centerline, dtype=np.float64)).buffer(
                ln.width / 2.0, cap_style="flat") for ln in self.road.lanes]
            self._area = shapely.union_all(polys)
            shapely.prepare(self._area)
        return self._area

    def on_road(self, xy: np.ndarray) -> np.ndarray:
        """(M, 2) world points -> (M,) bool: inside the drivable area (union of lane polygons)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return shapely.contains_xy(self.drivable_area, xy[:, 0], xy[:, 1])

    def _prune(self, buckets: Buckets) -> Buckets:
        """Leave out of each grid cell the segments that cannot be the nearest of their lane to any point
        of the cell: with c the cell centre and h its half diagonal, segment g is at least d(c, g) - h
        and another segment g' of its lane at most d(c, g') + h from every point of the cell."""
        c = buckets.cell_centres()
        g = buckets.seg
        rx, ry = c[:, 0] - self._ax[g], c[:, 1] - self._ay[g]
        t = np.clip(rx * self._ux[g] + ry * self._uy[g], 0.0, self._len[g])
        d = np.hypot(rx - t * self._ux[g], ry - t * self._uy[g])               # (E,) centre to segment, m
        h = buckets.size / np.sqrt(2.0) * (1.0 + 1e-9) + 1e-6                 # half diagonal, with a margin
        cell = np.repeat(np.arange(len(buckets.ptr) - 1), np.diff(buckets.ptr))
        runs = run_starts(cell * len(self.lane_ids) + self._lane[g])            # (cell, lane) groups
        nearest = np.repeat(np.minimum.reduceat(d, runs), np.diff(np.append(runs, len(d)))) if len(d) else d
        return buckets.keep(d - h <= nearest + h)

    def _nearest(self, xy: np.ndarray, buckets: Buckets, within: np.ndarray | None = None) -> Near:
        """The nearest segment of every lane in each point's bucket (points (M, 2) world m).

        ``within`` (S,): only pairs with squared distance <= within[segment] count, so lanes with
        no segment that close are left out (the nearest segment of a lane that is kept is unchanged).
        """
        bucket = buckets.of(xy)
        n = buckets.count(bucket)
        total = len(xy) * len(buckets.seg) if buckets.index is None else int(n.sum())
        if total <= _PAIRS and len(xy):     # one block
            return self._nearest_pairs(xy, *buckets.pairs(bucket, n), within, 0)
        bounds = [0, len(xy)]
        if total > _PAIRS:
            bounds[1:1] = n.cumsum().searchsorted(np.arange(_PAIRS, total, _PAIRS), side="right").tolist()
        parts = []
        for lo, hi in zip(bounds[:-1], bounds[1:], strict=True):
            if hi > lo:
                point, seg = buckets.pairs(bucket[lo:hi], n[lo:hi])
                parts.append(self._nearest_pairs(xy[lo:hi], point, seg, within, lo))
        if not parts:
            e = np.zeros(0)
            return Near(np.zeros(0, np.int64), np.zeros(0, np.int64), e, e, e, e)
        return Near.concat(parts)

    def _nearest_pairs(self, xy: np.ndarray, point: np.ndarray, seg: np.ndarray, within: np.ndarray | None,
                       offset: int) -> Near:
        """``_nearest`` on (point, segment) pairs (P,) ascending by point then segment; point ids + offset."""
        rx = xy[:, 0][point] - self._ax[seg]                                # a column, then its take: ~3x faster
        ry = xy[:, 1][point] - self._ay[seg]                                # than indexing (point, 0)
        ux, uy = self._ux[seg], self._uy[seg]
        t = rx * ux + ry * uy                                               # along-segment coordinate
        tc = np.minimum(np.maximum(t, 0.0), self._len[seg])
        px, py = rx - tc * ux, ry - tc * uy
        d2 = px * px + py * py
        if within is not None:
            keep = (d2 <= within[seg]).nonzero()[0]
            point, seg, d2 = point[keep], seg[keep], d2[keep]
        lane = self._lane[seg]
        if self._one_segment:   # every lane one segment: each (point, lane) has one pair, its nearest
            k = keep if within is not None else slice(None)
            return Near(point + offset if offset else point, lane, np.sqrt(d2), ux[k] * ry[k] - uy[k] * rx[k],
                        self._s0[seg] + t[k], self._heading[seg])
        b = run_argmin(d2, run_starts(point * len(self.lane_ids) + lane))  # nearest pair of each (point, lane)
        g, k = seg[b], (b if within is None else keep[b])                # k: into the pairs before ``within``
        return Near(point[b] + offset if offset else point[b], lane[b], np.sqrt(d2[b]), ux[k] * ry[k] - uy[k] * rx[k], self._s0[g] + t[k],
                     self._heading[g])

    def _nearest_lanes(self, xy: np.ndarray) -> Near:
        """``_nearest`` for lane assignment: the lanes within ``reach`` of the point in its bucket (the
        others cannot be assigned, be carriageway candidates or set the direction while one is that
        close), or every lane for a point with no lane within ``reach`` (far off the road)."""
        if self._grid is None:
            return self._nearest(xy, self._every)
        near = self._nearest(xy, self._grid, within=self._reach2)   # lanes beyond reach take no part here
        close = np.zeros(len(xy), bool)
        close[near.point[near.dist <= self.reach]] = True
        lost = np.flatnonzero(~close)
        if not len(lost):
            return near
        far = self._nearest(xy[lost], self._every)
        far.point = lost[far.point]
        return Near.concat([near.take(np.flatnonzero(close[near.point])), far])

    def _assign(self, near: Near, yaw: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The lane of each point (see the module docstring): per run of ``near`` (one per point, any
        point order) the index of its assigned entry (R,), and per entry (G,): overlapping, and
        overlapping and aligned (a carriageway candidate)."""
        starts = run_starts(near.point)
        # lanes beyond reach take no part, unless no lane is within reach (then the nearest counts)
        within = near.dist <= self.reach
        if len(starts) and not within.all():
            within |= (~np.logical_or.reduceat(within, starts)).repeat(run_sizes(starts, len(near.point)))
        overlap = within & (near.s >= -1e-6) & (near.s <= self._lane_end[near.lane])
        if yaw is None:
            pick = run_argmin(near.dist + 1e6 * ~overlap + 1e8 * ~within, starts)
            ref = near.heading[pick].repeat(run_sizes(starts, len(near.point)))
        else:
            ref = yaw[near.point]
        aligned = np.cos(near.heading - ref) > self.align_cos
        # nearest lane, preferring (overlapping and aligned) > aligned > any
        score = near.dist + 1e6 * ~overlap + 1e7 * ~aligned + 1e8 * ~within
        return run_argmin(score, starts), overlap, overlap & aligned

    def lane_of(self, xy: np.ndarray, yaw: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The lane each world point (M, 2) is assigned to, without its carriageway: ``project``'s
        ``lane``, ``lane_id``, ``lateral``, ``s``, ``heading``, ``width`` and ``overlaps`` (M,)."""
        return self._assigned(xy, yaw)[0]

    def _assigned(self, xy: np.ndarray, yaw: np.ndarray | None) -> tuple[dict[str, np.ndarray], Near, np.ndarray]:
        """``lane_of``'s arrays, the nearest entries of the points and which are carriageway candidates."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        M = len(xy)
        near = self._nearest_lanes(xy)
        pick, overlap, cand = self._assign(near, None if yaw is None else np.asarray(yaw, dtype=np.float64).reshape(-1))
        entry = np.empty(M, np.int64)       # every point has one assigned entry: its index in ``near``
        entry[near.point[pick]] = pick
        out = {"lane": near.lane[entry], "lateral": near.lateral[entry], "s": near.s[entry],
               "heading": near.heading[entry], "overlaps": np.zeros(M, bool)}
        out["overlaps"][near.point[overlap]] = True
        out.update(lane_id=self.lane_ids[out["lane"]], width=self.widths[out["lane"]])
        return out, near, cand

    def project(self, xy: np.ndarray, yaw: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Project world points onto the lanes (see module docstring for the definitions).

        xy: (M, 2) world metres; yaw: (M,) rad or None. Returns a dict of (M,) arrays:
        ``lane`` (int64, position in ``road.lanes``), ``lane_id`` (int64, the road's lane id), ``lane_index`` (int64, 0 = rightmost of the
        carriageway), ``n_lanes`` (int64), ``lateral`` (m, left of the lane centre positive),
        ``s`` (m along the assigned lane; below 0 or above its length beyond its ends),
        ``heading`` (rad, lane direction at the projection), ``width`` (m, assigned lane),
        ``dist_left_edge`` / ``dist_right_edge`` (m from the point to the carriageway's left /
        right edge, negative once beyond it), ``overlaps`` (bool, some lane overlaps the point).
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        if len(xy) == 1:       # one point (the closed loop's ego): the same operations, scalar where they run over lanes
            return project_point(self, xy, yaw)
        out, near, cand = self._assigned(xy, yaw)
        return {**out, **self._carriageway(near, cand, out["lane"])}

    def _carriageway(self, near: Near, cand: np.ndarray, a: np.ndarray) -> dict[str, np.ndarray]:
        """Lane index, lane count and edge distances (M,) of points assigned to lanes ``a`` (M,): the
        carriageway grouping on the sorted lateral offsets of the candidate (overlapping aligned) lanes."""
        M, L = len(a), len(self.lane_ids)
        rows = np.arange(M)
        lateral = np.zeros((M, L))
        lateral[near.point, near.lane] = near.lateral
        valid = np.zeros((M, L), bool)
        valid[near.point, near.lane] = cand
        valid[rows, a] = True
        order = np.where(valid, lateral, np.inf).argsort(axis=1, kind="stable")
        v = lateral[rows[:, None], order]                                   # ascending: leftmost lane first
        w = self.widths[order]
        valid = valid[rows[:, None], order]                                 # candidates come first
        pos_a = (order == a[:, None]).argmax(axis=1)
        spacing = (v[:, 1:] - v[:, :-1]) / (0.5 * (w[:, 1:] + w[:, :-1]))  # centre gap in lane widths
        spacing = np.where(valid[:, 1:], spacing, np.inf)
        group = np.zeros((M, L), np.int64)
        group[:, 1:] = (spacing > self.gap_factor).cumsum(axis=1)
        in_group = valid & (group == group[rows, pos_a][:, None])
        cluster = np.ones((M, L), np.int64)                                 # runs of lanes closer than half a width
        cluster[:, 1:] += (spacing >= 0.5).cumsum(axis=1)
        c_a = cluster[rows, pos_a]
        c_max = np.where(in_group, cluster, -1).max(axis=1)
        c_min = np.where(in_group, cluster, _INT_MAX).min(axis=1)
        return {
            "lane_index": (c_max - c_a).astype(np.int64, copy=False),
            "n_lanes": (c_max - c_min + 1).astype(np.int64, copy=False),
            "dist_left_edge": np.where(in_group, 0.5 * w - v, -np.inf).max(axis=1),
            "dist_right_edge": np.where(in_group, 0.5 * w + v, -np.inf).max(axis=1),
        }

    def along(self, lane: np.ndarray, s: np.ndarray) -> dict[str, np.ndarray]:
        """Points at arc length ``s`` (M,) m along lane position ``lane`` (M,) int (``road.lanes`` order),
        following successor / predecessor links past the lane's ends.

        Returns (M,) arrays: ``xy`` (M, 2) world, ``heading`` rad, ``width`` m, ``lane`` (the lane
        reached), ``s`` (arc length on it), ``valid`` (the point lies on a lane; False past a lane
        end without a link, where ``xy`` is extrapolated along the last / first segment), ``seg`` (its segment).
        """
        lane = np.asarray(lane, dtype=np.int64).reshape(-1).copy()
        s = np.asarray(s, dtype=np.float64).reshape(-1).copy()
        while True:  # each hop moves a point by a whole lane length, so this ends (also on loops)
            fwd = (s > self.lane_len[lane]) & (self.successor[lane] >= 0)
            back = (s < 0.0) & (self.predecessor[lane] >= 0)
            if not (fwd | back).any():
                break
            s[fwd] -= self.lane_len[lane[fwd]]
            lane[fwd] = self.successor[lane[fwd]]
            prev = self.predecessor[lane[back]]
            s[back] += self.lane_len[prev]
            lane[back] = prev
        return along_tail(self, lane, s)

    def beside(self, xy: np.ndarray, heading: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, Near]:
        """``abreast``'s offset points (M, 2) and the lane it finds at each (one ``Near`` entry per point that has one:
        ``point``, ``lane``, ``s`` on it, ``lateral`` of the offset point from its centre)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        heading = np.asarray(heading, dtype=np.float64).reshape(-1)
        offset = np.asarray(offset, dtype=np.float64).reshape(-1)
        q = np.empty(xy.shape)
        q[:, 0], q[:, 1] = xy[:, 0] + offset * -np.sin(heading), xy[:, 1] + offset * np.cos(heading)
        if self._grid is None and len(q) * len(self._len) <= _FEW_PAIRS:
            # few points on a small road: every segment instead of the grid's (a superset of each bucket, which holds
            # every segment within half its lane's width of the point and each lane's nearest: the same entries)
            near = self._nearest(q, self._every, within=self._half2)
        else:
            if self._near is None:   # every segment within half its lane's width of a point is in the point's bucket
                self._near = self._prune(Buckets.grid(*self._box, _NEAR_CELL, 0.5 * float(self.widths.max()) + 0.01))
            near = self._nearest(q, self._near, within=self._half2)
        inside = ((near.dist < self._half_width[near.lane]) & (near.s >= -1e-6)
                  & (near.s <= self._lane_end[near.lane])
                   & (np.cos(near.heading - heading[near.point]) > self.align_cos)).nonzero()[0]
        return q, near.take(inside[run_argmin(np.abs(near.lateral[inside]), run_starts(near.point[inside]))])

    def abreast(self, xy: np.ndarray, heading: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Centre points of the lanes beside points on a lane centre.

        xy (M, 2) world points, heading (M,) rad their lane's direction, offset (M,) m to the
        left (negative: right), typically +-the lane width. The point ``offset`` m along the left
        normal counts when it falls inside a lane (within half its width of the centre line; the
        nearest such) that overlaps it and runs the same way (cos > ``align_cos``). Returns the centre
        point (M, 2) of that lane abreast of ``xy`` (the offset point moved onto its centre
        line; the offset point itself where none) and valid (M,) bool.
        """
        q, near = self.beside(xy, heading, offset)
        centre, valid = q.copy(), np.zeros(len(q), dtype=bool)
        p = near.point
        cx, cy = centre[:, 0], centre[:, 1]                 # columns, then their takes (faster than (p, 0))
        cx[p], cy[p] = q[:, 0][p] - near.lateral * -np.sin(near.heading), q[:, 1][p] - near.lateral * np.cos(near.heading)
        valid[near.point] = True
        return centre, valid


def lane_changes(geom: RoadGeometry, xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Lane changes between consecutive frames of tracks.

    xy (F, N, 2), yaw (F, N) world frame; valid (F, N) agent present. Between two frames the
    assigned (nearest aligned) lane may switch; the lateral offset of the new lane's centre
    from the old one is the agent's own lateral motion (across the old lane direction) minus
    the change of its offset to the assigned lane. It is about +one lane width for a change to
    the left, -one width to the right, and about 0 when the agent passes onto the next lane of
    the same row (lanes meeting at a joint), which is therefore not counted. Works at any
    frame spacing whose lateral motion stays well below a lane width per step.
    Returns (F-1, N) int8: +1 a change to the left between frame f and f+1, -1 to the right, 0 none.
    """
    F, N = valid.shape
    lateral, width, heading = np.zeros((F, N)), np.ones((F, N)), np.zeros((F, N))
    if valid.any():
        p = geom.lane_of(xy[valid], yaw[valid])
        lateral[valid], width[valid], heading[valid] = p["lateral"], p["width"], p["heading"]
    d = np.diff(xy, axis=0)
    motion = np.cos(heading[:-1]) * d[..., 1] - np.sin(heading[:-1]) * d[..., 0]   # left of the old lane direction
    shift = motion - np.diff(lateral, axis=0)                                      # new lane centre, left positive
    half = 0.25 * (width[1:] + width[:-1])
    both = valid[1:] & valid[:-1]
    return (np.where(both & (shift > half), 1, 0) + np.where(both & (shift < -half), -1, 0)).astype(np.int8)
