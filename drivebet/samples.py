"""The samples format: what training and open-loop evaluation read.

A samples folder holds ``manifest.json``, ``files.json`` (every other file's size and sha256,
``drivebet.integrity``; both written last) and one sub-folder per split
(``train``, ``val``, ``test``) with one ``.npy`` file per stored array (``.npy`` rather than
``.npz`` so the same data gives the same bytes, and arrays can be memory-mapped).
B = samples, H = history steps, K = max objects, T = future waypoints, A = GT agent slots,
R = rows of the split's GT table.

What ``load_samples`` returns (``ARRAYS``; what the observation builder produces and
``Planner.plan`` takes, plus target and evaluation arrays):
  ego_history       float32 (B, H, Fh)  past ego poses in the ego frame at the anchor, oldest first
  ego_history_mask  bool    (B, H)      history step exists
  ego_state         float32 (B, Fe)     current ego kinematics / lane features
  objects           float32 (B, K, Fo)  nearest perceived objects, ego frame, nearest first
  objects_mask      bool    (B, K)      object slot is filled
  command           int64   (B,)        0 keep, 1 left, 2 right (from the ego's future lane)
  lanes_ahead       float32 (B, 3, P, 2) optional: centre points of the ego / left / right lane ahead,
                                        ego frame (observation.lanes_ahead; 0 where the mask is False)
  lanes_ahead_mask  bool    (B, 3, P)   the lane exists at that point
  neighbours        float32 (B, 6, F)   optional: gap (m), closing speed (m/s) of the nearest observed
                                        vehicle ahead / behind in the ego, left, right lane (F = 2), with
                                        observation.neighbour_lateral its lateral offset (m) and speed (m/s)
                                        from / across the ego lane as well (F = 4)
  neighbours_mask   bool    (B, 6)      the slot is filled
  target            float32 (B, T, 3)   future ego (x, y, yaw) in the ego frame at the anchor
  target_mask       bool    (B, T)
  gt_boxes          float32 (B, A, T, 5) other agents' future boxes (x, y, yaw, length, width), ego
                                        frame; 0 where the mask is False
  gt_boxes_mask     bool    (B, A, T)
  scene_index       int32   (B,)        index into manifest["scenes"]
  ego_id            int32   (B,)        the ego agent's id in its scene
  anchor_t          float64 (B,)        s
  anchor_pose       float64 (B, 3)      ego world pose at the anchor (x, y, yaw)

Stored GT layout (format version 2). The dense ``gt_boxes`` are 90 % of a sample's bytes and
repeat the same agent states in many samples, so a split stores each scene's agent boxes once,
in a table, and per sample only which rows its slots read and the ego pose to transform them:
  gt_table          float32 (R, 5)      boxes (x, y, yaw, length, width) in the table's frame (for a
                                        built scene: world frame shifted by the scene's rounded mean
                                        position, one block of rows per time step, one row per agent)
  gt_table_valid    bool    (R,)        the agent exists at that row's time
  gt_agents         int32   (B, A)      per slot (nearest agent at the anchor first) its column
                                        offset in the table, -1 for an empty slot
  gt_base           int64   (B,)        table row of the first waypoint, column 0
  gt_step           int64   (B,)        rows from one waypoint to the next
  gt_pose           float32 (B, 5)      ego pose in the table's frame (x, y, yaw) and cos, sin of yaw
Slot a at waypoint k reads row ``gt_base + k * gt_step + gt_agents[:, a]``; its dense box is that
row's box in the ego frame: x, y rotated by -yaw about the pose after subtracting it, yaw minus the
pose yaw wrapped to [-pi, pi] (``dense_gt``, float32 arithmetic in a fixed order, so the result is
bit-identical to what the builder of format 1 stored, on any machine: cos and sin are stored).
The mask is ``gt_agents >= 0 & gt_table_valid[row]``. No agent is dropped: every slot the builder
fills is kept, so every collision test sees exactly the boxes format 1 stored. ``manifest["splits"]
[split]["gt_waypoints"]`` holds T. ``drivebet.sample_writer.write_samples`` takes dense arrays and
stores them as a table in the ego frame (identity pose), which reads back equal (yaws wrapped to
[-pi, pi]).
Format 1 folders (dense ``gt_boxes.npy`` / ``gt_boxes_mask.npy``) are read as they are.

Optional arrays (``OPTIONAL_ARRAYS``, observation switches of the build config): a folder holds
them exactly when its manifest names their features; ``load_samples`` leaves out those a folder
lacks (samples built before they existed), so consumers take ``observation_arrays(arrays)``.

The manifest names every feature column and its unit (``features``), holds the config
that built the samples (``config``), per-split counts and scene ids (``splits``), the
scenes (``scenes``: scene_id, source, log folder) and normalisation statistics from the
train split (``stats``: per array, per feature mean and std; null when the train split is
empty, e.g. a ``data build --split test`` of data that is only evaluated on).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from drivebet.errors import DataError
from drivebet.integrity import checked_read

FORMAT = "drivebet-samples"
VERSION = 2
READABLE_VERSIONS = (1, 2)
# observation-config key -> the value a stored config (a manifest's ``config.observation``, samples format 1-2; a
# run's config.json ``observation``, run format 1-2) that lacks the key means: it was written before the key existed
LEGACY_OBSERVATION = {"lanes_ahead": False, "neighbours": False, "neighbour_lateral": False,
                      "neighbour_lookahead_s": 0.0}
SPLITS = ("train", "val", "test")

# what load_samples returns and write_samples takes: key -> (dtype, ndim)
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
# observation arrays a folder holds when its build config turns them on (stored as they are loaded)
OPTIONAL_ARRAYS: dict[str, tuple[str, int]] = {
    "lanes_ahead": ("float32", 4),
    "lanes_ahead_mask": ("bool", 3),
    "neighbours": ("float32", 3),
    "neighbours_mask": ("bool", 2),
}
ALL_ARRAYS = {**ARRAYS, **OPTIONAL_ARRAYS}
DENSE_GT_KEYS = ("gt_boxes", "gt_boxes_mask")
GT_INDEX: dict[str, tuple[str, int]] = {
    "gt_agents": ("int32", 2),
    "gt_base": ("int64", 1),
    "gt_step": ("int64", 1),
    "gt_pose": ("float32", 2),
}
GT_TABLE: dict[str, tuple[str, int]] = {"gt_table": ("float32", 2), "gt_table_valid": ("bool", 1)}
# what a format-2 split folder stores per sample (one .npy each), besides the GT table
STORED: dict[str, tuple[str, int]] = {**{k: v for k, v in ARRAYS.items() if k not in DENSE_GT_KEYS}, **GT_INDEX}
OPTIONAL_KEYS = tuple(OPTIONAL_ARRAYS)
REQUIRED_OBS_KEYS = ("ego_history", "ego_history_mask", "ego_state", "objects", "objects_mask", "command")
OBS_KEYS = REQUIRED_OBS_KEYS + OPTIONAL_KEYS  # every observation array; the optional ones may be absent
TARGET_KEYS = ("target", "target_mask")
EVAL_KEYS = ("gt_boxes", "gt_boxes_mask", "scene_index", "ego_id", "anchor_t", "anchor_pose")
COMMANDS = ("keep", "left", "right")
IDENTITY_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0], np.float32)  # gt_pose of a table already in the ego frame


def observation_arrays(arrays: dict[str, Any]) -> dict[str, Any]:
    """The observation arrays (``OBS_KEYS``) that ``arrays`` holds: the required ones and whichever
    optional ones it has (what ``Planner.plan`` and the encoders take)."""
    return {k: arrays[k] for k in OBS_KEYS if k in arrays}


def check_arrays(arrays: dict[str, np.ndarray], where: str, spec: dict[str, tuple[str, int]] = ARRAYS,
                 n: int | None = None, n_from: str = "the other arrays") -> int:
    """Validate keys, dtypes, ndims, a common length (``n`` when given, which ``n_from`` names, else
    the first array's) and finiteness of the arrays in ``spec``; return the length. Optional arrays
    (``OPTIONAL_ARRAYS``) in ``spec`` may be absent, but an array and its mask come together. Errors name
    ``where/<key>.npy``."""
    for key, mate in zip(OPTIONAL_KEYS[::2], OPTIONAL_KEYS[1::2], strict=True):
        if key in spec and (key in arrays) != (mate in arrays):
            have, lack = (key, mate) if key in arrays else (mate, key)
            raise DataError(f"{where}/{lack}.npy: missing array '{lack}' (needed with '{have}')")
    for key, (dtype, ndim) in spec.items():
        f = f"{where}/{key}.npy"
        if key not in arrays and key in OPTIONAL_KEYS:
            continue
        if key not in arrays:
            raise DataError(f"{f}: missing array '{key}'")
        a = arrays[key]
        if a.dtype != np.dtype(dtype) or a.ndim != ndim:
            raise DataError(f"{f}: array '{key}' is {a.dtype}{list(a.shape)}, expected {dtype} with {ndim} dims")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise DataError(f"{f}: array '{key}' has {a.shape[0]} rows, but {n_from} say {n}")
        if a.dtype.kind == "f" and a.size and not np.isfinite([a.min(), a.max()]).all():   # NaN spreads to both
            idx = np.argwhere(~np.isfinite(a))[0]
            raise DataError(f"{f}: array '{key}' has NaN/inf at sample {int(idx[0])} (index {idx.tolist()})")
    return int(n or 0)


def check_gt_index(index: dict[str, np.ndarray], rows: int, waypoints: int, where: str) -> None:
    """DataError unless every filled slot of ``index`` (``GT_INDEX`` arrays) reads rows inside a
    ``rows``-row table at all ``waypoints`` waypoints."""
    agents, base, step = index["gt_agents"], index["gt_base"], index["gt_step"]
    if not len(agents):
        return
    for key, a, lowest in (("gt_agents", agents, -1), ("gt_step", step, 0)):
        if a.min(initial=lowest) < lowest:
            raise DataError(f"{where}/{key}.npy: array '{key}' holds {a.min()}, below {lowest}")
    # per sample the lowest and highest filled offset (empty slots hold -1, below every filled one)
    high = np.asarray(agents.max(axis=1), dtype=np.int64)
    low = np.asarray(np.where(agents >= 0, agents, np.iinfo(agents.dtype).max).min(axis=1), dtype=np.int64)
    bad = (high >= 0) & ((base + low < 0) | (base + high + step * max(waypoints - 1, 0) >= rows))
    if bad.any():
        b = int(np.flatnonzero(bad)[0])
        raise DataError(f"{where}/gt_base.npy: sample {b} reads rows outside gt_table.npy ({rows} rows) "
                        f"at its offsets in gt_agents.npy, gt_step.npy")


def dense_gt(index: dict[str, np.ndarray], table: np.ndarray, table_valid: np.ndarray,
             waypoints: int) -> tuple[np.ndarray, np.ndarray]:
    """Dense ego-frame GT boxes (b, A, T, 5) float32 and mask (b, A, T) of b samples from their
    ``GT_INDEX`` arrays (b rows each) and the split's ``gt_table`` (R, 5) / ``gt_table_valid`` (R,).

    The arithmetic is float32 in a fixed order (the builder's of format 1): shift by the pose,
    wrap the yaw difference, rotate with the stored cos and sin. Masked entries are +0.
    """
    agents = np.asarray(index["gt_agents"])
    pose = np.asarray(index["gt_pose"], dtype=np.float32)
    empty = agents < 0
    lin = (np.asarray(index["gt_base"])[:, None, None] + np.asarray(index["gt_step"])[:, None, None]
           * np.arange(waypoints) + agents[:, :, None])                                  # (b, A, T)
    lin = np.where(empty[:, :, None], 0, lin)   # empty slots read row 0 (then masked)
    if len(table) == 0:  # only empty slots can point into an empty table
        table, table_valid = np.zeros((1, 5), np.float32), np.zeros(1, bool)
    mask = ~empty[:, :, None] & np.take(table_valid, lin)
    box = np.take(table, lin, axis=0)                                                    # (b, A, T, 5)
    x, y, yaw = box[..., 0], box[..., 1], box[..., 2]
    x -= pose[:, 0, None, None]
    y -= pose[:, 1, None, None]
    yaw -= pose[:, 2, None, None]
    yaw -= np.float32(2 * np.pi) * np.round(yaw * np.float32(0.5 / np.pi))
    c, s = pose[:, 3, None, None], pose[:, 4, None, None]
    u = c * x
    u += s * y
    v = c * y
    v -= s * x
    x[...], y[...] = u, v
    return np.where(mask[..., None], box, np.float32(0.0)), mask



def read_manifest(path: str | Path) -> dict[str, Any]:
    """Read and check a samples folder's manifest (format versions ``READABLE_VERSIONS``; its size, and
    sha256 on request, against ``files.json``: ``drivebet.integrity.checked_read``)."""
    with checked_read(path, ["manifest.json"]):
        return _read_manifest(path)


def _read_manifest(path: str | Path) -> dict[str, Any]:
    mpath = Path(path) / "manifest.json"
    if not Path(path).is_dir():
        raise DataError(f"{path}: samples folder not found")
    if not mpath.is_file():
        raise DataError(f"{mpath}: missing (not a samples folder, or its build did not finish)")
    try:
        manifest = json.loads(mpath.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{mpath}: not valid JSON: {e}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else manifest
        raise DataError(f"{mpath}: field 'format' is {got!r}, expected {FORMAT!r}")
    if manifest.get("version") not in READABLE_VERSIONS:
        raise DataError(f"{mpath}: field 'version' is {manifest.get('version')!r}; this drivebet reads samples "
                        f"format versions {list(READABLE_VERSIONS)} (rebuild with drivebet data build)")
    for key in ("features", "splits", "stats", "scenes", "config"):
        if key not in manifest:
            raise DataError(f"{mpath}: missing field '{key}'")
    if isinstance(manifest["config"].get("observation"), dict):
        manifest["config"]["observation"] = stored_observation(manifest["config"]["observation"])
    return manifest


def stored_observation(observation: dict[str, Any]) -> dict[str, Any]:
    """A stored observation config (``LEGACY_OBSERVATION``) with every key it lacks set to its value from before
    the key existed, for ``ObservationConfig``, whose defaults are ``configs/samples.yaml``'s."""
    return {**LEGACY_OBSERVATION, **observation}


def train_stats_of(manifest: dict[str, Any], path: str | Path) -> dict[str, Any]:
    """The manifest's train-split normalisation statistics; DataError when the build has none."""
    if not manifest.get("stats"):
        raise DataError(f"{Path(path) / 'manifest.json'}: field 'stats' is null: these samples have no train "
                        f"split (built with --split or splits.train: 0, for evaluation only); train on samples "
                        f"built with training scenes")
    return manifest["stats"]


def _load_npy(f: Path, mmap: bool) -> np.ndarray:
    if not f.is_file():
        raise DataError(f"{f}: missing array file")
    try:
        return np.load(f, mmap_mode="r" if mmap else None, allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise DataError(f"{f}: unreadable (truncated or corrupt): {e}") from e


def load_samples(path: str | Path, split: str = "train", limit: int | None = None,
                 keys: tuple[str, ...] | None = None, mmap: bool = False) -> dict[str, Any]:
    """Load one split as a dict of the ``ARRAYS`` keys (see module docstring), the first ``limit``
    samples; ``keys`` restricts which (optional arrays the folder was built without are left out).

    The result's observation keys are exactly what the observation builder produces, so
    it can be passed to ``Planner.plan``. ``gt_boxes`` / ``gt_boxes_mask`` come dense, as arrays
    (``mmap=False``) or, with ``mmap=True``, as ``GtView``s that compute the dense boxes of the
    samples they are indexed with (``view[start:stop]`` is an ndarray), so a large split is never
    densified at once. Raises DataError naming the file on any mismatch, a file's size differing from
    ``files.json`` included (its sha256 too with ``DRIVEBET_VERIFY=1``; ``drivebet.integrity``).
    """
    manifest = read_manifest(path)
    if split not in manifest["splits"]:
        raise DataError(f"{path}: no split '{split}' (have {sorted(manifest['splits'])})")
    version = manifest["version"]
    want = tuple(k for k in keys or ALL_ARRAYS if k not in OPTIONAL_ARRAYS or k in manifest["features"])
    direct = [k for k in want if version == 1 or k not in DENSE_GT_KEYS]
    gt_files = (*GT_INDEX, *GT_TABLE) if version == 2 and any(k in DENSE_GT_KEYS for k in want) else ()
    with checked_read(path, [f"{split}/{k}.npy" for k in (*direct, *gt_files)]):
        return _read_split(path, manifest, split, want, direct, limit, mmap)


def _read_split(path: str | Path, manifest: dict[str, Any], split: str, want: tuple[str, ...], direct: list[str],
                limit: int | None, mmap: bool) -> dict[str, Any]:
    """``load_samples``' arrays ``want`` of one split; ``direct`` are those stored as they are returned."""
    folder = Path(path) / split
    version = manifest["version"]
    out: dict[str, Any] = {k: _load_npy(folder / f"{k}.npy", mmap)[:limit] for k in direct}
    info = manifest["splits"][split]
    if not isinstance(info.get("n"), int):
        raise DataError(f"{path}/manifest.json: field 'splits.{split}.n' is {info.get('n')!r}, expected an int")
    n = info["n"] if limit is None else min(limit, info["n"])
    counted = f"manifest field 'splits.{split}.n'" + ("" if limit is None else f" and limit={limit}")
    if version == 2 and any(k in DENSE_GT_KEYS for k in want):
        index = {k: _load_npy(folder / f"{k}.npy", mmap)[:limit] for k in GT_INDEX}
        table = {k: _load_npy(folder / f"{k}.npy", mmap) for k in GT_TABLE}
        check_arrays(index, str(folder), GT_INDEX, n, counted)
        rows = check_arrays(table, str(folder), GT_TABLE, info.get("gt_rows"), f"manifest field 'splits.{split}.gt_rows'")
        t = info.get("gt_waypoints")
        if not isinstance(t, int) or t < 1:
            raise DataError(f"{path}/manifest.json: field 'splits.{split}.gt_waypoints' is {t!r}, expected an int >= 1")
        check_gt_index(index, rows, t, str(folder))
        source = GtSource(index, table["gt_table"], table["gt_table_valid"], t)
        for k in DENSE_GT_KEYS:
            if k in want:
                out[k] = GtView(source, k) if mmap else source.dense(slice(None))[DENSE_GT_KEYS.index(k)]
    out = {k: out[k] for k in want}
    spec = {k: v for k, v in {**ALL_ARRAYS, **STORED}.items() if k in direct}
    check_arrays(out, str(folder), spec, n, counted)
    return out


class GtSource:
    """A split's GT index and table; ``dense(rows)`` gives the dense boxes and mask of those
    samples (``dense_gt``), caching the last answer (a batch's boxes and mask are read together)."""

    def __init__(self, index: dict[str, np.ndarray], table: np.ndarray, table_valid: np.ndarray, waypoints: int):
        self.index, self.table, self.table_valid, self.waypoints = index, table, table_valid, waypoints
        self.n, self.agents = index["gt_agents"].shape
        self._last: tuple[bytes, tuple[np.ndarray, np.ndarray]] | None = None

    def dense(self, rows: Any) -> tuple[np.ndarray, np.ndarray]:
        """Boxes (b, A, T, 5) and mask (b, A, T) of samples ``rows`` (a slice or index array)."""
        sel = np.arange(self.n)[rows].ravel()
        key = sel.tobytes()
        if self._last is None or self._last[0] != key:
            part = {k: np.asarray(v[rows if isinstance(rows, slice) else sel]) for k, v in self.index.items()}
            self._last = (key, dense_gt(part, np.asarray(self.table), np.asarray(self.table_valid), self.waypoints))
        return self._last[1]


class GtView:
    """Read-only array-like ``gt_boxes`` (B, A, T, 5) or ``gt_boxes_mask`` (B, A, T) of a split: indexing
    (first axis: an int, slice or index array, then any further indices) computes the dense values
    of just those samples, like reading a memory map; ``np.asarray(view)`` densifies all."""

    def __init__(self, source: GtSource, key: str):
        self.source, self.key = source, key
        self.dtype = np.dtype(ARRAYS[key][0])
        self.shape = (source.n, source.agents, source.waypoints) + ((5,) if key == "gt_boxes" else ())
        self.ndim = len(self.shape)

    def __len__(self) -> int:
        return self.shape[0]

    def _pick(self, first: Any) -> np.ndarray:
        return self.source.dense(first)[DENSE_GT_KEYS.index(self.key)]

    def __getitem__(self, idx: Any) -> np.ndarray:
        first, rest = (idx[0], idx[1:]) if isinstance(idx, tuple) and idx else (idx, ())
        if first is Ellipsis or first is None:
            return np.asarray(self)[idx]
        if np.ndim(first) == 0 and not isinstance(first, slice):
            return self._pick(np.array([first]))[0][rest]
        return self._pick(first)[(slice(None), *rest)]

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        a = self._pick(slice(None))
        return a if dtype is None else a.astype(dtype)


def feature_names(manifest: dict[str, Any], key: str) -> list[str]:
    """Names of the last-axis columns of array ``key`` as listed in the manifest."""
    return [f["name"] for f in manifest["features"][key]]
