"""Ego frame <-> world frame for poses and plans.

World frame: x east, y north, yaw counter-clockwise. Ego frame at a pose: x forward,
y left, origin at the ego box centre (ARCHITECTURE.md "Conventions").
"""

from __future__ import annotations

import numpy as np

from drivebet.road import wrap_angle


def ego_to_world(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) ego-frame (x, y, yaw) at world ``pose`` (x, y, yaw) -> (..., 3) world frame."""
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    out = np.empty(points.shape, dtype=np.float64)
    out[..., 0] = pose[0] + c * points[..., 0] - s * points[..., 1]
    out[..., 1] = pose[1] + s * points[..., 0] + c * points[..., 1]
    out[..., 2] = wrap_angle(points[..., 2] + pose[2])
    return out


def world_to_ego(points: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """(..., 3) world (x, y, yaw) -> (..., 3) in the ego frame at world ``pose``."""
    points = np.asarray(points, dtype=np.float64)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = points[..., 0] - pose[0], points[..., 1] - pose[1]
    out = np.empty(points.shape, dtype=np.float64)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(points[..., 2] - pose[2])
    return out
