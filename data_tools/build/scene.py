"""A scene's agent table as dense (frames x agents) arrays, and road geometries reused across scenes."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pandas as pd

from drivebet.errors import DataError
from drivebet.road import RoadGeometry
from drivebet.scenelog import Road

STATE_COLUMNS = ("x", "y", "yaw", "speed", "vx", "vy", "length", "width")


@dataclass
class DenseScene:
    """A scene's agent table gathered into (frames F x agents N) arrays.

    state (F, N, 8) float64 in ``STATE_COLUMNS`` order (world frame), agent_type (F, N) int8,
    lane_id (F, N) int32, valid (F, N) bool (agent present at that frame), agent_ids (N,);
    refused_wish (F, N) int8 (the scene log's optional column: 0 none, 1 left, 2 right; None when the
    table has no such column, i.e. 0 everywhere).
    """

    agent_ids: np.ndarray
    state: np.ndarray
    agent_type: np.ndarray
    lane_id: np.ndarray
    valid: np.ndarray
    refused_wish: np.ndarray | None = None

    @property
    def n_frames(self) -> int:
        return self.valid.shape[0]

    def rows(self, frame: np.ndarray, col: np.ndarray) -> np.ndarray:
        """``state[frame, col]`` (..., 8) for index arrays of one shape, by a take of whole rows of the
        flat (F * N, 8) state (several times faster than numpy's multi-array indexing)."""
        return np.take(self.state.reshape(-1, self.state.shape[2]), frame * self.state.shape[1] + col, axis=0)

    @functools.cached_property
    def _xy(self) -> np.ndarray:
        return np.ascontiguousarray(self.state[..., 0:2]).reshape(-1, 2)

    def xy(self, frame: np.ndarray, col: np.ndarray) -> np.ndarray:
        """``state[frame, col, 0:2]`` (..., 2), from a contiguous copy of the positions made on first use."""
        return np.take(self._xy, frame * self.state.shape[1] + col, axis=0)

    def columns_of(self, ids: list[int] | np.ndarray) -> np.ndarray:
        """Column indices of the agent ids that appear in the scene (absent ones are skipped)."""
        ids = np.asarray(ids, dtype=np.int64)
        ids = ids[np.isin(ids, self.agent_ids)]
        return np.searchsorted(self.agent_ids, ids)

    def origin(self) -> np.ndarray:
        """(2,) the rounded mean position of every present agent state, m: GT tables are relative
        to it, so float32 keeps mm precision."""
        xy = self.state[..., 0:2][self.valid]
        return np.round(xy.mean(axis=0)) if len(xy) else np.zeros(2)

    def gt_table(self, g: int, n_steps: int, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The scene's GT table: (n_steps * N, 5) float32 boxes x, y, yaw, length, width at frames
        0, g, 2g, ... (row j * N + column; x, y relative to the origin ``o`` (2,), ``origin()``;
        frames past the end hold the last frame's values) and (n_steps * N,) bool: the agent
        exists at that frame."""
        frames = g * np.arange(n_steps)
        fc = np.minimum(frames, self.n_frames - 1)
        boxes = (self.state[fc][..., [0, 1, 2, 6, 7]] - np.array([o[0], o[1], 0.0, 0.0, 0.0])).astype(np.float32)
        valid = self.valid[fc] & (frames < self.n_frames)[:, None]
        return boxes.reshape(-1, 5), valid.ravel()

    def alive_columns(self) -> np.ndarray:
        """(F, Nmax) columns of the agents present at each frame, padded with -1."""
        nmax = max(int(self.valid.sum(axis=1).max(initial=0)), 1)
        order = np.argsort(~self.valid, axis=1, kind="stable")[:, :nmax]
        return np.where(np.take_along_axis(self.valid, order, axis=1), order, -1)


def dense_scene(df: pd.DataFrame, n_frames: int, where: str) -> DenseScene:
    """Gather a validated scene-log agent table into a ``DenseScene`` with at least ``n_frames`` frames."""
    frame = df["frame"].to_numpy(np.int64)
    if len(frame) and frame.min() < 0:
        row = int(np.argmin(frame))
        raise DataError(f"{where}: column 'frame' row {row} is {frame[row]}, must be >= 0")
    F = max(n_frames, int(frame.max(initial=-1)) + 1)
    agent_ids, col = _unique_ids(df["agent_id"].to_numpy(np.int64))
    N = len(agent_ids)
    cell = frame * N + col                                                    # row -> flat (frame, column)
    state = np.zeros((F * N, len(STATE_COLUMNS)))
    state[cell] = df[list(STATE_COLUMNS)].to_numpy(np.float64)
    agent_type = np.zeros(F * N, dtype=np.int8)
    agent_type[cell] = df["agent_type"].to_numpy(np.int8)
    lane_id = np.full(F * N, -1, dtype=np.int32)
    lane_id[cell] = df["lane_id"].to_numpy(np.int32)
    valid = np.zeros(F * N, dtype=bool)
    valid[cell] = True
    refused = None
    if "refused_wish" in df.columns:
        refused = np.zeros(F * N, dtype=np.int8)
        refused[cell] = df["refused_wish"].to_numpy(np.int8)
        refused = refused.reshape(F, N)
    return DenseScene(agent_ids, state.reshape(F, N, len(STATE_COLUMNS)), agent_type.reshape(F, N), lane_id.reshape(F, N),
                      valid.reshape(F, N), refused)


def _unique_ids(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(ids, return_inverse=True)`` of agent ids (n,) int64 >= 0: by a presence table
    when the ids are dense enough (no sort), else by sorting."""
    top = int(ids.max(initial=-1)) + 1
    if top > 4 * len(ids) + 1024:
        return np.unique(ids, return_inverse=True)
    present = np.zeros(top, bool)
    present[ids] = True
    return np.flatnonzero(present), (np.cumsum(present) - 1)[ids]


_GEOMETRIES: dict[tuple, RoadGeometry] = {}   # the last roads' geometries, by content
_GEOMETRIES_KEPT = 8


def road_geometry(road: Road) -> RoadGeometry:
    """The ``RoadGeometry`` of a road, reused for scenes on an identical road (every highway-env
    episode of one environment has the same road; a geometry holds no per-scene state)."""
    key = tuple((ln.lane_id, ln.width, ln.name, np.asarray(ln.centerline, np.float64).tobytes()) for ln in road.lanes)
    if key not in _GEOMETRIES:
        if len(_GEOMETRIES) >= _GEOMETRIES_KEPT:
            del _GEOMETRIES[next(iter(_GEOMETRIES))]
        _GEOMETRIES[key] = RoadGeometry(road)
    return _GEOMETRIES[key]

