"""Multimodality of K sampled plans per sample (METRICS.md): minADE_K, minFDE_K, miss rate, diversity.

Shapes: B samples, S sampled plans, T waypoints; positions in metres, ego frame.
"""

from __future__ import annotations

import numpy as np

from eval.metrics.l2 import displacement


def ade_fde(plans: np.ndarray, target: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-plan average and final displacement, m.

    plans (B, S, T, >=2), target (B, T, >=2), mask (B, T) -> ade (B, S), fde (B, S).
    ADE averages over valid waypoints (NaN for a sample without any); FDE is the error at
    the last waypoint (the 6 s horizon), NaN where that waypoint is invalid.
    """
    dist = displacement(plans, np.asarray(target)[:, None])                  # (B, S, T)
    m = np.asarray(mask, dtype=bool)[:, None, :]
    count = m.sum(axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ade = np.where(count > 0, np.where(m, dist, 0.0).sum(axis=-1) / np.maximum(count, 1), np.nan)
    fde = np.where(m[..., -1], dist[..., -1], np.nan)
    return ade, fde


def endpoint_diversity(plans: np.ndarray) -> np.ndarray:
    """Mean pairwise distance between the S plans' final waypoints, m: (B, S, T, >=2) -> (B,).

    NaN when S < 2 (no pair to compare).
    """
    end = np.asarray(plans, dtype=np.float64)[:, :, -1, :2]                 # (B, S, 2)
    s = end.shape[1]
    if s < 2:
        return np.full(end.shape[0], np.nan)
    i, j = np.triu_indices(s, k=1)
    d = end[:, i] - end[:, j]
    return np.hypot(d[..., 0], d[..., 1]).mean(axis=1)


def code_entropy(codes: np.ndarray) -> float:
    """Shannon entropy, bits, of the empirical distribution of integer codes (any shape)."""
    _, counts = np.unique(np.asarray(codes).ravel(), return_counts=True)
    if counts.sum() == 0:
        return float("nan")
    p = counts / counts.sum()
    return float(-(p * np.log2(p)).sum())
