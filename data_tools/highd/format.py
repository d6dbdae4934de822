"""highD's published file layout and conventions, and a validating reader.

A recording ``NN`` (01 .. 60 in highD) is three CSV files in one folder:

- ``NN_recordingMeta.csv``, one row: ``id, frameRate`` (25), ``locationId, speedLimit`` (m/s,
  -1 = none), ``month, weekDay, startTime, duration`` (s), ``totalDrivenDistance`` (m),
  ``totalDrivenTime`` (s), ``numVehicles, numCars, numTrucks``, and ``upperLaneMarkings`` /
  ``lowerLaneMarkings``: the image y (m) of each lane marking of a carriageway, top to bottom,
  ``;``-separated.
- ``NN_tracksMeta.csv``, one row per track: ``id``, ``width`` (box extent along x = the
  vehicle's length, m), ``height`` (along y = its width, m), ``initialFrame, finalFrame,
  numFrames``, ``class`` (``Car`` | ``Truck``), ``drivingDirection`` (1 = upper carriageway,
  driving towards -x; 2 = lower carriageway, towards +x), ``traveledDistance`` (m),
  ``minXVelocity, maxXVelocity, meanXVelocity`` (m/s), ``minDHW`` (m), ``minTHW, minTTC`` (s,
  -1 = none), ``numLaneChanges``.
- ``NN_tracks.csv``, one row per (track, frame): ``frame`` (25 Hz, the first frame of a
  recording is 1), ``id``, ``x, y`` (the *upper-left corner* of the bounding box in image
  coordinates, metres: x right, y down), ``width, height`` (as in the tracks meta),
  ``xVelocity, yVelocity, xAcceleration, yAcceleration`` (m/s, m/s^2 along the image axes, so
  signed by the driving direction: xVelocity < 0 on the upper carriageway), ``frontSightDistance,
  backSightDistance`` (m to the ends of the recorded section), ``dhw`` (m), ``thw, ttc`` (s; 0 =
  no preceding vehicle), ``precedingXVelocity``, the ids of the 8 surrounding vehicles
  (``precedingId ... rightFollowingId``, 0 = none) and ``laneId``.

``laneId`` counts lane markings from the top of the image: with U upper and L lower markings,
the upper carriageway's lanes are 2 .. U (lane j between upper markings j-2 and j-1, 0-based)
and the lower carriageway's U+2 .. U+L (lane j between lower markings j-U-2 and j-U-1); ids 1
(above the road) and U+1 (the median) hold no lane.

``read_recording`` checks every column the importer needs and the consistency of the three
files; a problem raises DataError naming the file, the line (1 = the header) and the column.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from drivebet.errors import DataError

FRAME_RATE = 25
FIRST_FRAME = 1
CLASSES = ("Car", "Truck")
DIRECTION_UPPER, DIRECTION_LOWER = 1, 2

RECORDING_META_COLUMNS = ["id", "frameRate", "locationId", "speedLimit", "month", "weekDay", "startTime",
                          "duration", "totalDrivenDistance", "totalDrivenTime", "numVehicles", "numCars",
                          "numTrucks", "upperLaneMarkings", "lowerLaneMarkings"]
TRACKS_META_COLUMNS = ["id", "width", "height", "initialFrame", "finalFrame", "numFrames", "class",
                       "drivingDirection", "traveledDistance", "minXVelocity", "maxXVelocity", "meanXVelocity",
                       "minDHW", "minTHW", "minTTC", "numLaneChanges"]
NEIGHBOUR_COLUMNS = ["precedingId", "followingId", "leftPrecedingId", "leftAlongsideId", "leftFollowingId",
                     "rightPrecedingId", "rightAlongsideId", "rightFollowingId"]
TRACKS_COLUMNS = ["frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity", "xAcceleration",
                  "yAcceleration", "frontSightDistance", "backSightDistance", "dhw", "thw", "ttc",
                  "precedingXVelocity", *NEIGHBOUR_COLUMNS, "laneId"]

# what the importer reads: column -> integer-valued
_RECORDING_NEEDS = {"id": True, "frameRate": True}
_TRACKS_META_NEEDS = {"id": True, "width": False, "height": False, "initialFrame": True, "finalFrame": True,
                      "numFrames": True, "drivingDirection": True}
_TRACKS_NEEDS = {"frame": True, "id": True, "x": False, "y": False, "width": False, "height": False,
                 "xVelocity": False, "yVelocity": False, "laneId": True}
SIZE_TOLERANCE = 0.01  # m: a row's box size may differ this much from its track's meta


def recording_paths(root: str | Path, recording: int) -> dict[str, Path]:
    """The three files of recording ``recording`` in folder ``root``: keys recording_meta, tracks_meta, tracks."""
    root = Path(root)
    return {"recording_meta": root / f"{recording:02d}_recordingMeta.csv",
            "tracks_meta": root / f"{recording:02d}_tracksMeta.csv",
            "tracks": root / f"{recording:02d}_tracks.csv"}


def find_recordings(root: str | Path) -> list[int]:
    """Recording numbers with an ``NN_recordingMeta.csv`` in ``root``, ascending."""
    found = []
    for p in Path(root).glob("*_recordingMeta.csv"):
        head = p.name.split("_", 1)[0]
        if head.isdigit():
            found.append(int(head))
    return sorted(found)


@dataclass
class Recording:
    """One validated recording.

    ``tracks`` holds the needed tracks.csv columns sorted by (id, frame) with ``laneId`` and the
    numeric columns as numpy dtypes; ``tracks_meta`` one row per track, sorted by id, with
    ``class`` normalised to ``Car`` / ``Truck``. Markings are image y in metres, top to bottom.
    """

    number: int
    frame_rate: int
    upper_markings: np.ndarray
    lower_markings: np.ndarray
    tracks_meta: pd.DataFrame
    tracks: pd.DataFrame
    location_id: int = -1
    speed_limit: float = -1.0

    def lane_ids(self, direction: int) -> np.ndarray:
        """The highD laneIds of one carriageway, top to bottom of the image."""
        nu, nl = len(self.upper_markings), len(self.lower_markings)
        return np.arange(2, nu + 1) if direction == DIRECTION_UPPER else np.arange(nu + 2, nu + nl + 1)


def _where(path: Path, row: int, column: str) -> str:
    return f"{path}: line {row + 2}, column '{column}'"


def _read_csv(path: Path) -> pd.DataFrame:
    if not path.is_file():
        raise DataError(f"{path}: missing (a highD recording needs NN_recordingMeta.csv, NN_tracksMeta.csv, "
                        f"NN_tracks.csv)")
    try:
        df = pd.read_csv(path, skipinitialspace=True, low_memory=False)
    except pd.errors.EmptyDataError:
        raise DataError(f"{path}: empty file (expected a header line and rows)") from None
    except (pd.errors.ParserError, UnicodeDecodeError, OSError) as e:
        raise DataError(f"{path}: not a readable CSV file: {str(e).splitlines()[0]}") from None
    df.columns = [str(c).strip() for c in df.columns]
    if len(df) == 0:
        raise DataError(f"{path}: has a header but no rows")
    return df


def _numeric(df: pd.DataFrame, path: Path, needs: dict[str, bool]) -> dict[str, np.ndarray]:
    """The needed columns as float64 / int64 arrays; DataError at the first missing, non-numeric,
    non-finite or non-integer value."""
    out = {}
    for col, integer in needs.items():
        if col not in df.columns:
            raise DataError(f"{path}: missing column '{col}' (have {', '.join(map(str, df.columns[:8]))}, ...)")
        values = pd.to_numeric(df[col], errors="coerce").to_numpy(np.float64)
        bad = ~np.isfinite(values)
        if integer:
            bad |= np.isfinite(values) & (values != np.round(values))
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            kind = "an integer" if integer else "a finite number"
            value = df[col].iloc[row]
            value = value.item() if isinstance(value, np.generic) else value
            raise DataError(f"{_where(path, row, col)}: {value!r} is not {kind}")
        out[col] = values.astype(np.int64) if integer else values
    return out


def _markings(meta: pd.DataFrame, path: Path, column: str) -> np.ndarray:
    if column not in meta.columns:
        raise DataError(f"{path}: missing column '{column}'")
    text = str(meta[column].iloc[0])
    try:
        values = np.array([float(v) for v in text.split(";") if v.strip()], dtype=np.float64)
    except ValueError:
        raise DataError(f"{_where(path, 0, column)}: {text!r} is not a ';'-separated list of numbers") from None
    if len(values) < 2 or not np.isfinite(values).all() or (np.diff(values) <= 0).any():
        raise DataError(f"{_where(path, 0, column)}: {text!r} must hold at least 2 finite, strictly "
                        f"increasing image y values (top to bottom)")
    return values


def _first_bad(path: Path, bad: np.ndarray, column: str, values: np.ndarray, problem: str,
               rows: np.ndarray | None = None) -> None:
    """Raise DataError at the first True of ``bad`` (its original row from ``rows`` when reordered)."""
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        row = int(rows[i]) if rows is not None else i
        value = values[i].item() if isinstance(values[i], np.generic) else values[i]
        raise DataError(f"{_where(path, row, column)}: {value!r} {problem}")


def read_recording(root: str | Path, recording: int) -> Recording:
    """Read and validate recording ``recording`` from folder ``root`` (see the module docstring)."""
    paths = recording_paths(root, recording)
    rpath, mpath, tpath = paths["recording_meta"], paths["tracks_meta"], paths["tracks"]
    rate, upper, lower, extra = _read_recording_meta(rpath, recording)
    tmeta = _read_tracks_meta(mpath)
    tracks, track_meta = _read_tracks(tpath, mpath, tmeta)
    _check_against_tracks(tracks, tmeta, track_meta, tpath, mpath, len(upper), len(lower))
    return Recording(number=recording, frame_rate=rate, upper_markings=upper, lower_markings=lower,
                     tracks_meta=tmeta.drop(columns="row"), tracks=tracks.drop(columns="row"),
                     location_id=int(extra["locationId"][0]) if "locationId" in extra else -1,
                     speed_limit=float(extra["speedLimit"][0]) if "speedLimit" in extra else -1.0)


def _read_recording_meta(rpath: Path, recording: int) -> tuple[int, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """``NN_recordingMeta.csv``: (frame rate, upper and lower lane markings y (m), the optional locationId /
    speedLimit columns)."""
    rmeta = _read_csv(rpath)
    r = _numeric(rmeta, rpath, _RECORDING_NEEDS)
    if int(r["id"][0]) != recording:
        raise DataError(f"{_where(rpath, 0, 'id')}: is {int(r['id'][0])}, but the file name says {recording}")
    rate = int(r["frameRate"][0])
    if rate < 1:
        raise DataError(f"{_where(rpath, 0, 'frameRate')}: {rate} must be a positive integer (frames/s)")
    upper, lower = _markings(rmeta, rpath, "upperLaneMarkings"), _markings(rmeta, rpath, "lowerLaneMarkings")
    if upper[-1] >= lower[0]:
        raise DataError(f"{_where(rpath, 0, 'lowerLaneMarkings')}: starts at y = {lower[0]}, above the last upper "
                        f"marking (y = {upper[-1]}); the upper carriageway must lie above the lower")
    extra = _numeric(rmeta, rpath, {c: False for c in ("locationId", "speedLimit") if c in rmeta.columns})
    return rate, upper, lower, extra


def _read_tracks_meta(mpath: Path) -> pd.DataFrame:
    """``NN_tracksMeta.csv`` validated, by ascending id, with each track's ``row`` in the file."""
    tmeta_raw = _read_csv(mpath)
    m = _numeric(tmeta_raw, mpath, _TRACKS_META_NEEDS)
    if "class" not in tmeta_raw.columns:
        raise DataError(f"{mpath}: missing column 'class' (Car or Truck)")
    cls = tmeta_raw["class"].astype(str).str.strip().str.capitalize().to_numpy()
    _first_bad(mpath, ~np.isin(cls, CLASSES), "class", tmeta_raw["class"].to_numpy(), f"is not one of {CLASSES}")
    _first_bad(mpath, ~np.isin(m["drivingDirection"], (1, 2)), "drivingDirection", m["drivingDirection"],
               "is not 1 (upper, towards -x) or 2 (lower, towards +x)")
    for col in ("width", "height", "numFrames"):
        _first_bad(mpath, m[col] <= 0, col, m[col], "must be > 0")
    _first_bad(mpath, pd.Series(m["id"]).duplicated().to_numpy(), "id", m["id"], "appears twice")
    tmeta = pd.DataFrame({**m, "class": cls, "row": np.arange(len(cls))}).sort_values("id", kind="stable")
    return tmeta.reset_index(drop=True)


def _read_tracks(tpath: Path, mpath: Path, tmeta: pd.DataFrame) -> tuple[pd.DataFrame, pd.DataFrame]:
    """``NN_tracks.csv`` validated (known ids, contiguous frames, sizes as in the tracks meta), by id then frame,
    with each row's ``row`` in the file; and the tracks-meta row of each of its rows."""
    tracks_raw = _read_csv(tpath)
    t = _numeric(tracks_raw, tpath, _TRACKS_NEEDS)
    _first_bad(tpath, t["frame"] < FIRST_FRAME, "frame", t["frame"], f"is below {FIRST_FRAME} (highD's first frame)")
    for col in ("width", "height"):
        _first_bad(tpath, t[col] <= 0, col, t[col], "must be > 0")
    tracks = pd.DataFrame({**t, "row": np.arange(len(t["id"]))}).sort_values(["id", "frame"], kind="stable")
    tracks = tracks.reset_index(drop=True)
    rows = tracks["row"].to_numpy()
    tid, frame = tracks["id"].to_numpy(), tracks["frame"].to_numpy()
    pos = np.searchsorted(tmeta["id"].to_numpy(), tid)
    known = (pos < len(tmeta)) & (tmeta["id"].to_numpy()[np.minimum(pos, len(tmeta) - 1)] == tid)
    _first_bad(tpath, ~known, "id", tid, f"is not listed in {mpath.name}", rows)
    same = np.concatenate([[False], tid[1:] == tid[:-1]])
    _first_bad(tpath, same & (np.diff(frame, prepend=0) == 0), "frame", frame, "repeats for this id", rows)
    _first_bad(tpath, same & (np.diff(frame, prepend=0) != 1), "frame", frame,
               "leaves a gap after the track's previous frame (tracks must be contiguous)", rows)
    track_meta = tmeta.iloc[pos]
    for col in ("width", "height"):
        _first_bad(tpath, np.abs(tracks[col].to_numpy() - track_meta[col].to_numpy()) > SIZE_TOLERANCE, col,
                   tracks[col].to_numpy(), f"differs from the track's {col} in {mpath.name}", rows)
    return tracks, track_meta


def _check_against_tracks(tracks: pd.DataFrame, tmeta: pd.DataFrame, track_meta: pd.DataFrame, tpath: Path,
                          mpath: Path, nu: int, nl: int) -> None:
    """DataError unless the tracks meta agrees with the tracks (rows, first / last frame and count, driving
    direction against the mean xVelocity) and every lane id lies on the track's carriageway (``nu`` upper and
    ``nl`` lower lane markings)."""
    tid, frame = tracks["id"].to_numpy(), tracks["frame"].to_numpy()
    rows = tracks["row"].to_numpy()
    first, counts = np.unique(tid, return_index=True, return_counts=True)[1:]
    have = np.isin(tmeta["id"].to_numpy(), tid)
    _first_bad(mpath, ~have, "id", tmeta["id"].to_numpy(), f"has no rows in {tpath.name}", tmeta["row"].to_numpy())
    checks = {"initialFrame": frame[first], "finalFrame": frame[first + counts - 1], "numFrames": counts}
    for col, actual in checks.items():
        meta_val = tmeta[col].to_numpy()
        wrong = np.flatnonzero(meta_val != actual)
        if len(wrong):
            i = int(wrong[0])
            raise DataError(f"{_where(mpath, int(tmeta['row'].iloc[i]), col)}: {meta_val[i]} disagrees with "
                            f"{tpath.name}, where track {tmeta['id'].iloc[i]} has {col} = {actual[i]}")
    sign = np.where(tmeta["drivingDirection"].to_numpy() == DIRECTION_UPPER, -1.0, 1.0)
    mean_vx = np.bincount(np.repeat(np.arange(len(first)), counts), weights=tracks["xVelocity"].to_numpy()) / counts
    _first_bad(mpath, sign * mean_vx < 0, "drivingDirection", tmeta["drivingDirection"].to_numpy(),
               f"contradicts the sign of the track's mean xVelocity in {tpath.name} (1 drives towards -x, 2 "
               f"towards +x)", tmeta["row"].to_numpy())
    direction = track_meta["drivingDirection"].to_numpy()
    lane = tracks["laneId"].to_numpy()
    lane_ok = np.where(direction == DIRECTION_UPPER, (lane >= 2) & (lane <= nu), (lane >= nu + 2) & (lane <= nu + nl))
    _first_bad(tpath, ~lane_ok, "laneId", lane, f"is no lane of the track's carriageway (upper: 2..{nu}, lower: "
               f"{nu + 2}..{nu + nl})", rows)
