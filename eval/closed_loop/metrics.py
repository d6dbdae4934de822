"""Closed-loop figures exactly as METRICS.md "Closed loop" defines them.

Per episode (``episode_metrics``): collided and when, off-road time, distance travelled
along the road, mean speed, lane changes, minimum time-to-collision to the leader,
comfort within nuPlan's bounds (derivatives by a Savitzky-Golay filter, as nuPlan
computes them) and planner fallbacks.

Per driver (``aggregate``): collision rate with a 95% Wilson interval, mean speed, mean
progress, off-road rate, comfort rate and the nuPlan-style score: per episode
``[no collision] x [stays on road] x [progress ratio >= 0.2]`` times the weighted mean of
(progress ratio to the expert on the same seed, weight 5; TTC >= 0.95 s at every step,
weight 5; comfortable, weight 2), averaged over episodes.
"""

from __future__ import annotations

import math
from math import factorial
from typing import Any

import numpy as np

from drivebet.road import RoadGeometry, lane_changes
from eval.closed_loop.config import MetricsConfig
from eval.closed_loop.harness import EpisodeLog


def wilson_interval(successes: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (``z`` = 1.96: 95%); (0, 1) when n = 0."""
    if n <= 0:
        return 0.0, 1.0
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / denom
    # At 0 or n successes the bound is exactly 0 or 1; rounding would leave ~1e-17.
    lo = 0.0 if successes == 0 else max(0.0, centre - half)
    hi = 1.0 if successes == n else min(1.0, centre + half)
    return lo, hi


def savgol_matrix(window: int, order: int, deriv: int) -> np.ndarray:
    """(window, window) M: row j, dotted with ``window`` equally spaced samples, is the ``deriv``-th
    derivative (per sample step) at sample j of their least-squares polynomial of degree ``order``."""
    z = np.arange(window, dtype=np.float64) - window // 2
    powers = np.arange(order + 1)
    fit = np.linalg.pinv(z[:, None] ** powers[None, :])                    # (order+1, window)
    scale = np.array([factorial(p) / factorial(p - deriv) if p >= deriv else 0.0 for p in powers])
    evaluate = scale[None, :] * z[:, None] ** np.maximum(powers - deriv, 0)[None, :]
    return evaluate @ fit


def savgol_derivative(x: np.ndarray, dt: float, window: int, order: int, deriv: int) -> np.ndarray:
    """``deriv``-th time derivative of the series ``x`` (F,) sampled every ``dt`` s, Savitzky-Golay.

    Interior samples use the centred window; the first/last half-window use the polynomial
    fitted to the first/last full window (scipy's ``mode="interp"``). A series shorter than
    the window uses the longest odd window that fits; below 3 samples the derivative is 0.
    """
    x = np.asarray(x, dtype=np.float64)
    n = len(x)
    window = min(window, n if n % 2 else n - 1)
    if window < 3:
        return np.zeros(n)
    order = min(order, window - 1)
    if deriv > order:
        return np.zeros(n)
    m = savgol_matrix(window, order, deriv) / dt ** deriv
    half = window // 2
    out = np.empty(n)
    out[half:n - half] = np.lib.stride_tricks.sliding_window_view(x, window) @ m[half]
    out[:half] = m[:half] @ x[:window]
    out[n - half:] = m[half + 1:] @ x[n - window:]
    return out


def comfort(state: np.ndarray, dt: float, cfg: MetricsConfig) -> dict[str, Any]:
    """nuPlan comfort of a (F, 4) world x, y, yaw, speed series sampled every ``dt`` s.

    Longitudinal acceleration = d speed/dt, jerk = d^2 speed/dt^2, yaw rate = d yaw/dt
    (unwrapped), lateral acceleration = speed * yaw rate. Comfortable = every sample within
    bounds. Returns the extremes and the verdict. With ``cfg.comfort_edges`` "skip" only the samples
    a centred window fits are judged (all but the first and last half-window, 0.7 s each); "fit"
    judges those too, from the first / last window's polynomial (scipy's ``mode="interp"``, nuPlan's),
    which read a 4 m/s^2 lane change begun at t = 0 as 7.3 and the spawn's braking as the ego's (session 27).
    """
    w, o = cfg.derivative_window, cfg.derivative_order
    speed = state[:, 3]
    lon_acc = savgol_derivative(speed, dt, w, o, 1)
    jerk = savgol_derivative(speed, dt, w, o, 2)
    yaw_rate = savgol_derivative(np.unwrap(state[:, 2]), dt, w, o, 1)
    lat_acc = speed * yaw_rate
    if cfg.comfort_edges == "skip" and len(state) >= w:   # judged only where the filter's centred window fits
        keep = slice(w // 2, len(state) - w // 2)
        lon_acc, jerk, yaw_rate, lat_acc = lon_acc[keep], jerk[keep], yaw_rate[keep], lat_acc[keep]
    ok = {
        "lon_accel": bool(np.all((lon_acc >= cfg.min_lon_accel) & (lon_acc <= cfg.max_lon_accel))),
        "lat_accel": bool(np.all(np.abs(lat_acc) <= cfg.max_abs_lat_accel)),
        "yaw_rate": bool(np.all(np.abs(yaw_rate) <= cfg.max_abs_yaw_rate)),
        "lon_jerk": bool(np.all(np.abs(jerk) <= cfg.max_abs_lon_jerk)),
    }
    return {
        "comfortable": all(ok.values()),
        "within": ok,
        "min_lon_accel": float(lon_acc.min()),
        "max_lon_accel": float(lon_acc.max()),
        "max_abs_lat_accel": float(np.abs(lat_acc).max()),
        "max_abs_yaw_rate": float(np.abs(yaw_rate).max()),
        "max_abs_lon_jerk": float(np.abs(jerk).max()),
    }


def count_lane_changes(events: np.ndarray, hold_steps: int) -> int:
    """Lane changes from per-step crossing events (+1 left, -1 right, 0 none; ``drivebet.road.lane_changes``).

    The ego's lane, relative to its start, is the running sum of the events. A lane it
    holds for fewer than ``hold_steps`` steps (a wobble across a lane line and back) does
    not count, except the first and the last; the changes are the lane differences
    between consecutive lanes that count.
    """
    level = np.concatenate([[0], np.cumsum(events)])
    starts = np.flatnonzero(np.concatenate([[True], level[1:] != level[:-1]]))
    lengths = np.diff(np.concatenate([starts, [len(level)]]))
    keep = lengths >= hold_steps
    keep[0] = keep[-1] = True
    return int(np.abs(np.diff(level[starts][keep])).sum())


NOT_AT_FAULT = ("rear", "side_in")     # the collision kinds that do not count against the ego


def collision_kind(states: np.ndarray, dt: float, lane_heading: float, partner: np.ndarray | None,
                   cfg: MetricsConfig, ego_length: float | None = None) -> str:
    """What kind of collision the ego had (METRICS.md's at-fault rule: nuPlan's simplified to a highway).

    ``states`` (K, 4) the ego's world x, y, yaw, speed every ``dt`` s up to the collision (the last row),
    ``lane_heading`` the direction of its lane there (rad), ``partner`` the (7,) box x, y, yaw, vx, vy, length,
    width it hit (None: ``"unknown"``), ``ego_length`` its length (m; None: no side rule). ``"lane_change"``: the
    ego moved across its lane faster than ``at_fault_lane_keep_mps``. Otherwise, keeping its lane: ``"rear"``, hit
    from behind (the partner's centre behind the ego's), or ``"rear_braking"`` where the ego braked harder than
    the comfort bound ``min_lon_accel`` in the last ``at_fault_window_s`` s; ``"front"``, the partner's centre
    ahead of its front bumper (or anywhere ahead of its centre without ``ego_length``); ``"side_in"``, hit from the
    side by a partner moving across the lane towards it faster than ``at_fault_lane_keep_mps`` (a car changing
    lanes into it: nuPlan's lateral collisions count only while the ego is in two lanes); ``"side"``, the rest.
    The kinds in ``NOT_AT_FAULT`` are not the ego's fault.
    """
    x, y, yaw, speed = (float(v) for v in states[-1])
    if partner is None:
        return "unknown"
    if abs(speed * np.sin(yaw - lane_heading)) > cfg.at_fault_lane_keep_mps:
        return "lane_change"
    rel_x = np.cos(yaw) * (partner[0] - x) + np.sin(yaw) * (partner[1] - y)     # m ahead of the ego's centre
    if rel_x < 0.0:
        recent = states[-(round(cfg.at_fault_window_s / dt) + 1):, 3]
        braked = len(recent) > 1 and float(np.min(np.diff(recent))) / dt < cfg.min_lon_accel
        return "rear_braking" if braked else "rear"
    if ego_length is None or rel_x > 0.5 * ego_length:
        return "front"
    nx, ny = -np.sin(lane_heading), np.cos(lane_heading)                          # the lane's left normal
    side = nx * (partner[0] - x) + ny * (partner[1] - y)                          # m left of the ego's centre
    across = nx * partner[3] + ny * partner[4]                                    # partner's speed to the left
    return "side_in" if -np.sign(side) * across > cfg.at_fault_lane_keep_mps else "side"


def collision_at_fault(states: np.ndarray, dt: float, lane_heading: float, partner: np.ndarray | None,
                       cfg: MetricsConfig, ego_length: float | None = None) -> bool:
    """Whether a collision counts against the ego: its ``collision_kind`` is not in ``NOT_AT_FAULT``."""
    return collision_kind(states, dt, lane_heading, partner, cfg, ego_length) not in NOT_AT_FAULT


def episode_metrics(log: EpisodeLog, cfg: MetricsConfig, geometry: RoadGeometry | None = None) -> dict[str, Any]:
    """Per-episode figures of METRICS.md from an EpisodeLog (JSON-ready; TTC None when never defined)."""
    geometry = geometry or RoadGeometry(log.road)
    dt = float(log.t[1] - log.t[0]) if len(log.t) > 1 else 0.1
    xy, yaw, speed = log.state[:, :2], log.state[:, 2], log.state[:, 3]
    on_road = geometry.on_road(xy)
    lane = geometry.project(xy, yaw)
    # Distance along the road: each step's displacement projected on the lane direction where it starts.
    direction = np.stack([np.cos(lane["heading"][:-1]), np.sin(lane["heading"][:-1])], axis=1)
    progress = float((np.diff(xy, axis=0) * direction).sum())
    events = lane_changes(geometry, xy[:, None], yaw[:, None], np.ones((len(xy), 1), dtype=bool))[:, 0]
    min_ttc = float(np.min(log.ttc))
    kind = (collision_kind(log.state, dt, float(lane["heading"][-1]), log.partner, cfg,
                           None if log.ego_size is None else float(log.ego_size[0])) if log.crashed else None)
    return {
        "driver": log.driver,
        "env_id": log.env_id,
        "episode": log.episode,
        "env_seed": log.env_seed,
        "end": log.end,
        "duration_s": float(log.t[-1]),
        "collided": log.crashed,
        "collision_time_s": None if not log.crashed else round(float(log.crash_time), 6),
        "at_fault": kind is not None and kind not in NOT_AT_FAULT,
        "collision_kind": kind,
        "events": log.events,
        "off_road": bool((~on_road).any()),
        "off_road_s": float((~on_road).sum() * dt),
        "progress_m": progress,
        "mean_speed": float(speed.mean()),
        "lane_changes": count_lane_changes(events, round(cfg.lane_change_hold_s / dt)),
        "min_ttc_s": None if math.isinf(min_ttc) else min_ttc,
        "ttc_ok": bool(min_ttc >= cfg.ttc_threshold),
        "comfort": comfort(log.state, dt, cfg),
        "replans": log.replans,
        "fallbacks": log.fallbacks,
        "plan_s": log.plan_s,
        "sim_s": log.sim_s,
        "wall_s": log.wall_s,
        "steps": len(log.t) - 1,
    }


def progress_ratio(progress: float, expert_progress: float) -> float:
    """Progress relative to the expert's on the same seed, clipped to [0, 1].

    Where the expert made under 1 m of progress there is nothing to compare with and the
    ratio is 1, as nuPlan does below its minimum progress.
    """
    if expert_progress < 1.0:
        return 1.0
    return float(np.clip(progress / expert_progress, 0.0, 1.0))


def episode_score(m: dict[str, Any], expert_progress: float, cfg: MetricsConfig) -> dict[str, float]:
    """nuPlan-style score of one episode's metrics ``m`` against the expert's progress on its seed."""
    ratio = progress_ratio(m["progress_m"], expert_progress)
    multiplier = float(not m["collided"]) * float(not m["off_road"]) * float(ratio >= cfg.min_progress_ratio)
    weights = cfg.weight_progress + cfg.weight_ttc + cfg.weight_comfort
    weighted = (cfg.weight_progress * ratio + cfg.weight_ttc * float(m["ttc_ok"])
                + cfg.weight_comfort * float(m["comfort"]["comfortable"])) / weights
    return {"progress_ratio": ratio, "multiplier": multiplier, "weighted": weighted, "score": multiplier * weighted}


def aggregate(episodes: list[dict[str, Any]], expert_progress: dict[int, float] | None,
              cfg: MetricsConfig) -> dict[str, Any]:
    """Aggregate figures of one driver's episodes; ``expert_progress`` maps episode -> expert progress (m).

    Each episode dict gets its ``score`` entry (when the expert's progress is given).
    """
    n = len(episodes)
    collisions = sum(m["collided"] for m in episodes)
    lo, hi = wilson_interval(collisions, n, cfg.wilson_z)
    replans = sum(m["replans"] for m in episodes)
    out: dict[str, Any] = {
        "episodes": n,
        "collisions": collisions,
        "collision_rate": collisions / n if n else 0.0,
        "collision_rate_ci95": [lo, hi],
        "at_fault_collisions": sum(m["at_fault"] for m in episodes),
        "at_fault_rate": sum(m["at_fault"] for m in episodes) / n if n else 0.0,
        "mean_speed": float(np.mean([m["mean_speed"] for m in episodes])),
        "mean_progress_m": float(np.mean([m["progress_m"] for m in episodes])),
        "off_road_rate": float(np.mean([m["off_road"] for m in episodes])),
        "mean_off_road_s": float(np.mean([m["off_road_s"] for m in episodes])),
        "comfort_rate": float(np.mean([m["comfort"]["comfortable"] for m in episodes])),
        "ttc_ok_rate": float(np.mean([m["ttc_ok"] for m in episodes])),
        "mean_lane_changes": float(np.mean([m["lane_changes"] for m in episodes])),
        "fallbacks": sum(m["fallbacks"] for m in episodes),
        "fallback_rate": sum(m["fallbacks"] for m in episodes) / replans if replans else 0.0,
        "mean_duration_s": float(np.mean([m["duration_s"] for m in episodes])),
    }
    if expert_progress is not None:
        for m in episodes:
            m["score"] = episode_score(m, expert_progress[m["episode"]], cfg)
        out["score"] = float(np.mean([m["score"]["score"] for m in episodes]))
        out["mean_progress_ratio"] = float(np.mean([m["score"]["progress_ratio"] for m in episodes]))
    return out
