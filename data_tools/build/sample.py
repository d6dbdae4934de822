"""One scene's samples: observation, target, command and the GT index into the scene's table of agent boxes."""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import pandas as pd

from data_tools.build.anchors import label_commands, scene_anchors
from data_tools.build.config import BuildConfig
from data_tools.build.scene import DenseScene
from drivebet.observation import (
    EGO_HISTORY_FEATURES,
    LANE_ROWS,
    NEIGHBOUR_SLOTS,
    OBJECT_FEATURES,
    WorldSnapshot,
    build_observation,
    ego_state_features,
    neighbour_features,
    to_ego_frame,
)
from drivebet.road import RoadGeometry, wrap_angle
from drivebet.samples import ALL_ARRAYS, ARRAYS, DENSE_GT_KEYS, GT_INDEX, OPTIONAL_ARRAYS, STORED, dense_gt
from drivebet.scenelog import SceneMeta

_AGENT_FIELDS = np.array([0, 1, 2, 4, 5, 6, 7])  # STATE_COLUMNS -> WorldSnapshot.agents (x, y, yaw, vx, vy, length, width)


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
    every key of ``drivebet.samples.STORED`` and ``command_refused`` (B,) int8, the side of a refused-wish
    command (``label_commands``; not stored) (no batch when the scene has no anchor).
    ``prepared`` is the scene's ``scene_anchors`` result when the caller already has it (then
    ``df`` is unused)."""
    dense, geom, (frame, ego, e_pos, ego_valid) = prepared or scene_anchors(meta, df, cfg, where)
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
    command, refused = label_commands(geom, dense, ego_cols, ego_valid, frame, e_pos, frame + last * o.future_stride,
                                      cfg)
    alive = dense.alive_columns()
    for i in range(0, len(frame), cfg.batch_size):
        sl = slice(i, i + cfg.batch_size)
        b = _batch_samples(dense, alive, geom, frame[sl], ego[sl], ego_ok[sl], gt, cfg)
        b.update(command=command[sl], command_refused=refused[sl], scene_index=np.full(len(frame[sl]), scene_index, np.int32),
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


def row_shapes(cfg: BuildConfig) -> dict[str, tuple[int, ...]]:
    """Per-sample shape of every dense (``ARRAYS``) and stored (``STORED``) samples array."""
    o = cfg.observation
    shapes = {"ego_history": (o.history_steps, len(EGO_HISTORY_FEATURES)), "ego_history_mask": (o.history_steps,),
              "ego_state": (len(ego_state_features(o)),), "objects": (o.max_objects, len(OBJECT_FEATURES)),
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
    shapes = row_shapes(cfg)
    return {k: np.zeros((0, *shapes[k]), dtype=dtype) for k, (dtype, _) in ALL_ARRAYS.items() if k in shapes}

