"""L2 displacement error of planned waypoints, in the two public conventions (METRICS.md).

Waypoints k = 1..T at t_k = k * dt in the ego frame at the anchor. ``L2 at t`` (UniAD) is
the mean over samples of the x, y distance at waypoint k; ``L2 averaged up to t`` (ST-P3,
VAD, AD-MLP) is the mean of those per-waypoint figures over k <= t / dt. Every mean is
taken over valid (unmasked) waypoints only.
"""

from __future__ import annotations

import numpy as np

from drivebet.errors import ConfigError


def displacement(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Euclidean x, y distance, m: pred (..., T, >=2) and target (..., T, >=2) -> (..., T)."""
    d = np.asarray(pred, dtype=np.float64)[..., :2] - np.asarray(target, dtype=np.float64)[..., :2]
    return np.hypot(d[..., 0], d[..., 1])


def masked_mean(values: np.ndarray, mask: np.ndarray, axis: int = 0) -> np.ndarray:
    """Mean of ``values`` over ``axis`` where ``mask`` is True; NaN where nothing is valid."""
    mask = np.asarray(mask, dtype=bool)
    total = np.where(mask, values, 0.0).sum(axis=axis)
    count = mask.sum(axis=axis)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def l2_at_t(dist: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """UniAD convention: (B, T) distances, (B, T) validity -> (T,) mean L2 per waypoint, m."""
    return masked_mean(dist, mask, axis=0)


def average_up_to(per_waypoint: np.ndarray) -> np.ndarray:
    """ST-P3 / VAD convention: (T,) per-waypoint figures -> (T,) mean over waypoints 1..k.

    Waypoints with no valid sample (NaN) are left out of the mean.
    """
    per_waypoint = np.asarray(per_waypoint, dtype=np.float64)
    ok = np.isfinite(per_waypoint)
    total = np.cumsum(np.where(ok, per_waypoint, 0.0))
    count = np.cumsum(ok)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def horizon_indices(horizons_s: list[float] | tuple[float, ...], dt: float, num_waypoints: int) -> list[int]:
    """0-based waypoint index of each horizon (t = (index + 1) * dt); ConfigError if off the grid."""
    out = []
    for h in horizons_s:
        k = round(h / dt)
        if k < 1 or abs(k * dt - h) > 1e-6 or k > num_waypoints:
            raise ConfigError(f"horizons_s: {h} s is not one of the {num_waypoints} waypoint times "
                              f"{dt}, {2 * dt}, ..., {num_waypoints * dt} s")
        out.append(k - 1)
    return out
