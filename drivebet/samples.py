"""The samples format: what training and open-loop evaluation read.

A samples folder holds ``manifest.json`` (written last) and one sub-folder per split
(``train``, ``val``, ``test``) with one ``.npy`` file per array below (``.npy`` rather than
``.npz`` so the same data gives the same bytes, and arrays can be memory-mapped).
B = samples, H = history steps, K = max objects, T = future waypoints, A = max GT agents.

Observation (what the observation builder produces, what ``Planner.plan`` takes):
  ego_history       float32 (B, H, Fh)  past ego poses in the ego frame at the anchor, oldest first
  ego_history_mask  bool    (B, H)      history step exists
  ego_state         float32 (B, Fe)     current ego kinematics / lane features
  objects           float32 (B, K, Fo)  nearest perceived objects, ego frame, nearest first
  objects_mask      bool    (B, K)      object slot is filled
  command           int64   (B,)        0 keep, 1 left, 2 right (from the ego's future lane)
Target:
  target            float32 (B, T, 3)   future ego (x, y, yaw) in the ego frame at the anchor
  target_mask       bool    (B, T)
Evaluation only:
  gt_boxes          float32 (B, A, T, 5) other agents' future boxes (x, y, yaw, length, width), ego frame
  gt_boxes_mask     bool    (B, A, T)
  scene_index       int32   (B,)        index into manifest["scenes"]
  ego_id            int32   (B,)        the ego agent's id in its scene
  anchor_t          float64 (B,)        s
  anchor_pose       float64 (B, 3)      ego world pose at the anchor (x, y, yaw)

The manifest names every feature column and its unit (``features``), holds the config
that built the samples (``config``), per-split counts and scene ids (``splits``), the
scenes (``scenes``: scene_id, source, log folder) and normalisation statistics from the
train split (``stats``: per array, per feature mean and std).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from drivebet.errors import DataError
from drivebet.io import atomic_path, write_json

FORMAT = "drivebet-samples"
VERSION = 1
SPLITS = ("train", "val", "test")

# key -> (dtype, ndim)
ARRAYS: dict[str, tuple[str, int]] = {
    "ego_history": ("float32", 3),
    "ego_history_mask": ("bool", 2),
    "ego_state": ("float32", 2),
    "objects": ("float32", 3),
    "objects_mask": ("bool", 2),
    "command": ("int64", 1),
    "target": ("float32", 3),
    "target_mask": ("bool", 2),
    "gt_boxes": ("float32", 4),
    "gt_boxes_mask": ("bool", 3),
    "scene_index": ("int32", 1),
    "ego_id": ("int32", 1),
    "anchor_t": ("float64", 1),
    "anchor_pose": ("float64", 2),
}
OBS_KEYS = ("ego_history", "ego_history_mask", "ego_state", "objects", "objects_mask", "command")
TARGET_KEYS = ("target", "target_mask")
EVAL_KEYS = ("gt_boxes", "gt_boxes_mask", "scene_index", "ego_id", "anchor_t", "anchor_pose")
COMMANDS = ("keep", "left", "right")


def check_arrays(arrays: dict[str, np.ndarray], where: str) -> int:
    """Validate keys, dtypes, ndims, a common B and finiteness; return B."""
    n = None
    for key, (dtype, ndim) in ARRAYS.items():
        if key not in arrays:
            raise DataError(f"{where}: missing array '{key}'")
        a = arrays[key]
        if a.dtype != np.dtype(dtype) or a.ndim != ndim:
            raise DataError(f"{where}: array '{key}' is {a.dtype}{list(a.shape)}, expected {dtype} with {ndim} dims")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise DataError(f"{where}: array '{key}' has {a.shape[0]} samples, others have {n}")
        if a.dtype.kind == "f" and not np.isfinite(a).all():
            idx = np.argwhere(~np.isfinite(a))[0]
            raise DataError(f"{where}: array '{key}' has NaN/inf at sample {int(idx[0])} (index {idx.tolist()})")
    return int(n or 0)


def write_samples(out: str | Path, splits: dict[str, dict[str, np.ndarray]], manifest: dict[str, Any]) -> Path:
    """Write a samples folder atomically: every split's arrays, then ``manifest.json``.

    ``manifest`` must hold ``features``, ``config``, ``scenes`` and ``stats``; ``splits``
    counts are filled in here.
    """
    out = Path(out)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        _write_folder(tmp, out, splits, manifest)
    return out


def commit_samples(folder: str | Path, out: str | Path, splits: dict[str, dict[str, np.ndarray]],
                   manifest: dict[str, Any]) -> Path:
    """Turn a temporary ``folder`` whose split arrays were filled in place into the samples folder ``out``.

    Arrays that are memory maps of ``folder/<split>/<key>.npy`` (``allocate_split``) are flushed
    where they lie instead of being written again; any other array is saved. Then the arrays are
    checked, ``manifest.json`` written, and ``folder`` renamed onto ``out`` (replacing it).
    """
    folder, out = Path(folder), Path(out)
    _write_folder(folder, out, splits, manifest)
    old = out.with_name(f".{out.name}.old-{os.getpid()}")
    if out.exists():
        os.replace(out, old)
    os.replace(folder, out)
    if old.exists():
        shutil.rmtree(old)
    return out


def allocate_split(folder: str | Path, split: str, n: int, row_shapes: dict[str, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Memory-mapped, zero-filled ``.npy`` arrays for ``n`` samples of one split inside ``folder``,
    to be filled in place and committed with ``commit_samples``; ``row_shapes`` per array key."""
    (Path(folder) / split).mkdir(parents=True, exist_ok=True)
    if n == 0:  # an empty file cannot be memory-mapped; commit_samples saves these
        return {k: np.zeros((0, *row_shapes[k]), dtype=ARRAYS[k][0]) for k in ARRAYS}
    return {k: np.lib.format.open_memmap(Path(folder) / split / f"{k}.npy", mode="w+", dtype=ARRAYS[k][0],
                                         shape=(n, *row_shapes[k])) for k in ARRAYS}


def _write_folder(folder: Path, out: Path, splits: dict[str, dict[str, np.ndarray]], manifest: dict[str, Any]) -> None:
    manifest = dict(manifest, format=FORMAT, version=VERSION)
    manifest["splits"] = {k: dict(v) for k, v in manifest.get("splits", {}).items()}
    for split, arrays in splits.items():
        n = check_arrays(arrays, f"{out}/{split}")
        (folder / split).mkdir(exist_ok=True)
        for key in ARRAYS:
            a, path = arrays[key], folder / split / f"{key}.npy"
            if isinstance(a, np.memmap) and a.filename is not None and Path(a.filename) == path.resolve():
                a.flush()
            else:
                np.save(path, np.ascontiguousarray(a), allow_pickle=False)
        manifest["splits"].setdefault(split, {})["n"] = n
    write_json(folder / "manifest.json", manifest)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """Read and check a samples folder's manifest."""
    mpath = Path(path) / "manifest.json"
    if not Path(path).is_dir():
        raise DataError(f"{path}: samples folder not found")
    if not mpath.is_file():
        raise DataError(f"{mpath}: missing (not a samples folder, or its build did not finish)")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise DataError(f"{mpath}: not valid JSON: {e}") from e
    if manifest.get("format") != FORMAT:
        raise DataError(f"{mpath}: field 'format' is {manifest.get('format')!r}, expected {FORMAT!r}")
    for key in ("features", "splits", "stats", "scenes", "config"):
        if key not in manifest:
            raise DataError(f"{mpath}: missing field '{key}'")
    return manifest


def load_samples(path: str | Path, split: str = "train", limit: int | None = None,
                 keys: tuple[str, ...] | None = None, mmap: bool = False) -> dict[str, np.ndarray]:
    """Load one split as a dict of arrays (see module docstring), the first ``limit`` samples.

    The result's observation keys are exactly what the observation builder produces, so
    it can be passed to ``Planner.plan``. Raises DataError naming the file on any mismatch.
    """
    manifest = read_manifest(path)
    if split not in manifest["splits"]:
        raise DataError(f"{path}: no split '{split}' (have {sorted(manifest['splits'])})")
    folder = Path(path) / split
    out: dict[str, np.ndarray] = {}
    for key in keys or tuple(ARRAYS):
        f = folder / f"{key}.npy"
        if not f.is_file():
            raise DataError(f"{f}: missing array file")
        try:
            a = np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
        except (ValueError, OSError, EOFError) as e:
            raise DataError(f"{f}: unreadable (truncated or corrupt): {e}") from e
        out[key] = a[:limit] if limit is not None else a
    if keys is None:
        n = check_arrays(out, str(folder))
        expected = manifest["splits"][split]["n"]
        if limit is None and n != expected:
            raise DataError(f"{folder}: {n} samples but manifest field 'splits.{split}.n' says {expected}")
    return out


def feature_names(manifest: dict[str, Any], key: str) -> list[str]:
    """Names of the last-axis columns of array ``key`` as listed in the manifest."""
    return [f["name"] for f in manifest["features"][key]]
