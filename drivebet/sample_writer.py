"""Writing samples folders (the format is ``drivebet.samples``'): from dense arrays (``write_samples``), or
split by split in row blocks into a scratch folder (``SplitWriter``) that becomes the folder
(``commit_samples``). Every array is checked before anything is renamed into place."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from drivebet.errors import DataError
from drivebet.integrity import write_file_list
from drivebet.io import atomic_path, write_json
from drivebet.samples import (
    ALL_ARRAYS,
    FORMAT,
    GT_TABLE,
    IDENTITY_POSE,
    OPTIONAL_ARRAYS,
    OPTIONAL_KEYS,
    STORED,
    VERSION,
    check_arrays,
    check_gt_index,
)


def encode_dense_gt(boxes: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """``GT_INDEX`` and ``GT_TABLE`` arrays that ``dense_gt`` reads back as ``boxes`` (B, A, T, 5),
    ``mask`` (B, A, T): one table row per (sample, filled slot, waypoint), identity pose.

    Masked-out boxes read back as 0 and yaws wrapped to [-pi, pi].
    """
    b, a, t = mask.shape
    filled = mask.any(axis=2)                                                            # (B, A)
    rank = np.cumsum(filled, axis=1) - 1
    count = filled.sum(axis=1)
    base = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64) * t
    return {"gt_agents": np.where(filled, rank * t, -1).astype(np.int32), "gt_base": base,
            "gt_step": np.ones(b, np.int64), "gt_pose": np.tile(IDENTITY_POSE, (b, 1)),
            "gt_table": np.ascontiguousarray(boxes[filled].reshape(-1, 5), dtype=np.float32),
            "gt_table_valid": np.ascontiguousarray(mask[filled].reshape(-1))}


def write_samples(out: str | Path, splits: dict[str, dict[str, np.ndarray]], manifest: dict[str, Any]) -> Path:
    """Write a samples folder atomically from dense arrays (``ARRAYS``, as ``load_samples`` returns
    them): every split's arrays (GT boxes as a table, see the module docstring), then ``manifest.json``.

    ``manifest`` must hold ``features``, ``config``, ``scenes`` and ``stats``; ``splits``
    counts are filled in here.
    """
    out = Path(out)
    manifest = dict(manifest, splits={k: dict(v) for k, v in manifest.get("splits", {}).items()})
    stored = {}
    for split, arrays in splits.items():
        check_arrays(arrays, f"{out}/{split}", ALL_ARRAYS)
        boxes, mask = arrays["gt_boxes"], arrays["gt_boxes_mask"]
        if boxes.shape[:3] != mask.shape or boxes.shape[3] != 5:
            raise DataError(f"{out}/{split}: array 'gt_boxes' has shape {list(boxes.shape)} and 'gt_boxes_mask' "
                            f"{list(mask.shape)}, expected (B, A, T, 5) and (B, A, T)")
        stored[split] = {k: arrays[k] for k in (*STORED, *OPTIONAL_ARRAYS) if k in arrays}
        stored[split].update(encode_dense_gt(arrays["gt_boxes"], arrays["gt_boxes_mask"]))
        manifest["splits"].setdefault(split, {})["gt_waypoints"] = arrays["gt_boxes"].shape[2]
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        _write_folder(tmp, out, stored, manifest)
    return out


def commit_samples(folder: str | Path, out: str | Path, splits: dict[str, dict[str, np.ndarray]],
                   manifest: dict[str, Any]) -> Path:
    """Turn a temporary ``folder`` whose split arrays were filled in place into the samples folder ``out``.

    ``splits`` holds per split the stored arrays (``STORED`` and ``GT_TABLE`` keys) and
    ``manifest["splits"][split]["gt_waypoints"]`` the waypoint count T. Arrays that are memory
    maps of ``folder/<split>/<key>.npy`` (``SplitWriter``) stay where they lie (written back by the
    kernel like any other file) instead of being written again; any other array is saved. Then the arrays are checked, ``manifest.json``
    written, and ``folder`` renamed onto ``out`` (replacing it).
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


class SplitWriter:
    """The stored arrays of one split, written row block by row block, in order, as ``.npy`` files in
    ``folder/<split>/`` (every ``STORED`` key, and the ``OPTIONAL_ARRAYS`` that ``row_shapes`` names;
    ``row_shapes`` per key), for ``n`` samples in all. ``close`` returns them as read-only memory maps of
    those files, which ``commit_samples`` leaves in place. Sequential writes instead of filling a
    writable memory map: no page fault per 4 kB of new file (~0.2 s of system time per 100k samples)."""

    def __init__(self, folder: str | Path, split: str, n: int, row_shapes: dict[str, tuple[int, ...]]):
        self.where = Path(folder) / split
        self.where.mkdir(parents=True, exist_ok=True)
        self.n, self.filled = n, 0
        self.spec = {k: (np.dtype(dtype), (n, *row_shapes[k])) for k, (dtype, _) in {**STORED, **OPTIONAL_ARRAYS}.items()
                     if k in row_shapes}
        self.files = {}
        for k, (dtype, shape) in self.spec.items():
            f = open(self.where / f"{k}.npy", "wb")  # closed by close / discard
            np.lib.format.write_array_header_1_0(f, {"descr": np.lib.format.dtype_to_descr(dtype),
                                                     "fortran_order": False, "shape": shape})
            self.files[k] = f

    def append(self, batch: dict[str, np.ndarray]) -> None:
        """Write the next rows: ``batch`` holds every key, each with the same number of rows (cast and
        broadcast to the row shape as an assignment into the array would)."""
        m = len(batch["command"])
        if self.filled + m > self.n:
            raise DataError(f"{self.where}: {self.filled + m} samples written, {self.n} allocated")
        for k, f in self.files.items():
            dtype, shape = self.spec[k]
            v = batch[k]
            if not (isinstance(v, np.ndarray) and v.dtype == dtype and v.shape == (m, *shape[1:])
                    and v.flags.c_contiguous):
                block = np.empty((m, *shape[1:]), dtype)
                block[...] = v
                v = block
            f.write(v.data)
        self.filled += m

    def discard(self) -> None:
        """Close the files (a build that failed; its scratch folder is removed)."""
        for f in self.files.values():
            f.close()

    def close(self) -> dict[str, np.ndarray]:
        """Finish the files; the split's arrays (read-only memory maps; empty arrays for n = 0)."""
        self.discard()
        if self.filled != self.n:
            raise DataError(f"{self.where}: {self.filled} samples written, {self.n} allocated")
        if self.n == 0:  # an empty file cannot be memory-mapped; commit_samples saves these
            return {k: np.zeros(shape, dtype) for k, (dtype, shape) in self.spec.items()}
        return {k: np.load(self.where / f"{k}.npy", mmap_mode="r") for k in self.spec}


def _write_folder(folder: Path, out: Path, splits: dict[str, dict[str, np.ndarray]], manifest: dict[str, Any]) -> None:
    manifest = dict(manifest, format=FORMAT, version=VERSION)
    manifest["splits"] = {k: dict(v) for k, v in manifest.get("splits", {}).items()}
    for split, arrays in splits.items():
        where = f"{out}/{split}"
        info = manifest["splits"].setdefault(split, {})
        if "gt_waypoints" not in info:
            raise DataError(f"{where}: manifest field 'splits.{split}.gt_waypoints' is missing")
        n = check_arrays(arrays, where, {**STORED, **OPTIONAL_ARRAYS})
        rows = check_arrays(arrays, where, GT_TABLE)
        check_gt_index(arrays, rows, info["gt_waypoints"], where)
        for key in OPTIONAL_KEYS:
            if (key in arrays) != (key in manifest.get("features", {})):
                raise DataError(f"{where}/{key}.npy: array '{key}' is {'there' if key in arrays else 'missing'} "
                                f"but manifest field 'features.{key}' is {'missing' if key in arrays else 'there'}")
        (folder / split).mkdir(exist_ok=True)
        for key in (*STORED, *(k for k in OPTIONAL_ARRAYS if k in arrays), *GT_TABLE):
            a, path = arrays[key], folder / split / f"{key}.npy"
            in_place = isinstance(a, np.memmap) and a.filename is not None and Path(a.filename) == path.resolve()
            if not in_place:  # a map filled in place is the file already (not msynced: no file here is fsynced)
                np.save(path, np.ascontiguousarray(a), allow_pickle=False)
        info.update(n=n, gt_rows=rows)
    write_json(folder / "manifest.json", manifest)
    write_file_list(folder)

