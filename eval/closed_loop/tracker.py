"""Trajectory tracking: pure pursuit for steering, the plan's speed profile for speed.

A plan of T waypoints (world frame, every ``dt`` seconds after the anchor) becomes a
``Reference``: a path polyline that starts at the anchor, passes through every waypoint
and runs on straight past the last one (so a lookahead near the end still has a point),
and a speed profile v(t) from the waypoint spacing. At each simulation step ``control``
returns the front-wheel angle and acceleration for highway-env's kinematic bicycle
(reference point at the box centre, rear/front half-lengths L/2), all in the world frame
(steering positive = turn left).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eval.closed_loop.config import TrackerConfig

_EPS = 1e-9


@dataclass
class Reference:
    """A plan prepared for tracking (world frame).

    path: (P, 2) polyline, m; s: (P,) cumulative arc length, m; profile_t: (M,) s,
    profile_v: (M,) m/s, the speed profile (piecewise linear in time since the anchor).
    """

    path: np.ndarray
    s: np.ndarray
    profile_t: np.ndarray
    profile_v: np.ndarray


def reference_from_plan(waypoints: np.ndarray, anchor_pose: np.ndarray, anchor_speed: float, dt: float,
                        extension: float = 200.0) -> Reference:
    """Build a Reference from (T, 3) world waypoints at t = dt, 2 dt, ... after the anchor.

    ``anchor_pose`` (x, y, yaw) and ``anchor_speed`` (m/s) are the ego's state when planned;
    the path is extended ``extension`` metres past the last waypoint along its yaw.
    """
    waypoints = np.asarray(waypoints, dtype=np.float64)
    last = waypoints[-1]
    tail = last[:2] + extension * np.array([np.cos(last[2]), np.sin(last[2])])
    path = np.vstack([anchor_pose[None, :2], waypoints[:, :2], tail[None]])
    step = np.diff(path, axis=0)
    seg = np.linalg.norm(step, axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    # Segment k (waypoint k-1 -> k) is driven at its mean speed, best placed at its mid time. A segment that points
    # backwards (against the ego's heading at the anchor: a plan at standstill whose waypoints jitter or curl back)
    # is a speed of 0, not |segment| / dt forwards - the ego cannot reverse, and driving such a plan's length
    # forwards at full lock turned a stopped ego into the car it stood behind. A 6 s highway plan never turns by
    # 90 degrees, so every other plan keeps its profile exactly.
    n = len(waypoints)
    forward = step[:n, 0] * np.cos(anchor_pose[2]) + step[:n, 1] * np.sin(anchor_pose[2]) >= 0.0
    seg_speed = np.where(forward, seg[:n], 0.0) / dt
    profile_t = np.concatenate([[0.0], (np.arange(n) + 0.5) * dt])
    profile_v = np.concatenate([[float(anchor_speed)], seg_speed])
    return Reference(path=path, s=s, profile_t=profile_t, profile_v=profile_v)


def project_on_path(path: np.ndarray, s: np.ndarray, xy: np.ndarray) -> tuple[float, float]:
    """Arc length of the closest point of polyline ``path`` (P, 2) to ``xy`` (2,), and the distance, m."""
    a, b = path[:-1], path[1:]
    ab = b - a
    denom = np.maximum((ab * ab).sum(axis=1), _EPS)
    u = np.clip(((xy - a) * ab).sum(axis=1) / denom, 0.0, 1.0)
    foot = a + u[:, None] * ab
    d = np.linalg.norm(foot - xy, axis=1)
    i = int(np.argmin(d))
    return float(s[i] + u[i] * (s[i + 1] - s[i])), float(d[i])


def point_at(path: np.ndarray, s: np.ndarray, at: float) -> np.ndarray:
    """The point of polyline ``path`` at arc length ``at`` (clamped to the polyline), (2,)."""
    at = float(np.clip(at, s[0], s[-1]))
    return np.array([np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])])


def speed_target(ref: Reference, t: float) -> float:
    """Speed (m/s) of the profile at ``t`` s after the anchor (held past its last point)."""
    return float(np.interp(t, ref.profile_t, ref.profile_v))


def steering_for_curvature(curvature: float, length: float) -> float:
    """Front-wheel angle giving path ``curvature`` (1/m) in highway-env's bicycle model.

    There the yaw rate is v sin(beta) / (L/2) with beta = atan(tan(delta) / 2), so the
    curvature of the centre's path is 2 sin(beta) / L.
    """
    beta = np.arcsin(np.clip(curvature * length / 2.0, -1.0, 1.0))
    return float(np.arctan(2.0 * np.tan(beta)))


def control(ref: Reference, pose: np.ndarray, speed: float, t: float, length: float,
            cfg: TrackerConfig, previous_accel: float | None = None, dt: float = 0.1) -> tuple[float, float]:
    """(steering rad, acceleration m/s^2) to follow ``ref`` from world ``pose`` at ``t`` s after its anchor.

    Pure pursuit: aim at the path point ``max(lookahead_min, lookahead_time * v)`` ahead of
    the ego's projection; the arc through it has curvature 2 y_local / d^2. Speed: P control
    towards the profile ``speed_preview`` s ahead; with the preview equal to 1 / ``speed_gain``
    a speed ramp is followed without steady-state lag. No feed-forward of the profile's slope:
    right after a replan that slope also holds the plan's correction of the ego's position
    error, which the P term handles. With ``previous_accel`` (the last command, m/s^2) and
    ``cfg.max_jerk`` > 0 the command moves from it by at most ``max_jerk * dt`` (``dt`` s
    per step): a replan's new speed profile would otherwise step the acceleration, the
    jerk the comfort metric measures. With ``cfg.emergency_decel`` > 0 a command braking harder than that (the
    plan brakes beyond the comfort bound: comfort is lost anyway) is not jerk-limited on its way down: from 28 m/s
    the 4 m/s^3 ramp to -6 m/s^2 took 1.5 s, and the tracked expert hit a stopped car its rollout stopped 11 m short
    of. With ``cfg.max_lat_accel`` > 0 the arc's curvature is clipped to
    ``max_lat_accel / v^2``: the bicycle's lateral acceleration v * yaw rate is v^2 times the centre's path
    curvature, so a plan that moves sideways faster than that is followed at that lateral acceleration (later).
    """
    lookahead = max(cfg.lookahead_min, cfg.lookahead_time * max(speed, 0.0))
    s_ego, _ = project_on_path(ref.path, ref.s, pose[:2])
    target = point_at(ref.path, ref.s, s_ego + lookahead)
    dx, dy = target - pose[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    local_y = -s * dx + c * dy
    dist2 = max(dx * dx + dy * dy, _EPS)
    curvature = 2.0 * local_y / dist2
    if cfg.max_lat_accel > 0:
        bound = cfg.max_lat_accel / max(speed * speed, _EPS)
        curvature = float(np.clip(curvature, -bound, bound))
    steering = steering_for_curvature(curvature, length)
    steering = float(np.clip(steering, -cfg.max_steering, cfg.max_steering))
    accel = cfg.speed_gain * (speed_target(ref, t + cfg.speed_preview) - speed)
    emergency = 0 < cfg.emergency_decel < -accel
    if previous_accel is not None and cfg.max_jerk > 0:
        step = cfg.max_jerk * dt
        accel = float(np.clip(accel, -np.inf if emergency else previous_accel - step, previous_accel + step))
    accel = float(np.clip(accel, -cfg.max_decel, cfg.max_accel))
    return steering, accel
