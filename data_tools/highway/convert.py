"""highway-env state -> drivebet world frame.

highway-env draws x to the right and y *down* the screen: its lanes are stacked towards
+y from left to right in the direction of travel and a positive heading turns towards +y.
drivebet's world frame is x east, y north, yaw counter-clockwise, so we mirror y:
``y_world = -y_env``, ``yaw_world = -heading_env``, ``vy_world = -vy_env``. Vehicle
positions in highway-env are already box centres.

Used by the recorder (offline) and by the closed-loop harness (online), so both see the
same road and the same boxes. Static obstacles (``road.objects``, e.g. merge-v0's block at the end of
its acceleration lane) are agents too: boxes at speed 0 with ``agent_type`` static (``road_agents``).
"""

from __future__ import annotations

import functools

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from drivebet.scenelog import AGENT_TYPES, Lane, Road

LANE_SAMPLE_STEP = 2.0  # m between polyline points on curved lanes


def env_to_world_xy(xy_env: np.ndarray) -> np.ndarray:
    """(…, 2) highway-env positions -> world positions (mirror y)."""
    out = np.array(xy_env, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


def lane_keys(env_road) -> list[tuple]:
    """highway-env lane indices (from, to, i) in a fixed order; position = drivebet lane_id."""
    keys = []
    for _from in sorted(env_road.network.graph):
        for _to in sorted(env_road.network.graph[_from]):
            for i in range(len(env_road.network.graph[_from][_to])):
                keys.append((_from, _to, i))
    return keys


def road_from_env(env_road) -> Road:
    """The highway-env road network as drivebet lanes (centre polylines, world frame)."""
    lanes = []
    for lane_id, key in enumerate(lane_keys(env_road)):
        lane = env_road.network.get_lane(key)
        length = float(lane.length)
        if type(lane).__name__ == "StraightLane":
            s = np.array([0.0, length])
        else:
            s = np.linspace(0.0, length, max(2, int(np.ceil(length / LANE_SAMPLE_STEP)) + 1))
        pts = np.array([lane.position(float(si), 0.0) for si in s])
        lanes.append(Lane(lane_id=lane_id, centerline=env_to_world_xy(pts), width=float(lane.width_at(0.0)),
                          name=f"{key[0]}->{key[1]}#{key[2]}"))
    return Road(lanes=lanes)


def static_objects(env_road) -> list:
    """The solid, collidable objects of ``road.objects`` (obstacles; not landmarks or goals), in road order."""
    return [o for o in env_road.objects if o.solid and o.collidable and not isinstance(o, Vehicle)]


def road_agents(env_road) -> list:
    """Every agent a scene log holds: ``road.vehicles`` in road order, then the static objects."""
    return list(env_road.vehicles) + static_objects(env_road)


def agent_type_of(v) -> int:
    """Scene-log agent type of a highway-env vehicle or object: static (not a Vehicle), truck (a class name
    with "Truck"), car. It reads the class alone, so each class is worked out once (``_type_of_class``): a call
    per vehicle was a third of the closed loop's ``HighwayWorld.agents``."""
    return _type_of_class(type(v))


@functools.cache
def _type_of_class(cls: type) -> int:
    if not issubclass(cls, Vehicle):
        return AGENT_TYPES["static"]
    return AGENT_TYPES["truck"] if "Truck" in cls.__name__ else AGENT_TYPES["car"]


ROW_COLUMNS = ("x", "y", "yaw", "speed", "vx", "vy", "length", "width", "agent_type", "lane_id")


def vehicle_rows(vehicles, lane_id_of: dict[tuple, int] | None,
                 columns: tuple[str, ...] | None = None) -> dict[str, np.ndarray]:
    """World-frame boxes of highway-env vehicles or static objects as scene-log columns (no scene/frame/t/agent_id).

    ``lane_id_of`` maps highway-env lane indices to drivebet lane ids (see ``lane_keys``). ``columns``: only these of
    ``ROW_COLUMNS`` (in that order; default all), computed alone - the same numbers, less work (the closed loop's
    ``HighwayWorld.agents`` reads the boxes every replan); ``lane_id_of`` is not read without ``lane_id``.
    """
    want = ROW_COLUMNS if columns is None else columns
    n = len(vehicles)
    out: dict[str, np.ndarray] = {}
    if "x" in want or "y" in want:
        world = env_to_world_xy(np.array([v.position for v in vehicles], dtype=np.float64).reshape(n, 2))
        out["x"], out["y"] = world[:, 0], world[:, 1]
    if "yaw" in want or "vx" in want or "vy" in want:
        heading = np.array([v.heading for v in vehicles], dtype=np.float64)
        out["yaw"] = np.arctan2(np.sin(-heading), np.cos(-heading))
    if "speed" in want or "vx" in want or "vy" in want:
        out["speed"] = np.array([v.speed for v in vehicles], dtype=np.float64)
    if "vx" in want or "vy" in want:
        out["vx"], out["vy"] = out["speed"] * np.cos(out["yaw"]), out["speed"] * np.sin(out["yaw"])
    if "length" in want:
        out["length"] = np.array([v.LENGTH for v in vehicles], dtype=np.float64)
    if "width" in want:
        out["width"] = np.array([v.WIDTH for v in vehicles], dtype=np.float64)
    if "agent_type" in want:
        out["agent_type"] = np.array([agent_type_of(v) for v in vehicles], dtype=np.int8)
    if "lane_id" in want:
        out["lane_id"] = np.array([lane_id_of.get(tuple(v.lane_index), -1) if v.lane_index is not None else -1
                                   for v in vehicles], dtype=np.int32)
    return {k: out[k] for k in ROW_COLUMNS if k in want}
