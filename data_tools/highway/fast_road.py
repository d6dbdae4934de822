"""highway-env's hot loops, with the same answers in less time: ``Road.neighbour_vehicles``, ``Road.step`` and
``RoadObject.lane_distance_to``.

Profiled while recording (docs/results/2026-12-24-pipeline-and-demo-time.md), highway-env's neighbour search is
~30 % of a simulation step: every IDM's leader, MOBIL's gaps and the expert's checks (~23 searches a step on
highway-fast-v0) each project every vehicle onto the lanes asked about with ``lane.local_coordinates``, although a
vehicle's coordinates on a lane change only when it moves. ``lane_coordinates`` here keeps, on each road, each
lane's coordinates of each vehicle with the position they were computed at, and recomputes them when the position
differs (a comparison of two floats): the lane's own ``local_coordinates`` / ``on_lane`` of the same position, so
every number and every decision is highway-env's. The search and IDM's gap (``lane_distance_to``) read it.
``step`` skips the collision pairs whose distance rules a contact out by more than a millimetre (one numpy distance
matrix instead of ~200 ``_is_colliding`` calls), leaving highway-env's test, in highway-env's order, to all the
others: a skipped pair is one its spherical pre-check would have returned from with no effect.

``install()`` (run on import of ``data_tools.highway.env``, where every drivebet highway-env simulation is made)
puts the three on highway-env's classes; ``ORIGINAL`` keeps highway-env's. tests/test_fast_road.py checks the
answers against highway-env's on every road drivebet simulates, and that recordings keep their bytes;
``python -m data_tools.highway.bench --against-highway-env N`` times both.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from highway_env.road.road import Road
from highway_env.vehicle.objects import Landmark, RoadObject

ORIGINAL = {"neighbour_vehicles": Road.neighbour_vehicles, "step": Road.step,
            "lane_distance_to": RoadObject.lane_distance_to}

# a pair is left to highway-env's own test unless its distance exceeds the pre-check's bound by this much, m
# (the matrix's square roots may round differently from numpy.linalg.norm's in the last bit)
_SLACK_M = 1e-3


def lane_coordinates(road: Any, lane: Any, objs: list) -> list[tuple[list, float, float, bool]]:
    """For each of ``objs``: (its position as a list, longitudinal, lateral, on the lane with highway-env's 1 m
    search margin) on ``lane``, i.e. ``lane.local_coordinates`` and ``lane.on_lane`` of that position, computed
    once per position and lane on this road."""
    memo = road.__dict__.get("_lane_memo")
    if memo is None:
        memo = road._lane_memo = {}
    per_lane = memo.get(id(lane))
    if per_lane is None or per_lane[1] is not lane:  # a deep copy of the road holds its original's ids
        per_lane = memo[id(lane)] = ({}, lane)       # the lane is kept alive so that its id stays its own
    entries = per_lane[0]
    out = []
    for v in objs:
        p = v.position
        xy = p.tolist()
        e = entries.get(id(v))
        if e is None or e[0] != xy:
            s, lat = lane.local_coordinates(p)
            e = entries[id(v)] = (xy, s, lat, lane.on_lane(p, s, lat, margin=1))
        out.append(e)
    return out


_LANDMARK_TYPES: dict[type, bool] = {}


def _searched(vehicle: Any, objs: list) -> list:
    """``objs`` less ``vehicle`` and highway-env's landmarks (which its search skips)."""
    out = []
    for v in objs:
        if v is vehicle:
            continue
        t = type(v)
        landmark = _LANDMARK_TYPES.get(t)
        if landmark is None:
            landmark = _LANDMARK_TYPES[t] = issubclass(t, Landmark)
        if not landmark:
            out.append(v)
    return out


def _search_lanes(road: Any, lane_index: Any, lane: Any) -> list[tuple[Any, float]]:
    """The lanes highway-env's search looks in, each with the offset from its longitudinal coordinate to
    ``lane``'s: ``lane`` itself, then with ``neighbour_vehicles_connected_lanes`` the next and previous segments."""
    lanes_offsets: list[tuple[Any, float]] = [(lane, 0)]
    if not road.neighbour_vehicles_connected_lanes:
        return lanes_offsets
    _from, _to, _id = lane_index
    for next_lanes in road.network.graph.get(_to, {}).values():
        if _id < len(next_lanes):
            lanes_offsets.append((next_lanes[_id], lane.length))
        elif next_lanes:
            lanes_offsets.append((next_lanes[0], lane.length))
    for to_dict in road.network.graph.values():
        if _from in to_dict:
            prev_lanes = to_dict[_from]
            if _id < len(prev_lanes):
                prev_lane = prev_lanes[_id]
            elif prev_lanes:
                prev_lane = prev_lanes[0]
            else:
                continue
            lanes_offsets.append((prev_lane, -prev_lane.length))
    return lanes_offsets


def neighbour_vehicles(self: Any, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
    """highway-env's ``Road.neighbour_vehicles`` (the preceding and following vehicle or object of ``vehicle`` in
    ``lane_index``, default its own lane; ties and the connected-lanes option as there), on memoised coordinates."""
    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return None, None
    lane = self.network.get_lane(lane_index)
    s = lane_coordinates(self, lane, [vehicle])[0][1]
    s_front = s_rear = None
    v_front = v_rear = None
    lanes_offsets = _search_lanes(self, lane_index, lane)
    objs = _searched(vehicle, self.vehicles + self.objects)
    first = lane_coordinates(self, lane, objs)
    for i, v in enumerate(objs):
        e = first[i]
        if e[3]:
            s_v = e[1]
        else:  # highway-env looks on the connected lanes (if any) only for one not on the lane itself
            for search_lane, offset in lanes_offsets[1:]:
                e = lane_coordinates(self, search_lane, [v])[0]
                if e[3]:
                    s_v = e[1] + offset
                    break
            else:
                continue
        if s <= s_v and (s_front is None or s_v <= s_front):
            s_front, v_front = s_v, v
        if s_v < s and (s_rear is None or s_v > s_rear):
            s_rear, v_rear = s_v, v
    return v_front, v_rear


def _far_pairs(vehicles: list, dt: float) -> np.ndarray:
    """(n, n) bool: True where vehicle i's spherical pre-check against vehicle j certainly fails."""
    pos = np.array([v.position for v in vehicles], dtype=float)
    half = np.array([v.diagonal for v in vehicles], dtype=float) / 2
    reach = np.array([v.speed for v in vehicles], dtype=float) * dt
    d = pos[None, :, :] - pos[:, None, :]
    dist = np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2)
    return dist > half[:, None] + half[None, :] + reach[:, None] + _SLACK_M


def step(self: Any, dt: float) -> None:
    """highway-env's ``Road.step``: every vehicle steps, then every pair of vehicles and every vehicle with every
    object is checked for collision in highway-env's order; pairs farther apart than the check's reach are skipped."""
    for vehicle in self.vehicles:
        vehicle.step(dt)
    vehicles, objects = self.vehicles, self.objects
    if not vehicles:
        return
    others = vehicles + objects
    far = _far_pairs(others, dt)
    for i, vehicle in enumerate(vehicles):
        for j in (np.flatnonzero(~far[i, i + 1:]) + i + 1).tolist():
            vehicle.handle_collisions(others[j], dt)  # j < n: a later vehicle, else an object, as highway-env


def lane_distance_to(self: Any, other: Any, lane: Any = None) -> float:
    """highway-env's ``RoadObject.lane_distance_to`` (``other``'s longitudinal coordinate on ``lane``, default this
    object's lane, less this object's; IDM's gap to its leader) from the road's memoised coordinates."""
    if not other:
        return np.nan
    if not lane:
        assert self.lane is not None
        lane = self.lane
    if self.road is None:
        return ORIGINAL["lane_distance_to"](self, other, lane)
    theirs, mine = lane_coordinates(self.road, lane, [other, self])
    return theirs[1] - mine[1]


def install() -> None:
    """Put the three on highway-env's ``Road`` and ``RoadObject`` (idempotent)."""
    Road.neighbour_vehicles = neighbour_vehicles
    Road.step = step
    RoadObject.lane_distance_to = lane_distance_to


def uninstall() -> None:
    """highway-env's own three back (benchmarks and the equality tests)."""
    Road.neighbour_vehicles = ORIGINAL["neighbour_vehicles"]
    Road.step = ORIGINAL["step"]
    RoadObject.lane_distance_to = ORIGINAL["lane_distance_to"]
