"""The two-pass build: scene-log folders -> a samples folder with its manifest (``build_samples``)."""

from __future__ import annotations

import shutil
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from data_tools.build.anchors import scene_anchors
from data_tools.build.config import BuildConfig
from data_tools.build.sample import row_shapes, scene_batches
from data_tools.build.split import kept_splits, split_scenes, train_only
from data_tools.build.stats import ego_state_floor, train_stats
from drivebet import parallel
from drivebet.config import to_dict
from drivebet.errors import DataError
from drivebet.io import make_temp_dir
from drivebet.observation import observation_features
from drivebet.sample_writer import SplitWriter, commit_samples
from drivebet.samples import COMMANDS, SPLITS
from drivebet.scenelog import SceneMeta, read_scene_agents, read_scenes_index

TARGET_FEATURES = [{"name": "x", "unit": "m, ego frame"}, {"name": "y", "unit": "m, ego frame"},
                   {"name": "yaw", "unit": "rad, ego frame"}]
BOX_FEATURES = TARGET_FEATURES + [{"name": "length", "unit": "m"}, {"name": "width", "unit": "m"}]
KEEP_PREPARED_BYTES = 512 * 2**20  # dense scene state kept in memory between the two build passes

# (scene meta, its scene-log folder, its agents table's path for messages)
SceneTable = tuple[SceneMeta, Path, str]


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


def _count_anchors(meta: SceneMeta, folder: Path, where: str, cfg: BuildConfig, keep: bool
                   ) -> tuple[int, int, tuple | None]:
    """Pass-1 task: validate one scene and count its anchors; (anchors, bytes of its dense state, its
    ``scene_anchors`` result when ``keep``, i.e. when pass 2 runs in this process)."""
    prepared = scene_anchors(meta, read_scene_agents(folder, meta.scene_id, meta.n_frames), cfg, where)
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
    scenes = _read_indexes(log_dirs)
    assignment = split_scenes([m.scene_id for m, _ in scenes], cfg.splits, cfg.seed,
                              [m.scene_id for m, _ in scenes if train_only(m)],
                              kept_splits(cfg.keep_splits) if cfg.keep_splits else None)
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
        counts, kept = _count_pass(pool, tables, split_of, cfg, keep, progress)
        _require_samples(counts, cfg, log_dirs)
        scratch = make_temp_dir(Path(out).resolve().parent, prefix=f".{Path(out).name}.scratch-")
        writers: dict[str, SplitWriter] = {}
        refused: dict[str, Counter] = {s: Counter() for s in SPLITS}
        try:
            splits = _fill_pass(pool, tables, split_of, cfg, kept, counts, scratch, writers, progress, refused)
            manifest = _manifest(cfg, scenes, assignment, splits, refused)
            commit_samples(scratch, out, splits, manifest)  # the scratch folder becomes ``out``
        finally:
            for w in writers.values():
                w.discard()
            shutil.rmtree(scratch, ignore_errors=True)
        manifest["splits"] = {s: dict(v, n=counts[s]) for s, v in manifest["splits"].items()}
        return manifest


def _read_indexes(log_dirs: list[str | Path]) -> list[tuple[SceneMeta, Path]]:
    """Every scene of the folders' ``scenes.json`` with its resolved folder, in folder then index order;
    raises DataError on a scene id that two folders share."""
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
    return scenes


def _count_pass(pool: parallel.Pool, tables: list[SceneTable], split_of: dict[str, str], cfg: BuildConfig,
                keep: bool, progress: bool) -> tuple[Counter, dict[str, tuple]]:
    """Pass 1: anchors per split, and the prepared scenes kept for pass 2 (when ``keep``, up to
    ``KEEP_PREPARED_BYTES`` of dense state) by scene id. Raises on any failed scene."""
    counts: Counter = Counter()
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
    return counts, kept


def _require_samples(counts: Counter, cfg: BuildConfig, log_dirs: list[str | Path]) -> None:
    """Raise DataError when the build would hold no samples, or no training samples where train is asked for."""
    if (counts["train"] == 0 and cfg.splits.train > 0) or sum(counts.values()) == 0:
        what = "training samples" if cfg.splits.train > 0 else "samples"
        raise DataError(f"{', '.join(str(d) for d in log_dirs)}: no {what} (no ego candidate has "
                        f"{cfg.min_future_s} s of future; field 'ego_candidates' or the recordings are too short)")


def _fill_pass(pool: parallel.Pool, tables: list[SceneTable], split_of: dict[str, str], cfg: BuildConfig,
               kept: dict[str, tuple], counts: Counter, scratch: Path, writers: dict[str, SplitWriter],
               progress: bool, refused: dict[str, Counter]) -> dict[str, dict[str, np.ndarray]]:
    """Pass 2: every scene's samples appended to its split's writer (added to ``writers``, which the caller
    discards) and its GT table to the split's table; returns each split's closed arrays with
    ``gt_table`` and ``gt_table_valid``. ``refused[split]`` counts the refused-wish commands by side."""
    for s in SPLITS:
        writers[s] = SplitWriter(scratch, s, counts[s], row_shapes(cfg))
    rows: Counter = Counter()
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
            refused[split].update(left=int((b["command_refused"] == 1).sum()),
                                  right=int((b["command_refused"] == 2).sum()))
        rows[split] += len(valid)
    splits = {s: w.close() for s, w in writers.items()}
    for split, parts in gt_parts.items():
        splits[split]["gt_table"] = np.concatenate([b for b, _ in parts]) if parts else np.zeros((0, 5), np.float32)
        splits[split]["gt_table_valid"] = np.concatenate([v for _, v in parts]) if parts else np.zeros(0, bool)
    return splits


def stored_config(cfg: BuildConfig) -> dict[str, Any]:
    """The build config as the manifest stores it; without ``keep_splits`` while it is "", the ``lane_ends`` keys while that is off, nor the
    ``refused_wish_*`` keys while ``refused_wish_commands`` is, so a build with them off writes the bytes of a build
    from before they existed (a stored config that lacks them reads off)."""
    out = to_dict(cfg)
    if not cfg.keep_splits:
        out.pop("keep_splits", None)
    if not cfg.refused_wish_commands:
        out = {k: v for k, v in out.items() if k not in ("refused_wish_commands", "refused_wish_window_s")}
    if not cfg.observation.lane_ends:
        out["observation"] = {k: v for k, v in out["observation"].items() if k not in ("lane_ends", "lane_ends_range")}
    return out


def _manifest(cfg: BuildConfig, scenes: list[tuple[SceneMeta, Path]], assignment: dict[str, list[str]],
              splits: dict[str, dict[str, np.ndarray]], refused: dict[str, Counter]) -> dict[str, Any]:
    """The samples manifest; each split's ``refused`` (left / right refused-wish commands, counted among its
    ``commands``) only with ``refused_wish_commands`` on."""
    return {
        "features": sample_features(cfg),
        "config": stored_config(cfg),
        "scenes": [{"scene_id": m.scene_id, "source": m.source, "log_dir": str(f)} for m, f in scenes],
        "stats": train_stats(splits["train"], ego_state_floor([f["name"] for f in observation_features(
            cfg.observation)["ego_state"]])) if len(splits["train"]["command"]) else None,
        "gt_layout": GT_LAYOUT,
        "splits": {s: {"scenes": assignment[s], "gt_waypoints": cfg.observation.future_steps,
                       "commands": {c: int((a["command"] == i).sum()) for i, c in enumerate(COMMANDS)},
                       **({"refused": {side: refused[s][side] for side in ("left", "right")}}
                          if cfg.refused_wish_commands else {})}
                   for s, a in splits.items()},
    }

