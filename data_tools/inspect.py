"""``drivebet data inspect PATH [--plot OUT.png]``: summarise (and draw) a scene-log or samples folder.

Scene logs: scenes, sources, agents, frames, ego candidates, crashes, left/right lane
changes (of all agents and of ego candidates, detected from the road geometry as in the
sample builder's commands; raw ``lane_id`` switches are shown too), refused lane-change wishes
(agent frames of the optional ``refused_wish`` column), perturbation bursts and perturbed frames
(recovery data), speed distribution.
Samples: samples and scenes per split, command counts (and the refused-wish commands among them,
from the manifest, where the build labelled them), object fill, each feature's range,
recovery samples (anchors at most ``--recovery-s`` after the end of a perturbation burst of
their ego, read from the scene logs the manifest names), the distribution of the ego's
|lateral offset| and |heading error| from its lane, and what they cover (``data_tools.coverage``).
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from data_tools.build.scene import DenseScene, dense_scene
from data_tools.coverage import coverage, plot_coverage, print_coverage
from drivebet.errors import DataError
from drivebet.road import RoadGeometry, lane_changes
from drivebet.samples import COMMANDS, SPLITS, load_samples, read_manifest
from drivebet.scenelog import manifest_scene_metas, read_scene_agents, read_scenes_index

RANGE_KEYS = {"ego_history": "ego_history_mask", "ego_state": None, "objects": "objects_mask", "target": "target_mask"}
SPEED_PERCENTILES = (0, 5, 25, 50, 75, 95, 100)
OFFSET_PERCENTILES = (50, 90, 99)
RECOVERY_S = 3.0  # s after a burst's last perturbed frame within which an anchor counts as a recovery sample


def scene_lane_changes(dense: DenseScene, geom: RoadGeometry, columns: np.ndarray) -> tuple[int, int]:
    """(left, right) lane changes of the agent ``columns`` over the whole scene."""
    st = dense.state[:, columns]
    steps = lane_changes(geom, st[..., 0:2], st[..., 2], dense.valid[:, columns])
    return int((steps > 0).sum()), int((steps < 0).sum())


def summarise_scene_log(folder: Path) -> dict[str, Any]:
    """Counts and distributions of a scene-log folder (see module docstring)."""
    scenes = read_scenes_index(folder)
    totals = Counter()
    speeds = []
    for meta in scenes:
        df = read_scene_agents(folder, meta.scene_id)
        dense = dense_scene(df, meta.n_frames, str(folder / "agents" / f"{meta.scene_id}.parquet"))
        geom = RoadGeometry(meta.road)
        ego = dense.columns_of(meta.ego_candidates)
        left, right = scene_lane_changes(dense, geom, np.arange(len(dense.agent_ids)))
        ego_left, ego_right = scene_lane_changes(dense, geom, ego)
        lid = dense.lane_id
        both = dense.valid[1:] & dense.valid[:-1]
        wish = dense.refused_wish if dense.refused_wish is not None else np.zeros((0, 0), np.int8)
        totals.update(refused_left=int((wish == 1).sum()), refused_right=int((wish == 2).sum()),
                      refused_logged=int(dense.refused_wish is not None))
        totals.update(agents=len(dense.agent_ids), rows=len(df), frames=dense.n_frames, ego_candidates=len(ego),
                      crashed=int(meta.crashed), left=left, right=right, ego_left=ego_left, ego_right=ego_right,
                      lane_id_switches=int((both & (lid[1:] != lid[:-1])).sum()),
                      bursts=sum(len(iv) for iv in meta.perturbed.values()), perturbed_agents=len(meta.perturbed),
                      perturbed_frames=sum(f1 - f0 + 1 for iv in meta.perturbed.values() for f0, f1 in iv))
        speeds.append(df["speed"].to_numpy())
    sp = np.concatenate(speeds)
    return {
        "scenes": len(scenes),
        "sources": dict(Counter(m.source for m in scenes)),
        "duration_s": float(sum(m.n_frames * m.dt for m in scenes)),
        **dict(totals),
        "speed_mean": float(sp.mean()),
        "speed_percentiles": {p: float(v) for p, v in zip(SPEED_PERCENTILES, np.percentile(sp, SPEED_PERCENTILES),
                                                          strict=True)},
    }


def feature_ranges(arrays: dict[str, np.ndarray], manifest: dict[str, Any]) -> list[tuple[str, float, float, float]]:
    """(key.feature, min, mean, max) over the valid rows of the observation and target arrays."""
    rows = []
    for key, mask_key in RANGE_KEYS.items():
        a = arrays[key]
        v = a[arrays[mask_key]] if mask_key else a
        names = [f["name"] for f in manifest["features"][key]]
        v = v.reshape(-1, v.shape[-1])
        for i, name in enumerate(names):
            col = v[:, i]
            rows.append((f"{key}.{name}", *(map(float, (col.min(), col.mean(), col.max())) if len(col) else
                                            (np.nan, np.nan, np.nan))))
    return rows


def recovery_mask(manifest: dict[str, Any], arrays: dict[str, np.ndarray], recovery_s: float = RECOVERY_S
                  ) -> np.ndarray | None:
    """(B,) bool: the sample's anchor lies 0..``recovery_s`` s after the last perturbed frame of a burst of
    its ego (``SceneMeta.perturbed`` of the scene logs named in the manifest); None when a log is gone."""
    scene_index, ego_id, anchor_t = (np.asarray(arrays[k]) for k in ("scene_index", "ego_id", "anchor_t"))
    metas = manifest_scene_metas(manifest["scenes"])
    out = np.zeros(len(scene_index), dtype=bool)
    for si in np.unique(scene_index).tolist():
        meta = metas[si]
        if meta is None:
            return None
        rows = np.flatnonzero(scene_index == si)
        frame = np.round(anchor_t[rows] / meta.dt).astype(np.int64)
        for agent, intervals in meta.perturbed.items():
            ends = np.array([f1 for _, f1 in intervals], dtype=np.int64)
            mine = ego_id[rows] == agent
            k = np.searchsorted(ends, frame[mine], side="right") - 1            # last burst ended at or before
            since = np.where(k >= 0, frame[mine] - ends[np.maximum(k, 0)], -1)
            out[rows[mine]] = (k >= 0) & (since * meta.dt <= recovery_s + 1e-9)
    return out


def lane_offsets(arrays: dict[str, np.ndarray], manifest: dict[str, Any]) -> dict[str, np.ndarray]:
    """|lane_lateral| (m) and |lane_yaw| (rad) of every sample's ego (``ego_state`` features)."""
    names = [f["name"] for f in manifest["features"]["ego_state"]]
    state = np.asarray(arrays["ego_state"])
    return {k: np.abs(state[:, names.index(k)]) for k in ("lane_lateral", "lane_yaw") if k in names}


def summarise_samples(folder: Path, recovery_s: float = RECOVERY_S) -> dict[str, Any]:
    """Per-split counts, commands, object fill, feature ranges, recovery samples and lane offsets of a samples
    folder."""
    manifest = read_manifest(folder)
    splits = {}
    merged: dict[str, list[np.ndarray]] = {}
    for split in SPLITS:
        if split not in manifest["splits"]:
            continue
        a = load_samples(folder, split, mmap=True)
        splits[split] = {"samples": int(len(a["command"])), "scenes": len(manifest["splits"][split].get("scenes", [])),
                         "commands": {c: int((a["command"] == i).sum()) for i, c in enumerate(COMMANDS)},
                         "refused": manifest["splits"][split].get("refused"),
                         "objects_per_sample": float(a["objects_mask"].sum(axis=1).mean()) if len(a["command"]) else 0.0}
        for key in ("ego_history", "ego_history_mask", "ego_state", "objects", "objects_mask", "target", "target_mask",
                    "scene_index", "ego_id", "anchor_t"):
            merged.setdefault(key, []).append(np.asarray(a[key]))
    arrays = {k: np.concatenate(v) for k, v in merged.items()}
    recovery = recovery_mask(manifest, arrays, recovery_s)
    offsets = lane_offsets(arrays, manifest)
    groups = {"all": np.ones(len(arrays["scene_index"]), dtype=bool)}
    if recovery is not None and recovery.any():
        groups["recovery"] = recovery
    return {"splits": splits, "ranges": feature_ranges(arrays, manifest), "scenes": len(manifest["scenes"]),
            "recovery_s": recovery_s, "recovery_samples": None if recovery is None else int(recovery.sum()),
            "lane_offsets": {g: {k: {p: float(v) for p, v in zip(OFFSET_PERCENTILES,
                                                                 np.percentile(x[m], OFFSET_PERCENTILES), strict=True)}
                                 for k, x in offsets.items()} for g, m in groups.items() if m.any()}}


def _print_scene_log(s: dict[str, Any]) -> None:
    print(f"scene log: {s['scenes']} scenes ({', '.join(f'{k} {v}' for k, v in s['sources'].items())}), "
          f"{s['duration_s']:.1f} s, {s['frames']} frames, {s['agents']} agents, {s['rows']} agent states")
    print(f"ego candidates: {s['ego_candidates']}   crashed scenes: {s['crashed']}")
    print(f"lane changes (all agents):      left {s['left']}   right {s['right']}")
    print(f"lane changes (ego candidates):  left {s['ego_left']}   right {s['ego_right']}")
    print(f"lane_id switches (raw column, includes lane joints): {s['lane_id_switches']}")
    print(f"refused lane-change wishes (agent frames): left {s['refused_left']}   right {s['refused_right']}"
          f"   ({s['refused_logged']} of {s['scenes']} scenes log them)")
    print(f"perturbation bursts: {s['bursts']} on {s['perturbed_agents']} agents, {s['perturbed_frames']} perturbed "
          f"frames")
    pct = "  ".join(f"p{p} {v:.1f}" for p, v in s["speed_percentiles"].items())
    print(f"speed m/s: mean {s['speed_mean']:.2f}  {pct}")


def _print_samples(s: dict[str, Any]) -> None:
    print(f"samples: {s['scenes']} scenes")
    for split, v in s["splits"].items():
        cmds = "  ".join(f"{k} {n}" for k, n in v["commands"].items())
        if v["refused"] is not None:
            cmds += "  (refused " + "  ".join(f"{k} {n}" for k, n in v["refused"].items()) + ")"
        print(f"  {split:<5} {v['samples']:>8} samples  {v['scenes']:>4} scenes  {cmds}  "
              f"objects/sample {v['objects_per_sample']:.1f}")
    rec = s["recovery_samples"]
    print(f"recovery samples (anchor <= {s['recovery_s']:g} s after a perturbation burst of its ego): "
          + ("unknown (scene logs not found)" if rec is None else str(rec)))
    for group, offsets in s["lane_offsets"].items():
        for name, pct in offsets.items():
            print(f"  |{name}| ({group}): " + "  ".join(f"p{p} {v:.4f}" for p, v in pct.items()))
    print(f"{'feature':<28} {'min':>10} {'mean':>10} {'max':>10}")
    for name, lo, mean, hi in s["ranges"]:
        print(f"{name:<28} {lo:>10.3f} {mean:>10.3f} {hi:>10.3f}")


def _plot_scene_log(folder: Path, out: str, scene_id: str | None, frame: int | None) -> Path:
    from data_tools.plot import plot_scene

    scenes = read_scenes_index(folder)
    meta = scenes[0] if scene_id is None else next((m for m in scenes if m.scene_id == scene_id), None)
    if meta is None:
        raise DataError(f"{folder}/scenes.json: no scene {scene_id!r} (have {[m.scene_id for m in scenes][:5]} ...)")
    df = read_scene_agents(folder, meta.scene_id)
    dense = dense_scene(df, meta.n_frames, str(folder / "agents" / f"{meta.scene_id}.parquet"))
    f = dense.n_frames // 2 if frame is None else frame
    if not 0 <= f < dense.n_frames:
        raise DataError(f"--frame {f}: scene {meta.scene_id} has frames 0..{dense.n_frames - 1}")
    return plot_scene(meta.road, dense.state, dense.valid, dense.agent_type, f, out,
                      title=f"{meta.scene_id} ({meta.source}) frame {f}", ego_columns=dense.columns_of([meta.recorded_ego]))


def _plot_sample(folder: Path, out: str, split: str, index: int) -> Path:
    from data_tools.plot import plot_sample

    manifest = read_manifest(folder)
    a = load_samples(folder, split, mmap=True)
    if not 0 <= index < len(a["command"]):
        raise DataError(f"--index {index}: split {split} of {folder} has {len(a['command'])} samples")
    sample = {k: np.asarray(v[index]) for k, v in a.items()}
    scene = manifest["scenes"][int(sample["scene_index"])]
    meta = manifest_scene_metas([scene])[0]
    road = None if meta is None else meta.road
    command = COMMANDS[int(sample["command"])]
    title = (f"{scene['scene_id']} ego {int(sample['ego_id'])} t={float(sample['anchor_t']):.1f} s "
             f"command {command}" + ("" if road else " (road not found)"))
    return plot_sample(sample, out, road, title)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("path", help="a scene-log folder (with scenes.json) or a samples folder (with manifest.json)")
    parser.add_argument("--plot", metavar="OUT.png", default=None, help="also draw a scene or a sample to this PNG")
    parser.add_argument("--scene", default=None, help="scene id to draw (scene logs; default: the first)")
    parser.add_argument("--frame", type=int, default=None, help="frame to draw (scene logs; default: the middle)")
    parser.add_argument("--split", default="train", choices=SPLITS, help="split of the sample to draw (samples)")
    parser.add_argument("--index", type=int, default=0, help="index of the sample to draw within --split (samples)")
    parser.add_argument("--coverage", metavar="OUT.png", default=None,
                        help="samples: also plot what they cover (speed, leader gap and TTC, lanes, hazards in view, "
                             "scene roads and events)")
    parser.add_argument("--recovery-s", type=float, default=RECOVERY_S,
                        help=f"an anchor this many s or less after a perturbation burst of its ego is a recovery sample "
                             f"(samples; default {RECOVERY_S:g})")


def run(args: argparse.Namespace) -> int:
    folder = Path(args.path)
    if (folder / "scenes.json").is_file():
        _print_scene_log(summarise_scene_log(folder))
        if args.plot:
            print(f"wrote {_plot_scene_log(folder, args.plot, args.scene, args.frame)}")
    elif (folder / "manifest.json").is_file():
        _print_samples(summarise_samples(folder, args.recovery_s))
        cover = coverage(folder)
        print_coverage(cover)
        if args.coverage:
            print(f"wrote {plot_coverage(cover, args.coverage, title=f'coverage of {folder}')}")
        if args.plot:
            print(f"wrote {_plot_sample(folder, args.plot, args.split, args.index)}")
    else:
        raise DataError(f"{folder}: neither a scene-log folder (scenes.json) nor a samples folder (manifest.json)")
    return 0
