"""The scene log: the one format every data source converts into.

A scene-log folder holds

- ``scenes.json``: ``{"format": "drivebet-scenelog", "version": 1, "scenes": [meta, ...]}``,
  written after every agent table, so a folder without it is unfinished;
- ``files.json``: every other file's size and sha256 (``drivebet.integrity``), written with it;
- ``agents/<scene_id>.parquet``: one row per (frame, agent) of that scene with the columns
  in ``AGENT_COLUMNS`` (world frame: x east, y north, yaw CCW from +x; box centre; SI units), and any
  of the ``OPTIONAL_COLUMNS`` its recorder logs (a table without one reads as that column's default:
  ``refused_wish`` 0, no wish; logs written before the column existed are read as they were).

Per-scene metadata (``SceneMeta``) holds the source, generator config and seed, dt, the
agents that may serve as ego, whether the recorded ego crashed, the frames where an agent's
controls were perturbed (``perturbed``: agent id -> ``[first, last]`` frame intervals,
inclusive, sorted and disjoint; those frames are not the agent's own driving), and the road:
every lane as a centre polyline with a width (``Road``), enough for lane index, lateral
offset, drivable area and off-road.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from drivebet.errors import DataError
from drivebet.integrity import checked_read, write_file_list
from drivebet.io import atomic_path, write_json

FORMAT = "drivebet-scenelog"
VERSION = 1

# name -> (numpy dtype, unit / meaning)
AGENT_COLUMNS: dict[str, tuple[str, str]] = {
    "scene_id": ("object", "scene identifier (string)"),
    "frame": ("int32", "frame index, t = frame * dt"),
    "t": ("float64", "s"),
    "agent_id": ("int32", "agent identifier, unique within the scene"),
    "x": ("float64", "m, box centre, world frame"),
    "y": ("float64", "m, box centre, world frame"),
    "yaw": ("float64", "rad, CCW from +x"),
    "speed": ("float64", "m/s"),
    "vx": ("float64", "m/s, world frame"),
    "vy": ("float64", "m/s, world frame"),
    "length": ("float64", "m"),
    "width": ("float64", "m"),
    "agent_type": ("int8", "0 car, 1 truck, 2 static (an obstacle: speed 0, never an ego)"),
    "lane_id": ("int32", "lane id in the scene's road, -1 if unknown"),
}
# columns a recorder may add after AGENT_COLUMNS (name -> (dtype, meaning)); absent: every row holds its default
OPTIONAL_COLUMNS: dict[str, tuple[str, str]] = {
    "refused_wish": ("int8", "lane change the agent wants and refuses as unsafe or blocked this frame: 0 none, "
                             "1 left, 2 right"),
}
OPTIONAL_DEFAULTS: dict[str, int] = {"refused_wish": 0}
REFUSED_NONE, REFUSED_LEFT, REFUSED_RIGHT = 0, 1, 2
FLOAT_COLUMNS = [c for c, (dt, _) in AGENT_COLUMNS.items() if dt.startswith("float")]
AGENT_TYPES = {"car": 0, "truck": 1, "static": 2}
# physical ranges [low, high] a value must lie in (larger values are corrupt data, not driving)
VALUE_RANGES: dict[str, tuple[float, float]] = {
    "frame": (0, 2**31 - 1), "t": (-1e7, 1e7), "agent_id": (0, 2**31 - 1), "x": (-1e7, 1e7), "y": (-1e7, 1e7),
    "yaw": (-1e3, 1e3), "speed": (-1e3, 1e3), "vx": (-1e3, 1e3), "vy": (-1e3, 1e3), "length": (1e-3, 1e3),
    "width": (1e-3, 1e3), "agent_type": (0, max(AGENT_TYPES.values())), "lane_id": (-1, 2**31 - 1),
    "refused_wish": (REFUSED_NONE, REFUSED_RIGHT),
}


@dataclass
class Lane:
    """One lane: centre polyline (P, 2) in world metres, constant width, travel along the polyline."""

    lane_id: int
    centerline: np.ndarray
    width: float
    name: str = ""

    def to_json(self) -> dict[str, Any]:
        return {"lane_id": int(self.lane_id), "name": self.name, "width": float(self.width),
                "centerline": np.round(np.asarray(self.centerline, dtype=np.float64), 4).tolist()}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Lane:
        return cls(lane_id=int(d["lane_id"]), centerline=np.asarray(d["centerline"], dtype=np.float64),
                   width=float(d["width"]), name=str(d.get("name", "")))


@dataclass
class Road:
    """A scene's road: its lanes. ``lanes[i].lane_id`` is what ``lane_id`` columns refer to."""

    lanes: list[Lane]

    def to_json(self) -> dict[str, Any]:
        return {"lanes": [ln.to_json() for ln in self.lanes]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Road:
        return cls(lanes=[Lane.from_json(x) for x in d["lanes"]])


@dataclass
class SceneMeta:
    """Metadata of one scene (see module docstring)."""

    scene_id: str
    source: str  # "highway-env" | "sumo" | "highd" | ...
    dt: float
    n_frames: int
    road: Road
    ego_candidates: list[int]
    seed: int = 0
    generator: dict[str, Any] = field(default_factory=dict)
    recorded_ego: int = -1  # the agent the recorder drove (highway-env), -1 if none
    crashed: bool = False  # the recorded ego crashed
    crash_frame: int = -1
    # agent id -> [[first, last], ...] frames (inclusive) produced by perturbed controls (recovery data)
    perturbed: dict[int, list[list[int]]] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        d["road"] = self.road.to_json()
        d["ego_candidates"] = [int(x) for x in self.ego_candidates]
        d["perturbed"] = {str(int(a)): [[int(f0), int(f1)] for f0, f1 in iv] for a, iv in sorted(self.perturbed.items())}
        return d

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> SceneMeta:
        d = dict(d)
        d["road"] = Road.from_json(d["road"])
        if isinstance(d.get("perturbed"), dict):  # JSON keys are strings; _check_meta names any that is no agent id
            d["perturbed"] = {int(k) if isinstance(k, str) and k.isdigit() else k: v for k, v in d["perturbed"].items()}
        return cls(**d)

    def perturbed_frames(self, agent_ids: np.ndarray) -> np.ndarray:
        """(n_frames, len(agent_ids)) bool: frame f of agent column j was produced by perturbed controls."""
        out = np.zeros((self.n_frames, len(agent_ids)), dtype=bool)
        for j, a in enumerate(np.asarray(agent_ids).tolist()):
            for f0, f1 in self.perturbed.get(int(a), []):
                out[f0:f1 + 1, j] = True
        return out


def table_columns(names: Any) -> dict[str, tuple[str, str]]:
    """The columns a scene-log table with column ``names`` holds: every ``AGENT_COLUMNS`` entry, then the
    ``OPTIONAL_COLUMNS`` among ``names``, in that order (name -> (dtype, meaning))."""
    names = set(names)
    return {**AGENT_COLUMNS, **{k: v for k, v in OPTIONAL_COLUMNS.items() if k in names}}


def agents_frame(columns: dict[str, np.ndarray], scene_id: str) -> pd.DataFrame:
    """A DataFrame with exactly AGENT_COLUMNS and the OPTIONAL_COLUMNS that ``columns`` holds, in order and
    dtype, sorted by (frame, agent_id)."""
    n = len(next(iter(columns.values())))
    data = {}
    for name, (dtype, _) in table_columns(columns).items():
        if name == "scene_id":
            data[name] = np.full(n, scene_id, dtype=object)
        else:
            data[name] = np.asarray(columns[name]).astype(dtype)
    df = pd.DataFrame(data)
    return df.sort_values(["frame", "agent_id"], kind="stable").reset_index(drop=True)


def write_scene_agents(folder: str | Path, scene_id: str, df: pd.DataFrame) -> Path:
    """Write one scene's agent table to ``folder/agents/<scene_id>.parquet`` atomically (``AGENT_COLUMNS`` and
    the ``OPTIONAL_COLUMNS`` it holds; without any, the bytes of before they existed)."""
    path = Path(folder) / "agents" / f"{scene_id}.parquet"
    table = pa.Table.from_pandas(df[list(table_columns(df.columns))], preserve_index=False)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return path


def write_scenes_index(folder: str | Path, scenes: list[SceneMeta]) -> Path:
    """Finish a scene-log folder: write ``scenes.json`` (its presence marks the folder complete), then
    ``files.json`` listing every file of the folder (``drivebet.integrity.write_file_list``). Every
    recorder calls it last, inside the temporary folder it renames into place."""
    path = Path(folder) / "scenes.json"
    scenes = sorted(scenes, key=lambda s: s.scene_id)
    write_json(path, {"format": FORMAT, "version": VERSION, "scenes": [s.to_json() for s in scenes]})
    write_file_list(folder)
    return path


def read_scenes_index(folder: str | Path) -> list[SceneMeta]:
    """Read and validate ``scenes.json`` of a scene-log folder (its size, and its sha256 with ``DRIVEBET_VERIFY=1``,
    against ``files.json``: ``drivebet.integrity.checked_read``)."""
    folder = Path(folder)
    path = folder / "scenes.json"
    if not folder.is_dir():
        raise DataError(f"{folder}: scene-log folder not found")
    if not path.is_file():
        raise DataError(f"{path}: missing (not a scene-log folder, or its recording did not finish)")
    with checked_read(folder, ["scenes.json"]):
        return _read_scenes(path)


def manifest_scene_metas(scenes: list[dict[str, Any]]) -> list[SceneMeta | None]:
    """The ``SceneMeta`` of each entry of a samples manifest's ``scenes`` (``log_dir``, ``scene_id``), each
    log's ``scenes.json`` read once; None where the log folder or the scene is gone."""
    logs: dict[str, dict[str, SceneMeta]] = {}
    for log_dir in {str(sc["log_dir"]) for sc in scenes}:
        index = Path(log_dir) / "scenes.json"
        logs[log_dir] = {m.scene_id: m for m in read_scenes_index(log_dir)} if index.is_file() else {}
    return [logs[str(sc["log_dir"])].get(sc["scene_id"]) for sc in scenes]


def _read_scenes(path: Path) -> list[SceneMeta]:
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not valid JSON: {e}") from None
    if not isinstance(data, dict):
        raise DataError(f"{path}: top level is {type(data).__name__}, expected an object")
    if data.get("format") != FORMAT:
        raise DataError(f"{path}: field 'format' is {data.get('format')!r}, expected {FORMAT!r}")
    if not isinstance(data.get("scenes", []), list):
        raise DataError(f"{path}: field 'scenes' is {type(data['scenes']).__name__}, expected a list")
    scenes = []
    for i, s in enumerate(data.get("scenes", [])):
        try:
            meta = SceneMeta.from_json(s)
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise DataError(f"{path}: scenes[{i}] is malformed: {type(e).__name__}: {e}") from None
        _check_meta(meta, f"{path}: scenes[{i}] ({meta.scene_id})")
        scenes.append(meta)
    if not scenes:
        raise DataError(f"{path}: field 'scenes' is empty")
    return scenes


def _is_int(v: Any) -> bool:
    return isinstance(v, (int, np.integer)) and not isinstance(v, bool)


def _check_meta(meta: SceneMeta, where: str) -> None:
    """Types and values of one scene's metadata; DataError naming the field."""
    checks = [
        ("dt", isinstance(meta.dt, (int, float)) and not isinstance(meta.dt, bool) and np.isfinite(meta.dt)
         and meta.dt > 0, "a number > 0 (s)"),
        ("n_frames", _is_int(meta.n_frames) and meta.n_frames >= 1, "an integer >= 1"),
        ("ego_candidates", isinstance(meta.ego_candidates, list) and all(map(_is_int, meta.ego_candidates)),
         "a list of agent ids"),
        ("recorded_ego", _is_int(meta.recorded_ego), "an integer"),
        ("crash_frame", _is_int(meta.crash_frame), "an integer"),
        ("crashed", isinstance(meta.crashed, bool), "true or false"),
        ("road.lanes", len(meta.road.lanes) > 0, "a non-empty list of lanes"),
    ]
    for field_name, ok, expected in checks:
        if not ok:
            raise DataError(f"{where} field '{field_name}' must be {expected}")
    _check_perturbed(meta, where)
    for j, ln in enumerate(meta.road.lanes):
        c = ln.centerline
        if c.ndim != 2 or c.shape[0] < 2 or c.shape[1] != 2 or not np.isfinite(c).all():
            raise DataError(f"{where} field 'road.lanes[{j}].centerline' must be >= 2 finite (x, y) points, "
                            f"got shape {list(c.shape)}")
        if not (np.isfinite(ln.width) and ln.width > 0):
            raise DataError(f"{where} field 'road.lanes[{j}].width' is {ln.width}, must be > 0")


def _check_perturbed(meta: SceneMeta, where: str) -> None:
    """``perturbed``: agent id -> sorted, disjoint [first, last] frame intervals inside the scene."""
    if not isinstance(meta.perturbed, dict):
        raise DataError(f"{where} field 'perturbed' must be an object of agent id -> frame intervals, "
                        f"got {type(meta.perturbed).__name__}")
    for agent, intervals in meta.perturbed.items():
        name = f"perturbed[{json.dumps(str(agent))}]"
        if not _is_int(agent) or agent < 0:
            raise DataError(f"{where} field '{name}': key must be an agent id (an integer >= 0)")
        if not isinstance(intervals, list):
            raise DataError(f"{where} field '{name}' must be a list of [first, last] frame intervals")
        prev = -1
        for k, iv in enumerate(intervals):
            ok = (isinstance(iv, (list, tuple)) and len(iv) == 2 and all(map(_is_int, iv))
                  and prev < iv[0] <= iv[1] < meta.n_frames)
            if not ok:
                raise DataError(f"{where} field '{name}[{k}]' is {iv!r}: expected [first, last] frames with "
                                f"{prev + 1} <= first <= last < n_frames={meta.n_frames} (sorted, disjoint)")
            prev = iv[1]


def read_scene_agents(folder: str | Path, scene_id: str, n_frames: int | None = None) -> pd.DataFrame:
    """Read one scene's agent table, validating columns, dtypes and values (frames below ``n_frames``,
    the scene's frame count, when given).

    Raises DataError naming the file, the column and the first bad row, or the file when its size (with
    ``DRIVEBET_VERIFY=1`` its sha256) differs from ``files.json`` (``drivebet.integrity.checked_read``).
    """
    path = Path(folder) / "agents" / f"{scene_id}.parquet"
    if not path.is_file():
        raise DataError(f"{path}: missing agent table for scene {scene_id}")
    with checked_read(folder, [f"agents/{scene_id}.parquet"]):
        try:
            # one thread (the reader runs inside single-threaded builds and workers; Arrow's pool only adds CPU)
            df = pq.ParquetFile(path, memory_map=True).read(use_threads=False).to_pandas(use_threads=False)
        except (pa.ArrowException, OSError, ValueError) as e:
            raise DataError(f"{path}: unreadable Parquet (truncated or corrupt): {str(e).splitlines()[0]}") from None
        return validate_agents(df, str(path), n_frames)


def validate_agents(df: pd.DataFrame, where: str, n_frames: int | None = None) -> pd.DataFrame:
    """Check a scene-log agent table; raise DataError naming ``where``, column and first bad row.

    Every value must be finite and inside ``VALUE_RANGES``; integer columns integral; frames below
    ``n_frames`` when given. ``OPTIONAL_COLUMNS`` are checked where present (absent: their default)."""
    columns = table_columns(df.columns)
    for name, (dtype, unit) in columns.items():
        if name not in df.columns:
            raise DataError(f"{where}: missing column '{name}' ({unit})")
        col = df[name]
        if name == "scene_id":
            continue
        if pd.api.types.is_bool_dtype(col.dtype) or not pd.api.types.is_numeric_dtype(col.dtype):
            raise DataError(f"{where}: column '{name}' has dtype {col.dtype}, expected {dtype}")
        lo, hi = VALUE_RANGES[name]
        if name == "frame" and n_frames is not None:
            hi = n_frames - 1
        if _plainly_in_range(col, lo, hi, dtype.startswith("int")):
            continue
        vals = col.to_numpy(np.float64)
        problems = [(~np.isfinite(vals), "NaN or inf"), (~((vals >= lo) & (vals <= hi)), f"outside [{lo}, {hi}]")]
        if dtype.startswith("int"):
            problems.append((vals != np.round(vals), "not an integer"))
        for bad, problem in problems:
            if bad.any():
                row = int(np.flatnonzero(bad)[0])
                v = float(vals[row])
                shown = int(v) if dtype.startswith("int") and np.isfinite(v) and v == round(v) else v
                raise DataError(f"{where}: column '{name}' row {row} is {shown!r} ({unit}): {problem}")
    dup = np.zeros(0, bool) if _sorted_unique_keys(df) else df.duplicated(["frame", "agent_id"]).to_numpy()
    if dup.any():
        row = int(np.flatnonzero(dup)[0])
        raise DataError(f"{where}: row {row} repeats (frame, agent_id) = "
                        f"({df['frame'].iloc[row]}, {df['agent_id'].iloc[row]})")
    dtypes = df.dtypes
    cast = {k: v for k, (v, _) in columns.items() if k != "scene_id" and dtypes[k] != np.dtype(v)}
    return df.astype(cast) if cast else df.copy(deep=False)


def _plainly_in_range(col: pd.Series, lo: float, hi: float, integral: bool) -> bool:
    """True when a plain numpy integer or float column lies in [lo, hi] (so it is finite) and, for an
    integer column, holds integers: the cheap check that passes every sound column (min and max, no
    copies); False sends the column through the row-by-row checks that name the first bad row."""
    if not isinstance(col.dtype, np.dtype) or col.dtype.kind not in "iuf" or (integral and col.dtype.kind == "f"):
        return False
    vals = col.to_numpy()
    if not len(vals):
        return True
    as_py = float if col.dtype.kind == "f" else int    # exact comparisons with the bounds, whatever the width
    return as_py(vals.min()) >= lo and as_py(vals.max()) <= hi


def _sorted_unique_keys(df: pd.DataFrame) -> bool:
    """True when the rows' (frame, agent_id) keys strictly increase (so none repeats), as the recorders
    write them; frame and agent_id are checked integers in [0, 2**31)."""
    key = df["frame"].to_numpy(np.int64) * 2**31 + df["agent_id"].to_numpy(np.int64)
    return bool((key[1:] > key[:-1]).all())


def read_scene_log(folder: str | Path) -> tuple[list[SceneMeta], dict[str, pd.DataFrame]]:
    """Read a whole scene-log folder: (scene metas, {scene_id: agent table})."""
    scenes = read_scenes_index(folder)
    return scenes, {s.scene_id: read_scene_agents(folder, s.scene_id, s.n_frames) for s in scenes}
