"""Where lanes end (``observation.lane_ends``): the distance along the road from the ego to the end of its lane
and of the lanes beside it, the ``lane_end_*`` columns of ``ego_state`` (``drivebet.observation``).

A lane *ends* where its centre line stops without a successor (``RoadGeometry.successor``, followed: highway-env's
segment chains a->b->c, merge-v0's ramp j->k->b->c, SUMO lanes through their junctions go on) while the road goes
on beside it: a lane one or two lane widths to the left or right of the point ``END_PROBE`` m before the end
(``RoadGeometry.beside``: inside it, running the same way, overlapping) continues at least ``END_MARGIN`` m past
the end. That is an acceleration lane's end or a lane drop. The end of the recorded map, where every lane stops
together, is not a lane end (nobody reacts to it, and highway-env's vehicles drive on past it).

Per anchor: the ego's lane is its assigned lane at its projection (``RoadGeometry.project``); a lane lies to its
left / right when the carriageway there has one (``lane_index`` / ``n_lanes``), and it is the lane ``beside`` finds
one ego-lane width to that side of the projection on the ego lane's centre line. Each reads the arc length from
there along its successor chain to the lane end, ``lane_ends_range`` where the chain goes on past the range or
reaches no lane end, and 0 where no lane lies beside (or the ego is past its lane's end): 0 m is "there is no
lane to drive in here" either way.
"""

from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np

from drivebet.road import RoadGeometry

LANE_END_FEATURES = [
    ("lane_end_ego", "m along the road to where the ego's lane ends (lane_ends_range: no end that near)"),
    ("lane_end_left", "m to where the lane left of the ego's ends (range: no end that near; 0: no lane beside)"),
    ("lane_end_right", "m to where the lane right of the ego's ends (range: no end that near; 0: no lane beside)"),
]
LANE_END_STD_FLOOR = 10.0  # m: the train split's std of a lane_end column is at least this (a split without ends)
END_PROBE = 1.0    # m before a lane's last point where the lanes beside it are looked for
END_MARGIN = 5.0   # m a lane beside must go on past the end for the road to go on there
LOG_DECIMALS = 4   # decimals of a scene log's lane centre points (drivebet.scenelog.Lane.to_dict)
_WIDTHS = (1.0, -1.0, 2.0, -2.0)  # lane widths to the left (negative: right) of the probe
_TABLES: weakref.WeakKeyDictionary[RoadGeometry, LaneEndTable] = weakref.WeakKeyDictionary()


@dataclass
class LaneEndTable:
    """Per lane of a road (L,): ``to_end`` m from the lane's start to the lane end its successor chain reaches
    (inf where the chain reaches none: the map's end or a loop); ``lo``, ``hi`` (E, 2): the bounding boxes of the
    E lanes with a finite ``to_end`` (only there ``beside`` is asked which lane lies beside the ego)."""

    to_end: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


def lane_end_table(geom: RoadGeometry) -> LaneEndTable:
    """The ``LaneEndTable`` of ``geom``, computed on first use and kept as long as the geometry lives."""
    table = _TABLES.get(geom)
    if table is None:
        table = _TABLES[geom] = _build_table(geom)
    return table


def logged_lengths(geom: RoadGeometry) -> np.ndarray:
    """(L,) m: each lane's length as a scene log of the road holds it (``Lane.to_dict`` rounds the centre points to
    ``LOG_DECIMALS``; a log's own road is rounded already), so that a live road (highway-env's lane drop ends at a
    drawn distance) gives the lane ends its recording gives: the online and the offline feature are equal."""
    out = np.empty(len(geom.road.lanes))
    for i, ln in enumerate(geom.road.lanes):      # RoadGeometry's lengths, on the rounded points
        d = np.diff(np.round(np.asarray(ln.centerline, dtype=np.float64).reshape(-1, 2), LOG_DECIMALS), axis=0)
        seg_len = np.hypot(d[:, 0], d[:, 1])
        out[i] = seg_len[seg_len > 1e-9].sum()
    return out


def _chains(geom: RoadGeometry, length: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per lane (L,): the arc (lane lengths ``length``) from its start to the end of its successor chain, the
    chain's last lane and whether the chain loops (never ends)."""
    L = len(length)
    total, last, nxt = length.copy(), np.arange(L), geom.successor.copy()
    for _ in range(L):                     # one hop per pass for every chain still going
        go = np.flatnonzero(nxt >= 0)
        if not len(go):
            break
        total[go] += length[nxt[go]]
        last[go] = nxt[go]
        nxt[go] = geom.successor[nxt[go]]
    return total, last, nxt >= 0


def _build_table(geom: RoadGeometry) -> LaneEndTable:
    total, last, loops = _chains(geom, logged_lengths(geom))
    ends = np.flatnonzero(geom.successor < 0)                  # lanes whose centre line stops
    n = len(ends)
    if not n:
        return _with_boxes(geom, np.full(len(geom.lane_len), np.inf))
    probe = geom.along(ends, np.maximum(geom.lane_len[ends] - END_PROBE, 0.5 * geom.lane_len[ends]))
    k = len(_WIDTHS)
    _, near = geom.beside(np.tile(probe["xy"], (k, 1)), np.tile(probe["heading"], k),
                          np.concatenate([w * geom.widths[ends] for w in _WIDTHS]))
    end = ends[near.point % n]
    # the lane beside goes on past the end: its arc still to go at the probe, less the probe's distance to the end
    on = (total[near.lane] - near.s - (geom.lane_len[end] - probe["s"][near.point % n]) > END_MARGIN) \
        & (near.lane != end)
    real = np.zeros(len(geom.lane_len), bool)
    real[end[on]] = True
    return _with_boxes(geom, np.where(real[last] & ~loops, total, np.inf))


def _with_boxes(geom: RoadGeometry, to_end: np.ndarray) -> LaneEndTable:
    ending = np.flatnonzero(np.isfinite(to_end))
    pts = [np.asarray(geom.road.lanes[i].centerline, dtype=np.float64).reshape(-1, 2) for i in ending]
    lo = np.array([p.min(axis=0) for p in pts]).reshape(-1, 2)
    hi = np.array([p.max(axis=0) for p in pts]).reshape(-1, 2)
    return LaneEndTable(to_end, lo, hi)


def lane_ends(geom: RoadGeometry, lane: dict[str, np.ndarray], xy: np.ndarray, reach: float,
              centre: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(B, 3) float64 m to the end of the ego's, the left and the right lane (``LANE_END_FEATURES``), clipped to
    [0, ``reach``]; ``lane``: ``RoadGeometry.project`` of the ego positions ``xy`` (B, 2) (module docstring); ``centre``: the ego
    lane's centre point (B, 2) and direction (B,) at the projection (the lane chain's point at offset 0), or None.

    Whether a lane lies beside is the carriageway's say (``lane_index`` / ``n_lanes``, as the other ego_state
    columns); how far it goes, that of the lane ``beside`` finds there, looked for only for egos near a lane that
    reaches a lane end (``LaneEndTable.lo`` / ``hi``; elsewhere every lane beside reads ``reach``)."""
    table = lane_end_table(geom)
    to_end = table.to_end
    a, s = lane["lane"], lane["s"]
    out = np.empty((3, len(a)))                                 # rows: ego, left, right
    out[0] = to_end[a] - s
    out[1] = np.where(lane["lane_index"] < lane["n_lanes"] - 1, np.inf, 0.0)
    out[2] = np.where(lane["lane_index"] > 0, np.inf, 0.0)
    half = 0.5 * float(geom.widths.max()) + 0.01       # a probe inside a lane lies this close to its centre line
    # the egos whose probes can reach an ending lane (each probe lies |lateral| + its lane's width from the ego)
    b = np.flatnonzero(_inside(table, xy, np.abs(lane["lateral"]) + geom.widths[a] + half))
    if len(b):
        if centre is None:
            w = geom.along(a[b], s[b])
            c, heading = w["xy"], w["heading"]
        else:
            c, heading = centre[0][b], centre[1][b]
        c, heading, width = np.concatenate([c, c]), np.concatenate([heading, heading]), geom.widths[a[b]]
        offset = np.concatenate([width, -width])
        probe = c + offset[:, None] * np.stack([-np.sin(heading), np.cos(heading)], axis=1)
        pick = np.flatnonzero(_inside(table, probe, np.full(len(probe), half)))
        if len(pick):
            _, near = geom.beside(c[pick], heading[pick], offset[pick])
            rows = np.concatenate([b, b + len(a)])[pick[near.point]]   # into the left rows, then the right ones
            side = out[1:].reshape(-1)                          # a view of them
            keep = side[rows] > 0.0                             # a lane beside by the carriageway
            side[rows[keep]] = to_end[near.lane[keep]] - near.s[keep]
    return np.minimum(np.maximum(out, 0.0), reach).T


def _inside(table: LaneEndTable, xy: np.ndarray, grow: np.ndarray) -> np.ndarray:
    """(M,) bool: the point xy (M, 2) lies within ``grow`` (M,) m of an ending lane's bounding box."""
    g = grow[:, None, None]
    return ((xy[:, None] >= table.lo - g) & (xy[:, None] <= table.hi + g)).all(axis=2).any(axis=1)
