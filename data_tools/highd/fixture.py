"""Write a drivebet scene as a highD recording, in highD's exact column layout and units.

highD cannot be downloaded here, so this is how the importer is tested end to end (scene ->
highD CSVs -> ``import-highd`` -> the same boxes), and a way to check the conventions on any
scene. The scene's road must be straight lanes along +x, laterally contiguous (the synthetic
scenes, highway-env's highway-v0 / highway-fast-v0, SUMO roads without curves or ramps) and
every track contiguous in frames.

Layout (image metres, y down): the upper carriageway's markings start at ``TOP``; the scene's
traffic becomes the *lower* carriageway (drivingDirection 2, towards +x), ``MEDIAN`` m below
it; with ``both_directions`` a copy rotated by 180 degrees about the point midway between the
carriageways becomes the *upper* one (drivingDirection 1, towards -x), its track ids offset by
``id_offset``. 10 Hz becomes 25 Hz by linear interpolation on exact time grids
(``data_tools.highd.convert.resample_plan``); box centres become upper-left corners. Values
are written with 3 decimals (highD prints 2; 3 keep the round trip far inside 1 cm).

The surrounding-vehicle columns follow the fixture's own definitions (the importer does not
read them): per lane, vehicles ordered by centre along the driving direction; ``preceding`` /
``following`` are the nearest centres ahead / behind, in a neighbouring lane the nearest one
whose box overlaps longitudinally is ``alongside`` instead; ``dhw`` is the bumper-to-bumper
gap to the preceding vehicle, ``thw = dhw / speed``, ``ttc = dhw / closing speed`` (0 when
none), as highD writes 0 for a missing vehicle.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from data_tools.highd.convert import OUT_HZ, lane_of_y, lerp, resample_plan
from data_tools.highd.format import (
    DIRECTION_LOWER,
    DIRECTION_UPPER,
    FIRST_FRAME,
    FRAME_RATE,
    NEIGHBOUR_COLUMNS,
    TRACKS_COLUMNS,
    TRACKS_META_COLUMNS,
    recording_paths,
)
from drivebet.errors import DataError
from drivebet.scenelog import AGENT_TYPES, SceneMeta

TOP = 8.0       # m, image y of the upper carriageway's top marking
MEDIAN = 3.0    # m between the carriageways
MARGIN = 5.0    # m of road before the first and after the last box


@dataclass
class HighDFixture:
    """Where a written fixture put the scene: the maps from scene world frame and agent ids to the
    importer's world frame (X = x_image, Y = -y_image) and highD track ids."""

    x0: float            # scene x at image x = 0
    y_lower: float       # image y of the lower copy = y_lower - scene y
    centre: tuple[float, float]  # image point the upper copy is rotated about
    id_offset: int       # upper copy's highD id = agent_id + 1 + id_offset
    upper_markings: np.ndarray
    lower_markings: np.ndarray
    paths: dict[str, Path]

    def track_id(self, direction: int, agent_id: np.ndarray) -> np.ndarray:
        """highD ids (from 1) of scene agents on carriageway ``direction``."""
        return np.asarray(agent_id, np.int64) + 1 + (self.id_offset if direction == DIRECTION_UPPER else 0)

    def image_centre(self, direction: int, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Scene world box centres -> image box centres of the copy on carriageway ``direction``."""
        xi, yi = np.asarray(x) - self.x0, self.y_lower - np.asarray(y)
        if direction == DIRECTION_UPPER:
            xi, yi = 2 * self.centre[0] - xi, 2 * self.centre[1] - yi
        return xi, yi

    def world(self, direction: int, x: np.ndarray, y: np.ndarray, yaw: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Scene world poses -> the poses the importer must produce (its world frame)."""
        xi, yi = self.image_centre(direction, x, y)
        turn = np.pi if direction == DIRECTION_UPPER else 0.0
        return xi, -yi, np.arctan2(np.sin(np.asarray(yaw) + turn), np.cos(np.asarray(yaw) + turn))


def _straight_markings(meta: SceneMeta) -> tuple[np.ndarray, float, float]:
    """(lane edge world y from the left edge down to the right edge, y of the left edge, road width)."""
    centre, half = [], []
    for ln in meta.road.lanes:
        c = np.asarray(ln.centerline, dtype=np.float64)
        if np.ptp(c[:, 1]) > 1e-6 or (np.diff(c[:, 0]) <= 0).any():
            raise DataError(f"scene {meta.scene_id}: lane {ln.lane_id} is not straight along +x; the highD fixture "
                            f"needs a straight road")
        centre.append(c[0, 1])
        half.append(0.5 * ln.width)
    order = np.argsort(centre)[::-1]
    centre, half = np.array(centre)[order], np.array(half)[order]
    if not np.allclose(centre[:-1] - half[:-1], centre[1:] + half[1:], atol=1e-6):
        raise DataError(f"scene {meta.scene_id}: lanes are not laterally contiguous; the highD fixture needs "
                        f"adjacent lanes")
    edges = np.concatenate([centre + half, [centre[-1] - half[-1]]])
    return edges, float(edges[0]), float(edges[0] - edges[-1])


def _resampled(agents: pd.DataFrame, scene_id: str) -> dict[str, np.ndarray]:
    """The scene's tracks at 25 Hz: agent_id, k (25 Hz frame from 0), x, y, vx, vy, length, width, truck."""
    df = agents.sort_values(["agent_id", "frame"], kind="stable")
    aid, frame = df["agent_id"].to_numpy(np.int64), df["frame"].to_numpy(np.int64)
    ids, first_row, counts = np.unique(aid, return_index=True, return_counts=True)
    gap = (aid[1:] == aid[:-1]) & (np.diff(frame) != 1)
    if gap.any():
        raise DataError(f"scene {scene_id}: agent {aid[1:][gap][0]} has a gap in its frames; highD tracks are "
                        f"contiguous")
    track, k, lo, hi, w = resample_plan(frame[first_row], counts, OUT_HZ, FRAME_RATE)
    out = {c: lerp(df[c].to_numpy(np.float64), lo, hi, w) for c in ("x", "y", "vx", "vy")}
    first = {c: df[c].to_numpy()[first_row][track] for c in ("length", "width", "agent_type")}
    return {"agent_id": ids[track], "k": k, **out, "length": first["length"], "width": first["width"],
            "truck": first["agent_type"] == AGENT_TYPES["truck"]}


def _lookup(keys: np.ndarray, query: np.ndarray, lo: np.ndarray, hi: np.ndarray, ahead: bool,
            skip: np.ndarray) -> np.ndarray:
    """Index into sorted ``keys`` of the nearest key above (``ahead``) or below ``query`` within [lo, hi),
    skipping ``skip`` (bool) more entries in that direction; -1 where there is none."""
    pos = np.searchsorted(keys, query, side="right") + skip if ahead else \
        np.searchsorted(keys, query, side="left") - 1 - skip
    inside = (pos >= 0) & (pos < len(keys))
    val = keys[np.clip(pos, 0, len(keys) - 1)]
    return np.where(inside & (val >= lo) & (val < hi), pos, -1)


def _overlaps(idx: np.ndarray, order: np.ndarray, s: np.ndarray, length: np.ndarray) -> np.ndarray:
    """Whether sorted entry ``idx`` (-1 = none) overlaps each row's box along the driving direction."""
    j = order[np.maximum(idx, 0)]
    return (idx >= 0) & (np.abs(s[j] - s) < 0.5 * (length[j] + length))


def _surroundings(frame: np.ndarray, lane: np.ndarray, left_step: np.ndarray, s: np.ndarray,
                  length: np.ndarray, tid: np.ndarray) -> dict[str, np.ndarray]:
    """The 8 surrounding ids (0 = none) and the preceding row index (-1) of every row (definitions:
    module docstring). ``s``: centre along the driving direction; ``left_step``: laneId step to the left."""
    span = 1e5
    group = frame * 1000 + lane
    key = group * span + s
    order = np.argsort(key, kind="stable")
    keys, ids = key[order], tid[order]
    out: dict[str, np.ndarray] = {}
    none = np.zeros(len(s), bool)
    for side, step in (("", 0), ("left", left_step), ("right", -left_step)):
        g = group + step
        lo, hi = g * span, (g + 1) * span
        q = g * span + s
        ahead, behind = _lookup(keys, q, lo, hi, True, none), _lookup(keys, q, lo, hi, False, none)
        if side == "":
            out["precedingId"] = np.where(ahead >= 0, ids[np.maximum(ahead, 0)], 0)
            out["followingId"] = np.where(behind >= 0, ids[np.maximum(behind, 0)], 0)
            out["preceding_row"] = np.where(ahead >= 0, order[np.maximum(ahead, 0)], -1)
            continue
        along_ahead = _overlaps(ahead, order, s, length)
        along_behind = _overlaps(behind, order, s, length) & ~along_ahead
        along = np.where(along_ahead, ahead, np.where(along_behind, behind, -1))
        ahead = _lookup(keys, q, lo, hi, True, along_ahead)
        behind = _lookup(keys, q, lo, hi, False, along_behind)
        for name, idx in (("Preceding", ahead), ("Alongside", along), ("Following", behind)):
            out[f"{side}{name}Id"] = np.where(idx >= 0, ids[np.maximum(idx, 0)], 0)
    return out


def write_highd_fixture(meta: SceneMeta, agents: pd.DataFrame, root: str | Path, recording: int = 1,
                        both_directions: bool = True, location_id: int = 0) -> HighDFixture:
    """Write scene (``meta``, ``agents``) as highD recording ``recording`` into folder ``root``.

    Returns where the scene went (``HighDFixture``); see the module docstring for the layout.
    """
    edges, y_left, road_w = _straight_markings(meta)
    tr = _resampled(agents, meta.scene_id)
    x0 = float(np.floor((tr["x"] - 0.5 * tr["length"]).min() - MARGIN))
    x_span = float(np.ceil((tr["x"] + 0.5 * tr["length"]).max() - x0 + MARGIN))
    y_lower = TOP + road_w + MEDIAN + y_left          # image y of scene y = y_lower - y
    lower_marks = y_lower - edges
    centre = (0.5 * x_span, TOP + road_w + 0.5 * MEDIAN)
    upper_marks = np.sort(2 * centre[1] - lower_marks)
    id_offset = int(agents["agent_id"].max()) + 1
    fx = HighDFixture(x0=x0, y_lower=y_lower, centre=centre, id_offset=id_offset if both_directions else 0,
                      upper_markings=upper_marks, lower_markings=lower_marks,
                      paths=recording_paths(root, recording))
    nu = len(upper_marks)
    parts = []
    for direction in (DIRECTION_UPPER, DIRECTION_LOWER) if both_directions else (DIRECTION_LOWER,):
        xi, yi = fx.image_centre(direction, tr["x"], tr["y"])
        sign = -1.0 if direction == DIRECTION_UPPER else 1.0
        marks, lane_ids = ((upper_marks, np.arange(2, nu + 1)) if direction == DIRECTION_UPPER
                           else (lower_marks, np.arange(nu + 2, nu + len(lower_marks) + 1)))
        parts.append({"frame": tr["k"] + FIRST_FRAME, "id": fx.track_id(direction, tr["agent_id"]),
                      "x": xi - 0.5 * tr["length"], "y": yi - 0.5 * tr["width"], "width": tr["length"],
                      "height": tr["width"], "xVelocity": sign * tr["vx"] + 0.0, "yVelocity": -sign * tr["vy"] + 0.0,
                      "laneId": lane_of_y(marks, lane_ids, yi), "s": sign * xi + (x_span if sign < 0 else 0.0),
                      "direction": np.full(len(xi), direction), "truck": tr["truck"]})
    rows = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    _write_files(fx, rows, x_span, recording, location_id)
    return fx


def _write_files(fx: HighDFixture, r: dict[str, np.ndarray], x_span: float, recording: int,
                 location_id: int) -> None:
    """Write the recording's three CSV files from the per-row columns ``r`` of every track."""
    r, tracks, has = _tracks_table(r, x_span)
    meta = _tracks_meta_table(r, tracks, has)
    ids, counts = np.unique(r["id"], return_counts=True)
    frame, dt = r["frame"], 1.0 / FRAME_RATE
    trucks = int((meta["class"] == "Truck").sum())
    recording_meta = pd.DataFrame([{
        "id": recording, "frameRate": FRAME_RATE, "locationId": location_id, "speedLimit": -1.0,
        "month": "01.2026", "weekDay": "Mon", "startTime": "12:00", "duration": float(frame.max()) * dt,
        "totalDrivenDistance": float(meta["traveledDistance"].sum()), "totalDrivenTime": float(counts.sum() * dt),
        "numVehicles": len(ids), "numCars": len(ids) - trucks, "numTrucks": trucks,
        "upperLaneMarkings": ";".join(f"{v:.3f}" for v in fx.upper_markings),
        "lowerLaneMarkings": ";".join(f"{v:.3f}" for v in fx.lower_markings)}])
    Path(fx.paths["tracks"]).parent.mkdir(parents=True, exist_ok=True)
    recording_meta.to_csv(fx.paths["recording_meta"], index=False, float_format="%.3f")
    meta.to_csv(fx.paths["tracks_meta"], index=False, float_format="%.3f")
    tracks.to_csv(fx.paths["tracks"], index=False, float_format="%.3f")


def _tracks_table(r: dict[str, np.ndarray], x_span: float
                  ) -> tuple[dict[str, np.ndarray], pd.DataFrame, np.ndarray]:
    """The columns ``r`` sorted by track, then frame, ``NN_tracks.csv``'s table of them (accelerations by
    central differences, the preceding vehicle's gaps, the neighbours' ids) and per row whether a vehicle
    precedes."""
    order = np.lexsort((r["frame"], r["id"]))
    r = {k: v[order] for k, v in r.items()}
    tid, frame, upper = r["id"], r["frame"], r["direction"] == DIRECTION_UPPER
    same = np.concatenate([[False], tid[1:] == tid[:-1]])
    nxt = np.concatenate([tid[1:] == tid[:-1], [False]])
    dt = 1.0 / FRAME_RATE
    acc = {}
    for c in ("xVelocity", "yVelocity"):
        v = r[c]
        back = np.where(same, np.roll(v, 1), v)
        fwd = np.where(nxt, np.roll(v, -1), v)
        span = (same.astype(int) + nxt.astype(int)) * dt
        acc[c] = np.where(span > 0, (fwd - back) / np.where(span > 0, span, 1.0), 0.0)
    length, s = r["width"], r["s"]
    sur = _surroundings(frame, r["laneId"], np.where(upper, 1, -1), s, length, tid)
    pre = sur.pop("preceding_row")
    has = pre >= 0
    p = np.maximum(pre, 0)
    speed = np.abs(r["xVelocity"])
    dhw = np.where(has, (s[p] - 0.5 * length[p]) - (s + 0.5 * length), 0.0)
    closing = speed - speed[p]
    tracks = pd.DataFrame({
        "frame": frame, "id": tid, "x": r["x"], "y": r["y"], "width": r["width"], "height": r["height"],
        "xVelocity": r["xVelocity"], "yVelocity": r["yVelocity"], "xAcceleration": acc["xVelocity"],
        "yAcceleration": acc["yVelocity"], "frontSightDistance": x_span - (s + 0.5 * length),
        "backSightDistance": s - 0.5 * length, "dhw": dhw,
        "thw": np.where(has & (speed > 0), dhw / np.maximum(speed, 1e-9), 0.0),
        "ttc": np.where(has & (closing > 0), dhw / np.maximum(closing, 1e-9), 0.0),
        "precedingXVelocity": np.where(has, r["xVelocity"][p], 0.0),
        **{c: sur[c] for c in NEIGHBOUR_COLUMNS}, "laneId": r["laneId"]})[TRACKS_COLUMNS]

    return r, tracks, has


def _tracks_meta_table(r: dict[str, np.ndarray], tracks: pd.DataFrame, has: np.ndarray) -> pd.DataFrame:
    """``NN_tracksMeta.csv``'s table of the tracks in ``r`` (sorted by track, then frame), their ``tracks`` rows
    and per row whether a vehicle precedes (``has``)."""
    tid, frame, s = r["id"], r["frame"], r["s"]
    same = np.concatenate([[False], tid[1:] == tid[:-1]])
    dhw = tracks["dhw"].to_numpy()
    ids, first, counts = np.unique(tid, return_index=True, return_counts=True)
    last = first + counts - 1
    grp = np.repeat(np.arange(len(ids)), counts)
    absv = np.abs(r["xVelocity"])

    def per_track_min(v: np.ndarray, valid: np.ndarray) -> np.ndarray:
        out = np.full(len(ids), np.inf)
        np.minimum.at(out, grp[valid], v[valid])
        return np.where(np.isfinite(out), out, -1.0)

    return pd.DataFrame({
        "id": ids, "width": r["width"][first], "height": r["height"][first], "initialFrame": frame[first],
        "finalFrame": frame[last], "numFrames": counts,
        "class": np.where(r["truck"][first], "Truck", "Car"), "drivingDirection": r["direction"][first],
        "traveledDistance": np.abs(s[last] - s[first]),
        "minXVelocity": per_track_min(absv, np.ones(len(absv), bool)),
        "maxXVelocity": -per_track_min(-absv, np.ones(len(absv), bool)),
        "meanXVelocity": np.bincount(grp, weights=absv) / counts,
        "minDHW": per_track_min(dhw, has & (dhw > 0)), "minTHW": per_track_min(tracks["thw"].to_numpy(), has),
        "minTTC": per_track_min(tracks["ttc"].to_numpy(), tracks["ttc"].to_numpy() > 0),
        "numLaneChanges": np.bincount(grp, weights=same & (np.diff(r["laneId"], prepend=0) != 0)).astype(int),
    })[TRACKS_META_COLUMNS]
