"""Plans that follow the ego's current lane: the constant-velocity driver and the braking fallback.

Both are ordinary plans (T waypoints in the ego frame) executed by the same tracker as a
learned planner's, so every driver is measured through the same controller.
"""

from __future__ import annotations

import numpy as np

from data_tools.highway.convert import env_to_world_xy
from eval.closed_loop.frames import world_to_ego


def distances_at(times: np.ndarray, speed: float, decel: float = 0.0) -> np.ndarray:
    """(T,) distance travelled, m, at ``times`` s from ``speed`` m/s braking at ``decel`` m/s^2 to a stop."""
    times = np.asarray(times, dtype=np.float64)
    speed = max(float(speed), 0.0)
    if decel <= 0.0:
        return speed * times
    t = np.minimum(times, speed / decel)
    return speed * t - 0.5 * decel * t * t


def lane_plan(env_lane, ego_pose: np.ndarray, position_env: np.ndarray, distances: np.ndarray) -> np.ndarray:
    """(T, 3) ego-frame plan along the centre of highway-env lane ``env_lane``.

    Waypoint k lies ``distances[k]`` metres along the lane from the ego's projection on it
    (so the plan returns to the lane centre); ``ego_pose`` is the ego's world (x, y, yaw)
    and ``position_env`` its highway-env position.
    """
    s0 = float(env_lane.local_coordinates(np.asarray(position_env, dtype=np.float64))[0])
    s = s0 + np.asarray(distances, dtype=np.float64)
    # highway-env lanes evaluate one point at a time; T (12) calls per replan
    xy_env = np.array([env_lane.position(float(si), 0.0) for si in s])
    heading_env = np.array([env_lane.heading_at(float(si)) for si in s])
    world = np.concatenate([env_to_world_xy(xy_env), -heading_env[:, None]], axis=1)
    return world_to_ego(world, ego_pose)
