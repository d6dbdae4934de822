"""Which episodes a scene log gives to log replay, and each scene read once per process.

Episode i of a replay is the i-th (scene, ego agent, anchor frame) of its logs, listed by
``replay_episodes`` in a fixed order (log folders as given, scenes by id, egos by id, anchors in
time), so an evaluation is a deterministic function of (logs, selection, run seed, episode
index). An anchor needs ``history_s`` of the ego's logged track before it (it fills the ego
track of the observation) and ``min_duration_s`` after it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from data_tools.build.scene import DenseScene, dense_scene
from data_tools.highway.env import SIM_DT
from drivebet.config import require
from drivebet.errors import ConfigError, DataError
from drivebet.road import RoadGeometry
from drivebet.scenelog import SceneMeta, read_scene_agents, read_scenes_index
from eval.replay.idm import IDMConfig
from eval.replay.render import ReplayVideoConfig

MODES = ("non-reactive", "reactive")
EGOS = ("recorded", "candidates")


@dataclass
class ReplayConfig:
    """Which episodes a scene log gives, how its agents react and how ``--video`` draws them (configs/replay.yaml)."""

    horizon_s: float = 15.0         # s driven from each anchor (less where the log ends sooner)
    history_s: float = 2.0          # s of logged ego track an anchor needs before it (the observation's history)
    anchor_stride_s: float = 15.0   # s between two anchors of one ego
    min_duration_s: float = 5.0     # s of logged ego track an anchor needs after it
    egos: str = "recorded"          # "recorded": the recorder's ego (the ego candidates where a scene has none); "candidates": all
    idm: IDMConfig = field(default_factory=IDMConfig)
    video: ReplayVideoConfig = field(default_factory=ReplayVideoConfig)   # --video's view

    def __post_init__(self) -> None:
        require(self.horizon_s > 0, "replay.horizon_s", "must be > 0")
        require(self.history_s >= 0, "replay.history_s", "must be >= 0")
        require(self.anchor_stride_s > 0, "replay.anchor_stride_s", "must be > 0")
        require(0 < self.min_duration_s, "replay.min_duration_s", "must be > 0")
        require(self.egos in EGOS, "replay.egos", f"must be one of {list(EGOS)}")


def check_mode(mode: str) -> str:
    """``mode`` if it is one of MODES, else a ConfigError naming it."""
    if mode not in MODES:
        raise ConfigError(f"--mode: {mode!r} is not one of {list(MODES)}")
    return mode


@dataclass(frozen=True)
class EpisodeKey:
    """One replay episode: scene ``scene_id`` of log folder ``log``, ego agent ``ego``, anchor ``frame``."""

    log: str
    scene_id: str
    ego: int
    frame: int


@dataclass
class Scene:
    """One scene of a log, read once per process: its metadata, dense tracks and road geometry."""

    meta: SceneMeta
    dense: DenseScene
    geometry: RoadGeometry

    def usable(self, column: int) -> np.ndarray:
        """(F,) frames where agent column ``column`` may drive as the ego: present, and before the
        recorded crash when it is the recorded ego of a crashed recording."""
        ok = self.dense.valid[:, column].copy()
        meta = self.meta
        if meta.crashed and meta.crash_frame >= 0 and int(self.dense.agent_ids[column]) == meta.recorded_ego:
            ok[meta.crash_frame:] = False
        return ok


@functools.lru_cache(maxsize=8)
def load_scene(log: str, scene_id: str) -> Scene:
    """Scene ``scene_id`` of log folder ``log`` (cached per process)."""
    meta = next((m for m in read_scenes_index(log) if m.scene_id == scene_id), None)
    if meta is None:
        raise DataError(f"{Path(log) / 'scenes.json'}: no scene {scene_id!r}")
    where = str(Path(log) / "agents" / f"{scene_id}.parquet")
    dense = dense_scene(read_scene_agents(log, scene_id, meta.n_frames), meta.n_frames, where)
    return Scene(meta, dense, RoadGeometry(meta.road))


def replay_episodes(logs: list[str], scenes: list[str] | None, cfg: ReplayConfig) -> list[EpisodeKey]:
    """Every (scene, ego, anchor) episode of ``logs`` (only ``scenes`` when given), in replay order.

    An anchor needs ``history_s`` of the ego's logged track before it and ``min_duration_s`` after
    it; anchors of one ego lie ``anchor_stride_s`` apart from its first possible one. DataError
    for a scene not in any log, a scene whose dt is not the simulation step, or a selection
    without any episode.
    """
    wanted = None if scenes is None else list(dict.fromkeys(scenes))
    found: set[str] = set()
    out: list[EpisodeKey] = []
    hist, fut = round(cfg.history_s / SIM_DT), round(cfg.min_duration_s / SIM_DT)
    stride = max(1, round(cfg.anchor_stride_s / SIM_DT))
    for log in logs:
        for meta in read_scenes_index(log):
            if wanted is not None and meta.scene_id not in wanted:
                continue
            found.add(meta.scene_id)
            if abs(meta.dt - SIM_DT) > 1e-9:
                raise DataError(f"{Path(log) / 'scenes.json'}: scene {meta.scene_id} field 'dt' is {meta.dt} s; "
                                f"replay steps at the closed loop's {SIM_DT} s")
            scene = load_scene(str(log), meta.scene_id)
            recorded = cfg.egos == "recorded" and meta.recorded_ego >= 0
            egos = [meta.recorded_ego] if recorded else sorted(meta.ego_candidates)
            for ego in egos:
                col = scene.dense.columns_of([ego])
                if not len(col):          # a candidate id without rows in the table
                    continue
                for frame in ego_anchors(scene.usable(int(col[0])), hist, fut, stride):
                    out.append(EpisodeKey(str(log), meta.scene_id, int(ego), int(frame)))
    if wanted is not None and len(found) < len(wanted):
        missing = [s for s in wanted if s not in found]
        raise DataError(f"--scenes: {', '.join(missing)} not in {', '.join(str(x) for x in logs)}")
    if not out:
        raise DataError(f"{', '.join(str(x) for x in logs)}: no replay episode (no ego with {cfg.history_s} s of "
                        f"logged track before an anchor and {cfg.min_duration_s} s after it)")
    return out


def ego_anchors(usable: np.ndarray, hist: int, fut: int, stride: int) -> np.ndarray:
    """Anchor frames of one ego whose ``usable`` (F,) frames are known: every ``stride`` frames from
    the first one with ``hist`` usable frames before it, keeping those with ``fut`` usable after."""
    F = len(usable)
    run = np.cumsum(np.concatenate([[0], usable.astype(np.int64)]))     # usable frames in [0, f) = run[f]
    frames = np.arange(F)
    ok = ((frames - hist >= 0) & (frames + fut < F)
          & (run[np.minimum(frames + fut + 1, F)] - run[np.maximum(frames - hist, 0)] == hist + fut + 1))
    out = []
    start = 0
    for f in np.flatnonzero(ok):       # anchors of one ego: a handful per scene
        if f >= start:
            out.append(f)
            start = f + stride
    return np.array(out, dtype=np.int64)
