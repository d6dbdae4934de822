"""Which (anchor frame, ego) pairs of a scene become samples, and each one's command."""

from __future__ import annotations

import hashlib
import math
from pathlib import Path

import numpy as np
import pandas as pd

from data_tools.build.config import BuildConfig
from data_tools.build.scene import DenseScene, dense_scene, road_geometry
from drivebet.errors import DataError
from drivebet.memory import keep_freed_memory
from drivebet.road import RoadGeometry, lane_changes
from drivebet.scenelog import SceneMeta


def _scene_rng(seed: int, scene_id: str) -> np.random.Generator:
    digest = hashlib.sha256(f"{seed}/{scene_id}".encode()).digest()
    return np.random.default_rng(int.from_bytes(digest[:8], "little"))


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


def commands(geom: RoadGeometry, dense: DenseScene, ego_cols: np.ndarray, ego_valid: np.ndarray,
              frame: np.ndarray, e_pos: np.ndarray, end_frame: np.ndarray, cfg: BuildConfig) -> np.ndarray:
    """(B,) int64 command: 1 left / 2 right when the ego's lane changes in (frame, end_frame]
    sum to a net move left / right, else 0 keep (``label_commands`` without refused-wish labels)."""
    return _lane_moves(geom, dense, ego_cols, ego_valid, frame, e_pos, end_frame, cfg)[0]


def label_commands(geom: RoadGeometry, dense: DenseScene, ego_cols: np.ndarray, ego_valid: np.ndarray,
                   frame: np.ndarray, e_pos: np.ndarray, end_frame: np.ndarray, cfg: BuildConfig
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(B,) int64 command and (B,) int8 refused-wish label of each anchor.

    The command is the hindsight one (``commands``). With ``cfg.refused_wish_commands`` an anchor whose
    ego changes no lane in (frame, end_frame] but refuses a lane-change wish (the scene log's
    ``refused_wish``) at the anchor frame or up to ``refused_wish_window_s`` after it takes that side's
    command instead (1 left, 2 right; the target stays its keep future): "told to change, but the lane is
    blocked, so keep". The label is that side (0 elsewhere, and everywhere with the option off).
    """
    command, moves = _lane_moves(geom, dense, ego_cols, ego_valid, frame, e_pos, end_frame, cfg)
    refused = np.zeros(len(frame), np.int8)
    if cfg.refused_wish_commands:
        side = refused_sides(dense, ego_cols[e_pos], frame, cfg.refused_wish_frames)
        refused = np.where(moves == 0, side, 0).astype(np.int8)
        command = np.where(refused > 0, refused.astype(np.int64), command)
    return command, refused


def refused_sides(dense: DenseScene, ego: np.ndarray, frame: np.ndarray, window: int) -> np.ndarray:
    """(B,) int8: the first nonzero ``refused_wish`` (1 left, 2 right) of ego column ``ego`` (B,) in frames
    frame .. frame + ``window`` (inside the scene), 0 when there is none (or the log has no such column)."""
    if dense.refused_wish is None or not len(frame):
        return np.zeros(len(frame), np.int8)
    F = dense.n_frames
    f = frame[:, None] + np.arange(window + 1)                                # (B, W+1)
    vals = np.where(f < F, dense.refused_wish[np.minimum(f, F - 1), ego[:, None]], 0)
    return vals[np.arange(len(frame)), np.argmax(vals != 0, axis=1)].astype(np.int8)


def _lane_moves(geom: RoadGeometry, dense: DenseScene, ego_cols: np.ndarray, ego_valid: np.ndarray,
                frame: np.ndarray, e_pos: np.ndarray, end_frame: np.ndarray, cfg: BuildConfig
                ) -> tuple[np.ndarray, np.ndarray]:
    """(B,) int64 hindsight command and (B,) int64 number of lane changes (either way) in (frame, end_frame].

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
    zero = np.zeros((1, len(ego_cols)), np.int64)
    cum = np.concatenate([zero, np.cumsum(steps, axis=0)])
    net = cum[end_frame // g, e_pos] - cum[frame // g, e_pos]
    command = np.where(net > 0, 1, np.where(net < 0, 2, 0)).astype(np.int64)
    cum_abs = np.concatenate([zero, np.cumsum(np.abs(steps), axis=0)])
    return command, cum_abs[end_frame // g, e_pos] - cum_abs[frame // g, e_pos]


def scene_anchors(meta: SceneMeta, df: pd.DataFrame, cfg: BuildConfig, where: str
                   ) -> tuple[DenseScene, RoadGeometry, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """Dense arrays, road geometry and ``_select_anchors`` of one scene, after checking its dt and road.
    Building keeps freed memory in the process for reuse (``drivebet.memory.keep_freed_memory``)."""
    keep_freed_memory()
    index = Path(where).parent.parent / "scenes.json"
    if abs(meta.dt - cfg.observation.dt) > 1e-9:
        raise DataError(f"{index}: scene {meta.scene_id} field 'dt' is {meta.dt}, "
                        f"but the build config's observation.dt is {cfg.observation.dt}")
    try:
        geom = road_geometry(meta.road)
    except DataError as e:
        raise DataError(f"{index}: scene {meta.scene_id}: {e}") from None
    dense = dense_scene(df, meta.n_frames, where)
    return dense, geom, _select_anchors(meta, dense, cfg)


