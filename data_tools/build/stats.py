"""Normalisation statistics of the train split (the manifest's ``stats``), in blocks with numpy's bits."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import numpy as np

from drivebet.lane_ends import LANE_END_FEATURES, LANE_END_STD_FLOOR
from drivebet.normalize import OPTIONAL_STATS

STATS_ROWS = 4096  # train samples per block of the statistics: float64 temporaries of a few MB
OPTIONAL_STD_FLOOR = 0.1  # m, m/s: lane points / gaps that barely vary in training must not blow up


def _position_stats(x: np.ndarray, mask: np.ndarray, floor: float) -> dict[str, list]:
    """Mean and std (floored at ``floor``) per position over the samples where ``mask``:
    x (B, *pos, F), mask (B, *pos) -> lists of shape (*pos, F)."""
    def blocks(mean: np.ndarray | None = None) -> Iterator[np.ndarray]:
        buf = np.empty((min(len(x), STATS_ROWS) + 1, *x.shape[1:]))
        for i in range(0, max(len(x), 1), STATS_ROWS):
            v, m = x[i:i + STATS_ROWS], np.asarray(mask[i:i + STATS_ROWS])[..., None]
            out = buf[:len(v) + 1]
            if mean is None:            # v * m, in float64
                np.multiply(v, m, out=out[1:])
            else:                       # ((v - mean) ** 2) * m
                np.subtract(v, mean, out=out[1:])
                np.square(out[1:], out=out[1:])
                np.multiply(out[1:], m, out=out[1:])
            yield out

    count = np.maximum(np.asarray(mask)[..., None].sum(axis=0), 1)
    mean = _row_sum(blocks()) / count
    std = np.sqrt(_row_sum(blocks(mean)) / count)
    return {"mean": mean.tolist(), "std": np.maximum(std, floor).tolist()}


def _stats(x: np.ndarray, mask: np.ndarray, floor: float | np.ndarray = 1e-3) -> dict[str, list]:
    """Per-feature mean and std (floored at ``floor``, one or per feature) over the rows where ``mask``; x (..., F)
    or (B, T, 3)."""
    def blocks(mean: np.ndarray | None = None) -> Iterator[np.ndarray]:
        per_row = int(np.prod(mask.shape[1:], dtype=np.int64))
        buf = np.empty((min(len(x), STATS_ROWS) * per_row + 1, *x.shape[mask.ndim:]))
        for i in range(0, max(len(x), 1), STATS_ROWS):
            v = x[i:i + STATS_ROWS][mask[i:i + STATS_ROWS]]
            out = buf[:len(v) + 1]
            if mean is None:            # v in float64
                out[1:] = v
            else:                       # (v - mean) ** 2
                np.subtract(v, mean, out=out[1:])
                np.square(out[1:], out=out[1:])
            yield out

    n = int(np.count_nonzero(mask))
    if n == 0:
        mean, std = np.zeros(x.shape[mask.ndim:]), np.ones(x.shape[mask.ndim:])
    else:   # numpy's mean and std: sum / n, then sqrt(sum of squared deviations / n)
        mean = _row_sum(blocks()) / n
        std = np.maximum(np.sqrt(_row_sum(blocks(mean)) / n), floor)
    return {"mean": mean.tolist(), "std": std.tolist()}


def _row_sum(blocks: Iterator[np.ndarray]) -> np.ndarray:
    """The axis-0 sum of the blocks' concatenation, one block at a time, with the bits of numpy's sum of
    the whole (numpy adds the rows of a C-ordered array one after another into each output element,
    starting from 0, so each block continues from the previous blocks' total). Each block comes with a
    free first row (rows 1.. hold the block): the running total goes there, and the block plus it is
    summed, without a copy of the block."""
    total = None
    for b in blocks:
        if total is None:
            total = b[1:].sum(axis=0)
        else:
            b[0] = total
            total = b.sum(axis=0)
    return total


def ego_state_floor(names: list[str]) -> np.ndarray:
    """The std floor of each ego_state column ``names``: 1e-3, ``LANE_END_STD_FLOOR`` m for the lane-end columns
    (a train split where no lane ends would otherwise turn a lane end ahead into thousands of stds)."""
    ends = {n for n, _ in LANE_END_FEATURES}
    return np.array([LANE_END_STD_FLOOR if n in ends else 1e-3 for n in names])


def train_stats(train: dict[str, np.ndarray], ego_floor: float | np.ndarray = 1e-3) -> dict[str, Any]:
    """Normalisation statistics of the train split (see drivebet/samples.py and contracts); ``ego_floor``: the
    ego_state std floor (``ego_state_floor``)."""
    n = len(train["ego_state"])
    return {
        "ego_history": _stats(train["ego_history"], train["ego_history_mask"]),
        "ego_state": _stats(train["ego_state"], np.ones(n, dtype=bool), ego_floor),
        "objects": _stats(train["objects"], train["objects_mask"]),
        "target": _position_stats(train["target"], train["target_mask"], 1e-3),
        **{k: _position_stats(train[k], train[m], OPTIONAL_STD_FLOOR) for k, m in OPTIONAL_STATS.items() if k in train},
    }

