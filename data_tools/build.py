"""Scene logs -> samples (``drivebet data build``).

For every scene: anchors every ``anchor_interval_s`` for every ego candidate that exists
at the anchor and has valid waypoints up to ``min_future_s``; the observation from
``drivebet.observation.build_observation``; the command (keep / left / right) from the
ego's lane changes during the future horizon; the T-waypoint target (x, y, yaw) in the
ego frame with a validity mask; the future boxes of the ``max_gt_agents`` agents nearest
at the anchor (within ``gt_range``) at each waypoint time, for evaluation. Those boxes are
stored as each scene's table of agent boxes (one block of rows per step of g frames, g = gcd of
the anchor and waypoint strides, one row per agent) plus per sample the rows its slots read and
the ego pose that takes them to the ego frame (``drivebet.samples``, format 2): a sample costs
~1.2 kB instead of ~9 kB, and ``load_samples`` gives the same dense boxes as before.

Partial futures: with the default ``min_future_s`` = ``future_s`` only anchors with a full
future are kept; a smaller value keeps anchors with a shorter (masked) future.
Crashes: with ``exclude_crash`` the recorded ego of a crashed scene is not used as an ego
from its crash frame on, so no target contains a crash. Perturbed driving (recovery data,
``SceneMeta.perturbed``): an anchor whose future horizon holds a perturbed frame of its ego
is not used, so targets show only the ego's own driving; its history may hold one.

Scenes are split into train / val / test (never samples): scenes are ranked by a hash of
(seed, scene id) and cut by the configured fractions; with three or more scenes every split
with a fraction > 0 gets at least one. ``--split NAME`` (fractions 1 for NAME, 0 for the
others) puts every scene into one split, e.g. a data set only evaluated on; with no train
samples the manifest's ``stats`` is null and training on the folder is refused. Vectorised: each scene's table is gathered into dense
(frames x agents) arrays once and every sample is built by indexing them. Two passes over
the scenes: the first validates every table and counts anchors (a bad file fails the build
before anything is written), the second fills per-split arrays memory-mapped in a scratch
folder beside the output, so the build's memory does not grow with the dataset.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import math
import shutil
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from drivebet import parallel
from drivebet.cliargs import add_set_argument, positive_int
from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import DataError
from drivebet.io import make_temp_dir
from drivebet.memory import keep_freed_memory
from drivebet.normalize import OPTIONAL_STATS
from drivebet.observation import (
    EGO_HISTORY_FEATURES,
    EGO_STATE_FEATURES,
    LANE_ROWS,
    NEIGHBOUR_SLOTS,
    OBJECT_FEATURES,
    ObservationConfig,
    WorldSnapshot,
    build_observation,
    neighbour_features,
    observation_features,
    to_ego_frame,
)
from drivebet.road import RoadGeometry, lane_changes, wrap_angle
from drivebet.samples import (
    ALL_ARRAYS,
    ARRAYS,
    COMMANDS,
    DENSE_GT_KEYS,
    GT_INDEX,
    OPTIONAL_ARRAYS,
    SPLITS,
    STORED,
    SplitWriter,
    commit_samples,
    dense_gt,
)
from drivebet.scenelog import Road, SceneMeta, read_scene_agents, read_scenes_index

STATE_COLUMNS = ("x", "y", "yaw", "speed", "vx", "vy", "length", "width")
_AGENT_FIELDS = np.array([0, 1, 2, 4, 5, 6, 7])  # STATE_COLUMNS -> WorldSnapshot.agents (x, y, yaw, vx, vy, length, width)

TARGET_FEATURES = [{"name": "x", "unit": "m, ego frame"}, {"name": "y", "unit": "m, ego frame"},
                   {"name": "yaw", "unit": "rad, ego frame"}]
BOX_FEATURES = TARGET_FEATURES + [{"name": "length", "unit": "m"}, {"name": "width", "unit": "m"}]


@dataclass
class SplitConfig:
    """Fractions of scenes per split."""

    train: float = 0.8
    val: float = 0.1
    test: float = 0.1

    def __post_init__(self) -> None:
        require(min(self.train, self.val, self.test) >= 0, "splits", "fractions must be >= 0")
        require(abs(self.train + self.val + self.test - 1.0) < 1e-6, "splits", "fractions must sum to 1")


@dataclass
class BuildConfig:
    """Everything ``drivebet data build`` uses (configs/samples.yaml)."""

    observation: ObservationConfig = field(default_factory=ObservationConfig)
    anchor_interval_s: float = 0.5    # time between anchors of one ego, s
    min_future_s: float = 6.0         # an anchor needs valid waypoints up to this horizon, s
    min_history_s: float = 0.0        # an anchor needs the ego to exist this long before it, s
    max_gt_agents: int = 32           # A: agents whose future boxes are stored for evaluation
    gt_range: float = 150.0           # m, only agents this close at the anchor are stored
    max_anchors_per_ego: int = 0      # 0 = all; else a seeded random subset per ego
    max_anchors_per_scene: int = 0    # 0 = all; else a seeded random subset per scene
    exclude_crash: bool = True        # no ego anchors whose future holds the recorded ego's crash
    splits: SplitConfig = field(default_factory=SplitConfig)
    seed: int = 0
    batch_size: int = 1024            # anchors per batch: small batches keep temporaries in cache

    def __post_init__(self) -> None:
        o = self.observation
        stride = self.anchor_interval_s / o.dt
        require(self.anchor_interval_s > 0 and abs(stride - round(stride)) < 1e-6, "anchor_interval_s",
                f"must be a positive multiple of observation.dt={o.dt}")
        require(0 < self.min_future_s <= o.future_s, "min_future_s", f"must be in (0, observation.future_s={o.future_s}]")
        kmin = self.min_future_s * o.future_hz
        require(abs(kmin - round(kmin)) < 1e-6, "min_future_s", "must be a multiple of 1/observation.future_hz")
        require(0 <= self.min_history_s <= o.history_s, "min_history_s", "must be in [0, observation.history_s]")
        require(self.max_gt_agents >= 1, "max_gt_agents", "must be >= 1")
        require(self.gt_range > 0, "gt_range", "must be > 0")
        require(self.max_anchors_per_ego >= 0 and self.max_anchors_per_scene >= 0, "max_anchors_per_ego",
                "caps must be >= 0 (0 = no cap)")
        require(self.batch_size >= 1, "batch_size", "must be >= 1")

    @property
    def anchor_stride(self) -> int:
        return round(self.anchor_interval_s / self.observation.dt)


@dataclass
class DenseScene:
    """A scene's agent table gathered into (frames F x agents N) arrays.

    state (F, N, 8) float64 in ``STATE_COLUMNS`` order (world frame), agent_type (F, N) int8,
    lane_id (F, N) int32, valid (F, N) bool (agent present at that frame), agent_ids (N,).
    """

    agent_ids: np.ndarray
    state: np.ndarray
    agent_type: np.ndarray
    lane_id: np.ndarray
    valid: np.ndarray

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
    return DenseScene(agent_ids, state.reshape(F, N, len(STATE_COLUMNS)), agent_type.reshape(F, N), lane_id.reshape(F, N),
                      valid.reshape(F, N))


def _unique_ids(ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``np.unique(ids, return_inverse=True)`` of agent ids (n,) int64 >= 0: by a presence table
    when the ids are dense enough (no sort), else by sorting."""
    top = int(ids.max(initial=-1)) + 1
    if top > 4 * len(ids) + 1024:
        return np.unique(ids, return_inverse=True)
    present = np.zeros(top, bool)
    present[ids] = True
    return np.flatnonzero(present), (np.cumsum(present) - 1)[ids]


def _scene_rng(seed: int, scene_id: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}/{scene_id}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


TRAIN_ONLY_SOURCES = ("dagger",)   # labels at a planner's own states: training data, never val/test


def train_only(meta: SceneMeta) -> bool:
    """Training data only, never val/test: a DAgger branch (``TRAIN_ONLY_SOURCES``), or a highway-env episode
    recorded with scripted cut-ins and slowdowns (``generator.events_seed``): traffic made aggressive on purpose,
    so the val and test splits stay natural driving and open-loop figures comparable with and without it."""
    return meta.source in TRAIN_ONLY_SOURCES or "events_seed" in meta.generator


def split_scenes(scene_ids: list[str], splits: SplitConfig, seed: int,
                 train_only: list[str] | None = None) -> dict[str, list[str]]:
    """Assign scenes to splits, deterministic in (seed, scene ids).

    Scenes are ranked by a hash of (seed, scene id); the first ``round(n * val)`` go to val,
    the next ``round(n * test)`` to test, the rest to train. With n >= 3 every split whose
    fraction is > 0 gets at least one scene (train keeps at least one unless its fraction is 0).
    ``train_only`` scenes (DAgger branches, scripted-event episodes: see ``train_only``) go to train and
    take no part in the ranking, so adding them leaves every other scene's split as it was: a DAgger
    round's test split is the round before's.
    """
    extra = sorted(set(train_only or ()))
    if extra:
        rest = split_scenes([s for s in scene_ids if s not in set(extra)], splits, seed)
        return {**rest, "train": sorted(rest["train"] + extra)}
    n = len(scene_ids)
    ranked = sorted(scene_ids, key=lambda s: hashlib.sha256(f"{seed}/{s}".encode()).hexdigest())
    n_val, n_test = round(n * splits.val), round(n * splits.test)
    if n >= 3:
        n_val = max(n_val, 1 if splits.val > 0 else 0)
        n_test = max(n_test, 1 if splits.test > 0 else 0)
    keep_train = 1 if splits.train > 0 else 0
    while n_val + n_test > n - keep_train and n_val + n_test > 0:
        if n_val >= n_test:
            n_val -= 1
        else:
            n_test -= 1
    return {"val": sorted(ranked[:n_val]), "test": sorted(ranked[n_val:n_val + n_test]),
            "train": sorted(ranked[n_val + n_test:])}


def _future_perturbed(meta: SceneMeta, dense: DenseScene, ego_cols: np.ndarray, af: np.ndarray,
                      cfg: BuildConfig) -> np.ndarray:
    """(A, E) bool: a frame in (anchor, anchor + future horizon] of ego candidate column ``ego_cols[e]``
    is perturbed (``SceneMeta.perturbed``), so that future is not the ego's own driving."""
    if not meta.perturbed:
        return np.zeros((len(af), len(ego_cols)), dtype=bool)
    F = dense.n_frames
    pert = np.zeros((F, len(ego_cols)), dtype=bool)
    pert[:meta.n_frames] = meta.perturbed_frames(dense.agent_ids[ego_cols])
    cum = np.concatenate([np.zeros((1, len(ego_cols)), np.int64), np.cumsum(pert, axis=0)])  # cum[f]: frames < f
    end = np.minimum(af + cfg.observation.future_stride * cfg.observation.future_steps, F - 1)
    return cum[end + 1] - cum[af + 1] > 0


def _select_anchors(meta: SceneMeta, dense: DenseScene, cfg: BuildConfig
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Anchor frames and ego columns of one scene.

    Returns anchor frame (B,), ego column (B,), ego column position in ``ego_cols`` (B,),
    and ``ego_valid`` (F, E): where each ego candidate may serve as ego.
    """
    o = cfg.observation
    F = dense.n_frames
    ego_cols = dense.columns_of(meta.ego_candidates)
    ego_valid = dense.valid[:, ego_cols].copy()
    if cfg.exclude_crash and meta.crashed and meta.crash_frame >= 0:
        ego_valid[meta.crash_frame:, np.isin(ego_cols, dense.columns_of([meta.recorded_ego]))] = False
    af = np.arange(0, F, cfg.anchor_stride)
    kmin = round(cfg.min_future_s * o.future_hz)
    wf = af[:, None] + o.future_stride * np.arange(1, kmin + 1)               # (A, kmin)
    fut_ok = ((wf < F)[..., None] & ego_valid[np.minimum(wf, F - 1)]).all(axis=1)
    hf = af - round(cfg.min_history_s / o.dt)
    hist_ok = (hf >= 0)[:, None] & ego_valid[np.maximum(hf, 0)]
    ok = ego_valid[af] & fut_ok & hist_ok & ~_future_perturbed(meta, dense, ego_cols, af, cfg)  # (A, E)
    e_pos, a_pos = np.nonzero(ok.T)                                           # ordered by ego, then time
    keep = np.ones(len(e_pos), dtype=bool)
    rng = _scene_rng(cfg.seed, meta.scene_id)
    if cfg.max_anchors_per_ego:
        order = np.lexsort((rng.random(len(e_pos)), e_pos))
        first = np.searchsorted(e_pos[order], e_pos[order])                  # group start per sorted row
        keep[order] = np.arange(len(order)) - first < cfg.max_anchors_per_ego
    idx = np.flatnonzero(keep)
    if cfg.max_anchors_per_scene and len(idx) > cfg.max_anchors_per_scene:
        idx = np.sort(rng.choice(idx, cfg.max_anchors_per_scene, replace=False))
    return af[a_pos[idx]], ego_cols[e_pos[idx]], e_pos[idx], ego_valid


def _commands(geom: RoadGeometry, dense: DenseScene, ego_cols: np.ndarray, ego_valid: np.ndarray,
              frame: np.ndarray, e_pos: np.ndarray, end_frame: np.ndarray, cfg: BuildConfig) -> np.ndarray:
    """(B,) int64 command: 1 left / 2 right when the ego's lane changes in (frame, end_frame]
    sum to a net move left / right, else 0 keep.

    Lane changes are detected on a grid of g frames (g = gcd of the anchor and waypoint
    strides, so every anchor and waypoint lies on it): a change shows as a jump of one lane
    width in the offset to the nearest lane (``drivebet.road.lane_changes``).
    """
    g = math.gcd(cfg.anchor_stride, cfg.observation.future_stride)
    gf = np.arange(0, dense.n_frames, g)
    # project only the grid points inside some sample's window (anchor caps may drop most)
    need = np.zeros((len(gf) + 1, len(ego_cols)), np.int64)
    np.add.at(need, (frame // g, e_pos), 1)
    np.add.at(need, (end_frame // g + 1, e_pos), -1)
    need = np.cumsum(need, axis=0)[:-1] > 0
    st = dense.state[gf][:, ego_cols]
    steps = lane_changes(geom, st[..., 0:2], st[..., 2], ego_valid[gf] & need)  # (G-1, E)
    cum = np.concatenate([np.zeros((1, len(ego_cols)), np.int64), np.cumsum(steps, axis=0)])
    net = cum[end_frame // g, e_pos] - cum[frame // g, e_pos]
    return np.where(net > 0, 1, np.where(net < 0, 2, 0)).astype(np.int64)


@dataclass
class SceneGt:
    """Where a scene's GT table lies in its split's table: first row ``row0``, N agent columns,
    g frames per step, and the scene origin (2,) its boxes are relative to."""

    row0: int
    n_agents: int
    g: int
    origin: np.ndarray


def _near_agents(dense: DenseScene, alive: np.ndarray, frame: np.ndarray, ego: np.ndarray, pose: np.ndarray,
                 reach: float) -> tuple[np.ndarray, np.ndarray]:
    """Columns (B, M) of the agents other than the ego within ``reach`` m of it at each anchor,
    in their ``alive`` order (-1 pads), and their ego-frame positions (B, M, 2) (0 where padded).

    With ``reach`` >= the perception and GT ranges nothing that is perceived or stored as GT
    is left out, and the kept agents' order is unchanged, so every stable nearest-first choice
    downstream is the same as on all alive agents, on far fewer of them (a SUMO network holds
    hundreds of vehicles, a few dozen near the ego).
    """
    cand = alive[frame]                                                       # (B, Nmax)
    rel = to_ego_frame(dense.xy(frame[:, None], np.maximum(cand, 0)), pose)
    near = (cand >= 0) & (cand != ego[:, None]) & (np.hypot(rel[..., 0], rel[..., 1]) <= reach)
    count = near.sum(axis=1)
    hit = np.flatnonzero(near)                                                # row by row, in alive order
    slot = np.arange(len(hit)) - np.repeat(np.cumsum(count) - count, count)  # kept agents first, in order
    cols = np.full((len(frame), max(int(count.max(initial=0)), 1)), -1, cand.dtype)
    at = hit // cand.shape[1] * cols.shape[1] + slot                          # flat (row, slot) positions
    cols.ravel()[at] = cand.ravel()[hit]
    out = np.zeros((*cols.shape, 2))
    out.reshape(-1, 2)[at] = rel.reshape(-1, 2)[hit]
    return cols, out


def _batch_samples(dense: DenseScene, alive: np.ndarray, geom: RoadGeometry, frame: np.ndarray,
                   ego: np.ndarray, ego_ok: np.ndarray, gt: SceneGt, cfg: BuildConfig) -> dict[str, np.ndarray]:
    """Observation, target and GT index (``drivebet.samples.GT_INDEX``) of B anchors (frame, ego
    column) of one scene.

    ``ego_ok`` (B, T): the ego may serve as ego at each waypoint (target validity).
    """
    o = cfg.observation
    T, A = o.future_steps, cfg.max_gt_agents
    S, V = dense.state, dense.valid
    B = len(frame)
    hf = frame[:, None] + np.arange(-o.track_len + 1, 1)                      # (B, Th)
    hfc = np.maximum(hf, 0)
    pose = S[frame, ego, 0:3]
    cols, rel = _near_agents(dense, alive, frame, ego, pose, max(o.perception_range, cfg.gt_range))
    cc = np.maximum(cols, 0)
    amask = cols >= 0
    snap = WorldSnapshot(
        ego_track=dense.rows(hfc, ego[:, None])[..., 0:4],
        ego_track_mask=(hf >= 0) & V[hfc, ego[:, None]],
        ego_size=S[frame, ego, 6:8],
        agents=S[frame[:, None, None], cc[..., None], _AGENT_FIELDS],
        agents_type=dense.agent_type[frame[:, None], cc],
        agents_mask=amask,
    )
    obs = build_observation(snap, geom, cfg.observation)

    wf = frame[:, None] + o.future_stride * np.arange(1, T + 1)               # (B, T)
    wp = dense.rows(np.minimum(wf, dense.n_frames - 1), ego[:, None])
    target = np.concatenate([to_ego_frame(wp[..., 0:2], pose), wrap_angle(wp[..., 2] - pose[:, None, 2])[..., None]],
                            axis=-1)
    target = np.where(ego_ok[..., None], target, 0.0)

    d = np.where(amask, np.hypot(rel[..., 0], rel[..., 1]), np.inf)
    d = np.where(d <= cfg.gt_range, d, np.inf)
    sel = np.argsort(d, axis=1, kind="stable")[:, :A]                         # (B, <=A)
    cols = np.where(np.isfinite(np.take_along_axis(d, sel, axis=1)), np.take_along_axis(cc, sel, axis=1), -1)
    agents = np.full((B, A), -1, np.int32)                                    # fewer agents than slots: -1
    agents[:, :cols.shape[1]] = cols
    p = (pose - np.array([gt.origin[0], gt.origin[1], 0.0])).astype(np.float32)
    fs = o.future_stride // gt.g
    obs.update(target=target.astype(np.float32), target_mask=ego_ok, anchor_pose=pose.astype(np.float64),
               gt_agents=agents, gt_base=gt.row0 + (frame // gt.g + fs) * gt.n_agents,
               gt_step=np.full(B, fs * gt.n_agents, np.int64),
               gt_pose=np.column_stack([p, np.cos(p[:, 2]), np.sin(p[:, 2])]))
    return obs


_GEOMETRIES: dict[tuple, RoadGeometry] = {}   # the last roads' geometries, by content
_GEOMETRIES_KEPT = 8


def _road_geometry(road: Road) -> RoadGeometry:
    """The ``RoadGeometry`` of a road, reused for scenes on an identical road (every highway-env
    episode of one environment has the same road; a geometry holds no per-scene state)."""
    key = tuple((ln.lane_id, ln.width, ln.name, np.asarray(ln.centerline, np.float64).tobytes()) for ln in road.lanes)
    if key not in _GEOMETRIES:
        if len(_GEOMETRIES) >= _GEOMETRIES_KEPT:
            del _GEOMETRIES[next(iter(_GEOMETRIES))]
        _GEOMETRIES[key] = RoadGeometry(road)
    return _GEOMETRIES[key]


def _scene_anchors(meta: SceneMeta, df: pd.DataFrame, cfg: BuildConfig, where: str
                   ) -> tuple[DenseScene, RoadGeometry, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Dense arrays, road geometry and ``_select_anchors`` of one scene, after checking its dt and road.
    Building keeps freed memory in the process for reuse (``drivebet.memory.keep_freed_memory``)."""
    keep_freed_memory()
    index = Path(where).parent.parent / "scenes.json"
    if abs(meta.dt - cfg.observation.dt) > 1e-9:
        raise DataError(f"{index}: scene {meta.scene_id} field 'dt' is {meta.dt}, "
                        f"but the build config's observation.dt is {cfg.observation.dt}")
    try:
        geom = _road_geometry(meta.road)
    except DataError as e:
        raise DataError(f"{index}: scene {meta.scene_id}: {e}") from None
    dense = dense_scene(df, meta.n_frames, where)
    return dense, geom, _select_anchors(meta, dense, cfg)


def scene_gt_table(dense: DenseScene, frame: np.ndarray, cfg: BuildConfig, row0: int
                   ) -> tuple[SceneGt, np.ndarray, np.ndarray]:
    """The GT table of one scene whose anchors are ``frame`` (B,), to be placed at row ``row0`` of
    its split's table: its ``SceneGt`` and ``DenseScene.gt_table`` (up to the last waypoint of the
    last anchor; empty when the scene has no anchor)."""
    o = cfg.observation
    g = math.gcd(cfg.anchor_stride, o.future_stride)
    n_steps = (int(frame.max()) + o.future_stride * o.future_steps) // g + 1 if len(frame) else 0
    origin = dense.origin()
    boxes, valid = dense.gt_table(g, n_steps, origin)
    return SceneGt(row0, dense.valid.shape[1], g, origin), boxes, valid


def scene_batches(meta: SceneMeta, df: pd.DataFrame | None, scene_index: int, cfg: BuildConfig,
                  where: str, prepared: tuple | None = None, row0: int = 0
                  ) -> tuple[np.ndarray, np.ndarray, Iterator[dict[str, np.ndarray]]]:
    """The samples of one scene: its GT table (``scene_gt_table``, placed at row ``row0`` of the
    split's table) and an iterator over batches of ``cfg.batch_size`` samples, each a dict with
    every key of ``drivebet.samples.STORED`` (no batch when the scene has no anchor).
    ``prepared`` is the scene's ``_scene_anchors`` result when the caller already has it (then
    ``df`` is unused)."""
    dense, geom, (frame, ego, e_pos, ego_valid) = prepared or _scene_anchors(meta, df, cfg, where)
    gt, boxes, valid = scene_gt_table(dense, frame, cfg, row0)
    return boxes, valid, _scene_batches(meta, dense, geom, frame, ego, e_pos, ego_valid, gt, scene_index, cfg)


def _scene_batches(meta: SceneMeta, dense: DenseScene, geom: RoadGeometry, frame: np.ndarray, ego: np.ndarray,
                   e_pos: np.ndarray, ego_valid: np.ndarray, gt: SceneGt, scene_index: int,
                   cfg: BuildConfig) -> Iterator[dict[str, np.ndarray]]:
    o = cfg.observation
    F, T = dense.n_frames, o.future_steps
    wf = frame[:, None] + o.future_stride * np.arange(1, T + 1)
    ego_ok = (wf < F) & ego_valid[np.minimum(wf, F - 1), e_pos[:, None]]       # (B, T)
    last = np.where(ego_ok.any(axis=1), T - np.argmax(ego_ok[:, ::-1], axis=1), 0)
    ego_cols = dense.columns_of(meta.ego_candidates)
    command = _commands(geom, dense, ego_cols, ego_valid, frame, e_pos, frame + last * o.future_stride, cfg)
    alive = dense.alive_columns()
    for i in range(0, len(frame), cfg.batch_size):
        sl = slice(i, i + cfg.batch_size)
        b = _batch_samples(dense, alive, geom, frame[sl], ego[sl], ego_ok[sl], gt, cfg)
        b.update(command=command[sl], scene_index=np.full(len(frame[sl]), scene_index, np.int32),
                 ego_id=dense.agent_ids[ego[sl]].astype(np.int32), anchor_t=frame[sl] * o.dt)
        yield b


def scene_samples(meta: SceneMeta, df: pd.DataFrame, scene_index: int, cfg: BuildConfig,
                  where: str) -> dict[str, np.ndarray]:
    """All samples of one scene as the dense arrays of ``drivebet.samples.ARRAYS`` (B may be 0),
    GT boxes read back from the scene's table as ``drivebet.samples.load_samples`` does."""
    boxes, valid, batches = scene_batches(meta, df, scene_index, cfg, where)
    parts = list(batches)
    if not parts:
        return _empty_arrays(cfg)
    out = {k: np.concatenate([p[k] for p in parts]) for k in (*STORED, *OPTIONAL_ARRAYS) if k in parts[0]}
    gt = dense_gt({k: out.pop(k) for k in GT_INDEX}, boxes, valid, cfg.observation.future_steps)
    return {**out, **dict(zip(DENSE_GT_KEYS, gt, strict=True))}


def _row_shapes(cfg: BuildConfig) -> dict[str, tuple[int, ...]]:
    """Per-sample shape of every dense (``ARRAYS``) and stored (``STORED``) samples array."""
    o = cfg.observation
    shapes = {"ego_history": (o.history_steps, len(EGO_HISTORY_FEATURES)), "ego_history_mask": (o.history_steps,),
              "ego_state": (len(EGO_STATE_FEATURES),), "objects": (o.max_objects, len(OBJECT_FEATURES)),
              "objects_mask": (o.max_objects,), "target": (o.future_steps, 3),
              "target_mask": (o.future_steps,), "gt_boxes": (cfg.max_gt_agents, o.future_steps, 5),
              "gt_boxes_mask": (cfg.max_gt_agents, o.future_steps), "anchor_pose": (3,),
              "gt_agents": (cfg.max_gt_agents,), "gt_pose": (5,)}
    if o.lanes_ahead:
        shapes.update(lanes_ahead=(len(LANE_ROWS), o.lanes_ahead_points, 2),
                      lanes_ahead_mask=(len(LANE_ROWS), o.lanes_ahead_points))
    if o.neighbours:
        shapes.update(neighbours=(len(NEIGHBOUR_SLOTS), len(neighbour_features(o))),
                      neighbours_mask=(len(NEIGHBOUR_SLOTS),))
    return {k: shapes.get(k, ()) for k in (*ARRAYS, *STORED, *(k for k in OPTIONAL_ARRAYS if k in shapes))}


def _empty_arrays(cfg: BuildConfig) -> dict[str, np.ndarray]:
    shapes = _row_shapes(cfg)
    return {k: np.zeros((0, *shapes[k]), dtype=dtype) for k, (dtype, _) in ALL_ARRAYS.items() if k in shapes}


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


def _stats(x: np.ndarray, mask: np.ndarray) -> dict[str, list]:
    """Per-feature mean and std (floored at 1e-3) over the rows where ``mask``; x (..., F) or (B, T, 3)."""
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
        std = np.maximum(np.sqrt(_row_sum(blocks(mean)) / n), 1e-3)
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


def train_stats(train: dict[str, np.ndarray]) -> dict[str, Any]:
    """Normalisation statistics of the train split (see drivebet/samples.py and contracts)."""
    n = len(train["ego_state"])
    return {
        "ego_history": _stats(train["ego_history"], train["ego_history_mask"]),
        "ego_state": _stats(train["ego_state"], np.ones(n, dtype=bool)),
        "objects": _stats(train["objects"], train["objects_mask"]),
        "target": _position_stats(train["target"], train["target_mask"], 1e-3),
        **{k: _position_stats(train[k], train[m], OPTIONAL_STD_FLOOR) for k, m in OPTIONAL_STATS.items() if k in train},
    }


def sample_features(cfg: BuildConfig) -> dict[str, list[dict[str, str]]]:
    """Feature names and units of every samples array (the manifest's ``features``)."""
    o = cfg.observation
    times = [round((k + 1) / o.future_hz, 3) for k in range(o.future_steps)]
    return {
        **observation_features(o),
        "target": TARGET_FEATURES,
        "target_mask": [{"name": "valid", "unit": f"bool, waypoints at t = {times} s"}],
        "gt_boxes": BOX_FEATURES,
        "gt_boxes_mask": [{"name": "valid", "unit": "bool, agent box exists at the waypoint time"}],
        "gt_pose": [{"name": "x", "unit": "m, scene GT table frame"}, {"name": "y", "unit": "m, scene GT table frame"},
                    {"name": "yaw", "unit": "rad"}, {"name": "cos_yaw", "unit": ""}, {"name": "sin_yaw", "unit": ""}],
        "scene_index": [{"name": "scene_index", "unit": "index into manifest scenes"}],
        "ego_id": [{"name": "ego_id", "unit": "agent id in the scene"}],
        "anchor_t": [{"name": "t", "unit": "s"}],
        "anchor_pose": [{"name": "x", "unit": "m, world"}, {"name": "y", "unit": "m, world"},
                        {"name": "yaw", "unit": "rad, world"}],
    }


GT_LAYOUT = ("gt_boxes / gt_boxes_mask are stored as a per-split table (gt_table (R, 5) x, y, yaw, length, "
             "width in each scene's frame, gt_table_valid (R,)) and per sample gt_agents (B, A), gt_base (B,), "
             "gt_step (B,), gt_pose (B, 5): slot a at waypoint k reads row gt_base + k * gt_step + gt_agents[a] "
             "(-1: empty slot), taken to the ego frame by gt_pose (x, y, yaw, cos yaw, sin yaw); "
             "drivebet.samples.load_samples returns them dense")
KEEP_PREPARED_BYTES = 512 * 2**20  # dense scene state kept in memory between the two build passes
STATS_ROWS = 4096  # train samples per block of the statistics: float64 temporaries of a few MB
OPTIONAL_STD_FLOOR = 0.1  # m, m/s: lane points / gaps that barely vary in training must not blow up


def _count_anchors(meta: SceneMeta, folder: Path, where: str, cfg: BuildConfig, keep: bool
                   ) -> tuple[int, int, tuple | None]:
    """Pass-1 task: validate one scene and count its anchors; (anchors, bytes of its dense state, its
    ``_scene_anchors`` result when ``keep``, i.e. when pass 2 runs in this process)."""
    prepared = _scene_anchors(meta, read_scene_agents(folder, meta.scene_id, meta.n_frames), cfg, where)
    return len(prepared[2][0]), prepared[0].state.nbytes, prepared if keep else None


def _scene_result(meta: SceneMeta, folder: Path, where: str, scene_index: int, cfg: BuildConfig,
                  prepared: tuple | None) -> tuple[np.ndarray, np.ndarray, list[dict[str, np.ndarray]]]:
    """Pass-2 task: one scene's GT table and sample batches (``scene_batches``, GT rows from 0)."""
    agents = None if prepared else read_scene_agents(folder, meta.scene_id, meta.n_frames)
    boxes, valid, batches = scene_batches(meta, agents, scene_index, cfg, where, prepared)
    return boxes, valid, list(batches)


def build_samples(log_dirs: list[str | Path], out: str | Path, cfg: BuildConfig,
                  progress: bool = True, backend: parallel.Backend | None = None) -> dict[str, Any]:
    """Build a samples folder at ``out`` from scene-log folders; returns the manifest written.

    The scenes are tasks on ``backend`` (default: this process; ``drivebet.parallel``), the
    same bytes for any backend. Raises DataError (naming the file and field) on bad input;
    nothing is left at ``out`` unless the whole build succeeds.
    """
    scenes: list[tuple[SceneMeta, Path]] = []
    seen: dict[str, Path] = {}
    for d in log_dirs:
        folder = Path(d).resolve()
        for meta in read_scenes_index(folder):
            if meta.scene_id in seen:
                raise DataError(f"{folder}/scenes.json: scene id {meta.scene_id!r} also appears in "
                                f"{seen[meta.scene_id]}/scenes.json (scene ids must be unique across --logs)")
            seen[meta.scene_id] = folder
            scenes.append((meta, folder))
    assignment = split_scenes([m.scene_id for m, _ in scenes], cfg.splits, cfg.seed,
                              [m.scene_id for m, _ in scenes if train_only(m)])
    split_of = {sid: split for split, ids in assignment.items() for sid in ids}
    tables = [(meta, folder, str(folder / "agents" / f"{meta.scene_id}.parquet")) for meta, folder in scenes]
    # pass 1 validates every table and counts anchors, so pass 2 can fill preallocated arrays; in
    # this process each scene's dense arrays, road geometry and anchors are kept for pass 2 up to
    # a memory budget, so small and medium builds read and prepare every scene once. Both passes
    # are one task per scene (drivebet.parallel); results come back in scene order, so the bytes
    # do not depend on the backend or the worker count.
    backend = backend or parallel.Backend()
    keep = backend.kind == "local" and backend.workers == 1
    with parallel.Pool(backend) as pool:  # started once for both passes
        counts = Counter()
        kept: dict[str, tuple] = {}
        kept_bytes = 0
        tasks = [parallel.Task(meta.scene_id, _count_anchors, (meta, folder, where, cfg, keep))
                 for meta, folder, where in tables]
        failures = []
        for done in pool.run(tasks, "anchors", "scene", progress):
            if done.failed:
                failures.append(done)
                continue
            n, state_bytes, prepared = done.value
            counts[split_of[done.name]] += n
            kept_bytes += state_bytes
            if prepared is not None and kept_bytes <= KEEP_PREPARED_BYTES:
                kept[done.name] = prepared
        parallel.raise_failures("scene(s)", failures)  # a build without them would not be the one asked for
        if (counts["train"] == 0 and cfg.splits.train > 0) or sum(counts.values()) == 0:
            what = "training samples" if cfg.splits.train > 0 else "samples"
            raise DataError(f"{', '.join(str(d) for d in log_dirs)}: no {what} (no ego candidate has "
                            f"{cfg.min_future_s} s of future; field 'ego_candidates' or the recordings are too short)")
        scratch = make_temp_dir(Path(out).resolve().parent, prefix=f".{Path(out).name}.scratch-")
        writers: dict[str, SplitWriter] = {}
        try:
            for s in SPLITS:
                writers[s] = SplitWriter(scratch, s, counts[s], _row_shapes(cfg))
            rows = Counter()
            gt_parts: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {s: [] for s in SPLITS}
            tasks = [parallel.Task(meta.scene_id, _scene_result, (meta, folder, where, i, cfg, kept.pop(meta.scene_id, None)))
                     for i, (meta, folder, where) in enumerate(tables)]
            for done in pool.run(tasks, "build", "scene", progress):
                parallel.raise_failures("scene(s)", [done] if done.failed else [])
                split = split_of[done.name]
                boxes, valid, batches = done.value
                gt_parts[split].append((boxes, valid))
                for b in batches:
                    b["gt_base"] = b["gt_base"] + rows[split]  # its GT table starts there (not +=: read-only on Ray)
                    writers[split].append(b)  # STORED and the optional arrays built
                rows[split] += len(valid)
            splits = {s: w.close() for s, w in writers.items()}
            for split, parts in gt_parts.items():
                splits[split]["gt_table"] = np.concatenate([b for b, _ in parts]) if parts else np.zeros((0, 5), np.float32)
                splits[split]["gt_table_valid"] = np.concatenate([v for _, v in parts]) if parts else np.zeros(0, bool)
            manifest = _manifest(cfg, scenes, assignment, splits)
            commit_samples(scratch, out, splits, manifest)  # the scratch folder becomes ``out``
        finally:
            for w in writers.values():
                w.discard()
            shutil.rmtree(scratch, ignore_errors=True)
        manifest["splits"] = {s: dict(v, n=counts[s]) for s, v in manifest["splits"].items()}
        return manifest


def _manifest(cfg: BuildConfig, scenes: list[tuple[SceneMeta, Path]], assignment: dict[str, list[str]],
              splits: dict[str, dict[str, np.ndarray]]) -> dict[str, Any]:
    return {
        "features": sample_features(cfg),
        "config": to_dict(cfg),
        "scenes": [{"scene_id": m.scene_id, "source": m.source, "log_dir": str(f)} for m, f in scenes],
        "stats": train_stats(splits["train"]) if len(splits["train"]["command"]) else None,
        "gt_layout": GT_LAYOUT,
        "splits": {s: {"scenes": assignment[s], "gt_waypoints": cfg.observation.future_steps,
                       "commands": {c: int((a["command"] == i).sum()) for i, c in enumerate(COMMANDS)}}
                   for s, a in splits.items()},
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(default_config_path("samples.yaml")),
                        help="build config YAML (default: configs/samples.yaml)")
    parser.add_argument("--logs", nargs="+", required=True, metavar="DIR", help="scene-log folders to read")
    parser.add_argument("--out", required=True, metavar="SAMPLES", help="samples folder to write")
    parser.add_argument("--seed", type=int, default=None, help="split/anchor-cap seed (overrides the config's seed)")
    parser.add_argument("--split", choices=SPLITS, default=None,
                        help="put every scene into this split (e.g. test: a data set only evaluated on; without a "
                             "train split the manifest has no normalisation stats and cannot be trained on)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="scenes built in parallel (processes, or local Ray CPUs); output is identical for any "
                             "value (default 1)")
    parallel.add_backend_arguments(parser, "scene")
    add_set_argument(parser, "observation.occlusion=true")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    if args.split:
        overrides += [f"splits.{s}={1.0 if s == args.split else 0.0}" for s in SPLITS]
    cfg = load_config(args.config, BuildConfig, overrides)
    manifest = build_samples(args.logs, args.out, cfg, progress=not args.no_progress,
                             backend=parallel.backend_from_args(args))
    for split in SPLITS:
        info = manifest["splits"][split]
        cmds = ", ".join(f"{k} {v}" for k, v in info["commands"].items())
        print(f"{split:<5} {info['n']:>8} samples from {len(info['scenes']):>4} scenes ({cmds})")
    print(f"wrote {args.out}")
    return 0
