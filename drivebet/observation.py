"""The observation builder: a world snapshot -> ego-frame planner inputs.

ONE function, ``build_observation``, serves the sample builder (offline, from scene logs),
the open-loop evaluator (which reads what it wrote) and the closed-loop harness (online,
from the live highway-env road), so training and driving see identical features.

Frames: the world frame is x east, y north, yaw CCW from +x. The ego frame at the anchor
has x forward, y left and its origin at the ego box centre.

Partial observation: only other agents whose centre lies within ``perception_range`` of
the ego centre are perceived; the ``max_objects`` nearest of them fill the object slots,
nearest first. With ``occlusion`` on, an object is hidden when the straight line from the
ego centre to the object's centre passes through the box of a nearer perceived vehicle
(a single centre ray: a car half hidden behind another stays visible). A vehicle whose
box holds the ego centre (a collision) does not hide anything.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivebet.config import require
from drivebet.ego_frame import (
    EgoFrame,
    per_sample,
    rotate_to_ego,
    scaled_range,
    to_ego_frame,
    to_world_frame,
    wrap_one,
)
from drivebet.errors import DataError
from drivebet.lane_ends import LANE_END_FEATURES, lane_ends
from drivebet.lane_features import LANE_ROWS, NEIGHBOUR_SLOTS, ego_lane_chain, lanes_ahead, neighbours
from drivebet.perception import perceived_objects
from drivebet.road import RoadGeometry, wrap_angle
from drivebet.scenelog import Road

__all__ = ["EGO_HISTORY_FEATURES", "EGO_STATE_FEATURES", "LANE_END_FEATURES", "LANE_ROWS", "NEIGHBOUR_SLOTS", "OBJECT_FEATURES",
           "ObservationConfig", "WorldSnapshot", "build_observation", "ego_state_features", "neighbour_features", "observation_features",
           "rotate_to_ego", "to_ego_frame", "to_world_frame"]


def _is_multiple(a: float, b: float) -> bool:
    r = a / b
    return abs(r - round(r)) < 1e-6 and round(r) >= 1


@dataclass
class ObservationConfig:
    """Observation settings (the ``observation:`` section of configs/samples.yaml)."""

    dt: float = 0.1                  # scene-log step, s
    history_s: float = 2.0           # ego history length, s
    history_hz: float = 2.0          # ego history sampling -> H = history_s * history_hz past poses
    future_s: float = 6.0            # target horizon, s
    future_hz: float = 2.0           # -> T = future_s * future_hz waypoints
    max_objects: int = 16            # K object slots
    perception_range: float = 100.0  # m, centre distance beyond which objects are not perceived
    occlusion: bool = False          # hide objects behind nearer vehicles (centre ray, see module doc)
    occlusion_candidates: int = 32   # nearest perceived objects tested for occlusion; farther ones are dropped
    kinematics_window_s: float = 0.5 # backward finite-difference span for acceleration and yaw rate, s
    # lane geometry ahead (lanes_ahead / lanes_ahead_mask) and the nearest observed vehicle ahead and
    # behind in the ego / left / right lane (neighbours / neighbours_mask). A stored config that lacks a
    # key was written before it existed: drivebet.samples.stored_observation gives it the value of then.
    lanes_ahead: bool = True
    lanes_ahead_step: float = 10.0   # m of arc length between lane points
    lanes_ahead_points: int = 20     # P points at step, 2 step, ..., P step ahead (200 m: 6 s at 33 m/s)
    neighbours: bool = True
    # two more neighbour features: each slot's vehicle's offset from the ego lane's centre and its speed across
    # the lane (a car cutting in shows as a side-lane car >= 1 m towards the ego lane, moving in)
    neighbour_lateral: bool = False
    # s: a vehicle also takes an ego-lane slot when its offset from the ego lane's centre, moved on at its speed
    # across the lane for this long, lies in the ego lane (a car cutting in fills the slot of the car ahead before
    # it crosses, as a follower that anticipates lane changes sees it); 0: by its offset now
    neighbour_lookahead_s: float = 1.5
    # three more ego_state columns (LANE_END_FEATURES, drivebet.lane_ends): m along the road to where the ego's lane
    # and the lanes beside it end (an acceleration lane, a lane drop), lane_ends_range where none ends that near, 0
    # where no lane lies beside. Off by default, the value of every config stored before the key existed (so it
    # needs no LEGACY_OBSERVATION entry while the default stays off)
    lane_ends: bool = False
    lane_ends_range: float = 200.0   # m: as far as lanes_ahead looks (a 6 s plan at 33 m/s)

    def __post_init__(self) -> None:
        require(self.dt > 0, "dt", "must be > 0")
        require(self.history_s > 0 and self.history_hz > 0, "history_s", "history_s and history_hz must be > 0")
        require(_is_multiple(self.history_s, self.dt), "history_s", f"must be a multiple of dt={self.dt}")
        require(_is_multiple(1.0 / self.history_hz, self.dt), "history_hz", "1/history_hz must be a multiple of dt")
        require(_is_multiple(self.history_s, 1.0 / self.history_hz), "history_hz",
                "history_s must be a multiple of 1/history_hz")
        require(self.future_s > 0 and self.future_hz > 0, "future_s", "future_s and future_hz must be > 0")
        require(_is_multiple(1.0 / self.future_hz, self.dt), "future_hz", "1/future_hz must be a multiple of dt")
        require(_is_multiple(self.future_s, 1.0 / self.future_hz), "future_hz",
                "future_s must be a multiple of 1/future_hz")
        require(self.max_objects >= 1, "max_objects", "must be >= 1")
        require(self.perception_range > 0, "perception_range", "must be > 0")
        require(self.occlusion_candidates >= self.max_objects, "occlusion_candidates", "must be >= max_objects")
        require(_is_multiple(self.kinematics_window_s, self.dt), "kinematics_window_s", "must be a multiple of dt")
        require(self.kinematics_window_s <= self.history_s, "kinematics_window_s", "must be <= history_s")
        require(self.neighbours or not self.neighbour_lateral, "neighbour_lateral", "needs neighbours: true")
        require(self.neighbour_lookahead_s >= 0, "neighbour_lookahead_s", "must be >= 0 s")
        require(self.neighbours or not self.neighbour_lookahead_s, "neighbour_lookahead_s", "needs neighbours: true")
        require(self.lanes_ahead_step > 0, "lanes_ahead_step", "must be > 0")
        require(self.lanes_ahead_points >= 1, "lanes_ahead_points", "must be >= 1")
        require(self.lane_ends_range > 0, "lane_ends_range", "must be > 0 m")

    @property
    def track_len(self) -> int:
        """Th: poses in ``WorldSnapshot.ego_track`` (t = -history_s .. 0 every dt)."""
        return round(self.history_s / self.dt) + 1

    @property
    def history_stride(self) -> int:
        """Scene-log frames between ego history poses."""
        return round(1.0 / (self.history_hz * self.dt))

    @property
    def history_steps(self) -> int:
        """H: past poses in ``ego_history`` (t = -history_s .. -1/history_hz)."""
        return round(self.history_s * self.history_hz)

    @property
    def future_stride(self) -> int:
        """Scene-log frames between target waypoints."""
        return round(1.0 / (self.future_hz * self.dt))

    @property
    def future_steps(self) -> int:
        """T: target waypoints (t = 1/future_hz .. future_s)."""
        return round(self.future_s * self.future_hz)


@dataclass
class WorldSnapshot:
    """B anchors, all on ONE road; world frame (x east, y north, yaw CCW).

    ego_track (B, Th, 4) float64 x, y, yaw, speed at t = -history_s .. 0 every dt (last = now);
    ego_track_mask (B, Th) bool; ego_size (B, 2) length, width; agents (B, N, 7) float64
    x, y, yaw, vx, vy, length, width of the OTHER agents at the anchor; agents_type (B, N)
    int8 (0 car, 1 truck); agents_mask (B, N) bool.
    """

    ego_track: np.ndarray
    ego_track_mask: np.ndarray
    ego_size: np.ndarray
    agents: np.ndarray
    agents_type: np.ndarray
    agents_mask: np.ndarray


EGO_HISTORY_FEATURES = [("x", "m, ego frame"), ("y", "m, ego frame"), ("yaw", "rad, ego frame"), ("speed", "m/s")]
EGO_STATE_FEATURES = [
    ("speed", "m/s"),
    ("accel", "m/s^2, longitudinal (d speed / dt over kinematics_window_s)"),
    ("yaw_rate", "rad/s, CCW positive"),
    ("lane_lateral", "m, offset from the lane centre, left positive"),
    ("lane_yaw", "rad, ego yaw minus lane direction"),
    ("lane_index", "0 = rightmost lane of the carriageway"),
    ("n_lanes", "lanes of the carriageway at the ego"),
    ("dist_left_edge", "m, to the carriageway's left edge"),
    ("dist_right_edge", "m, to the carriageway's right edge"),
    ("length", "m"),
    ("width", "m"),
]
OBJECT_FEATURES = [
    ("x", "m, ego frame"),
    ("y", "m, ego frame"),
    ("vx", "m/s, velocity relative to the ego, ego frame"),
    ("vy", "m/s, velocity relative to the ego, ego frame"),
    ("cos_yaw", "cos of yaw relative to the ego"),
    ("sin_yaw", "sin of yaw relative to the ego"),
    ("length", "m"),
    ("width", "m"),
    ("is_truck", "1 truck, 0 car"),
    ("distance", "m, centre to centre"),
]


LANE_POINT_FEATURES = [("x", "m, ego frame"), ("y", "m, ego frame")]
NEIGHBOUR_FEATURES = [
    ("gap", "m, bumper to bumper along the ego lane (negative: the boxes overlap alongside)"),
    ("closing", "m/s, rate at which the gap shrinks (positive = closing)"),
]
NEIGHBOUR_LATERAL_FEATURES = [   # with neighbour_lateral
    ("lateral", "m, the vehicle's centre from the ego lane's centre, left positive"),
    ("lateral_speed", "m/s, its speed across the lane, left positive"),
]


def ego_state_features(cfg: ObservationConfig) -> list[tuple[str, str]]:
    """The ego_state columns (name, unit) of ``cfg``: ``EGO_STATE_FEATURES``, with ``lane_ends`` the three more."""
    return EGO_STATE_FEATURES + (LANE_END_FEATURES if cfg.lane_ends else [])


def neighbour_features(cfg: ObservationConfig) -> list[tuple[str, str]]:
    """The neighbour features (name, unit) of ``cfg``: gap and closing, with ``neighbour_lateral`` the two more."""
    return NEIGHBOUR_FEATURES + (NEIGHBOUR_LATERAL_FEATURES if cfg.neighbour_lateral else [])


def _named(features: list[tuple[str, str]]) -> list[dict[str, str]]:
    return [{"name": n, "unit": u} for n, u in features]


def observation_features(cfg: ObservationConfig) -> dict[str, list[dict[str, str]]]:
    """Feature column names and units of each observation array (for the samples manifest)."""
    times = [-cfg.history_s + i / cfg.history_hz for i in range(cfg.history_steps)]
    return {
        "ego_history": _named(EGO_HISTORY_FEATURES),
        "ego_history_mask": [{"name": "valid", "unit": f"bool, poses at t = {[round(t, 3) for t in times]} s"}],
        "ego_state": _named(ego_state_features(cfg)),
        "objects": _named(OBJECT_FEATURES),
        "objects_mask": [{"name": "present", "unit": "bool, object slot filled"}],
        "command": [{"name": "command", "unit": "0 keep, 1 left, 2 right"}],
        **_lane_features(cfg),
    }


def _lane_features(cfg: ObservationConfig) -> dict[str, list[dict[str, str]]]:
    out: dict[str, list[dict[str, str]]] = {}
    if cfg.lanes_ahead:
        ahead = [round(cfg.lanes_ahead_step * (k + 1), 3) for k in range(cfg.lanes_ahead_points)]
        where = f"rows {list(LANE_ROWS)} lane, points at {ahead} m of arc length ahead of the ego's projection"
        out["lanes_ahead"] = [{"name": n, "unit": f"{u}; lane centre, {where}"} for n, u in LANE_POINT_FEATURES]
        out["lanes_ahead_mask"] = [{"name": "valid", "unit": f"bool, the lane exists there ({where})"}]
    if cfg.neighbours:
        ahead = (f"; a car whose offset {cfg.neighbour_lookahead_s} s on at its speed across the lane lies in the ego "
                 "lane takes an ego-lane slot") if cfg.neighbour_lookahead_s > 0 else ""
        out["neighbours"] = [{"name": n, "unit": f"{u}; slots {list(NEIGHBOUR_SLOTS)}{ahead}"}
                             for n, u in neighbour_features(cfg)]
        out["neighbours_mask"] = [{"name": "present", "unit": f"bool, an observed vehicle fills the slot "
                                                              f"({list(NEIGHBOUR_SLOTS)})"}]
    return out


def _check_snapshot(snap: WorldSnapshot, cfg: ObservationConfig) -> None:
    B, Th = snap.ego_track.shape[0], cfg.track_len
    N = snap.agents.shape[1] if snap.agents.ndim == 3 else -1
    expected = {"ego_track": (B, Th, 4), "ego_track_mask": (B, Th), "ego_size": (B, 2), "agents": (B, N, 7),
                "agents_type": (B, N), "agents_mask": (B, N)}
    for name, shape in expected.items():
        got = getattr(snap, name).shape
        if got != shape:
            raise DataError(f"WorldSnapshot.{name}: shape {list(got)}, expected {list(shape)} "
                            f"(Th = history_s/dt + 1 = {cfg.track_len})")
    if not snap.ego_track_mask[:, -1].all():
        raise DataError("WorldSnapshot.ego_track_mask: the last pose (the anchor) must be valid for every sample")


def _kinematics(track: np.ndarray, mask: np.ndarray, cfg: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Longitudinal acceleration and yaw rate (B,) by a backward difference over the window.

    Uses the oldest valid pose inside the window, so a track that just started still gets
    a difference over what exists; with no earlier pose both are 0.
    """
    Th = track.shape[1]
    lo = Th - 1 - round(cfg.kinematics_window_s / cfg.dt)
    if len(track) == 1:
        return tuple(np.array([v]) for v in _kinematics_one(track[0], mask[0], cfg))
    m = mask[:, lo:Th - 1]
    has = m.any(axis=1)
    j = lo + m.argmax(axis=1)
    then = track[np.arange(len(track)), j]                                     # (B, 4) the pose differenced from
    span = np.maximum(Th - 1 - j, 1) * cfg.dt
    accel = (track[:, -1, 3] - then[:, 3]) / span
    yaw_rate = wrap_angle(track[:, -1, 2] - then[:, 2]) / span
    if not has.all():
        accel, yaw_rate = np.where(has, accel, 0.0), np.where(has, yaw_rate, 0.0)
    return accel, yaw_rate


def _kinematics_one(track: np.ndarray, mask: np.ndarray, cfg: ObservationConfig) -> tuple[float, float]:
    """``_kinematics`` of one track (Th, 4) / mask (Th,): the same differences on its scalars."""
    Th = len(track)
    lo = Th - 1 - round(cfg.kinematics_window_s / cfg.dt)
    first = int(mask[lo:Th - 1].argmax())
    if not mask[lo + first]:
        return 0.0, 0.0
    now, then = track[-1], track[lo + first]
    span = max(Th - 1 - lo - first, 1) * cfg.dt
    return float((now[3] - then[3]) / span), wrap_one(float(now[2] - then[2])) / span


def _ego_arrays(snap: WorldSnapshot, frame: EgoFrame, lane: dict[str, np.ndarray], cfg: ObservationConfig,
                ends: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """ego_history (B, H, 4) float32, ego_history_mask (B, H) and ego_state (B, 11 [+ 3]) float32 of
    ``build_observation``; ``lane``: ``RoadGeometry.project`` of the ego poses; ``ends`` (B, 3) the lane-end
    columns (``lane_ends``) or None."""
    track, tmask = snap.ego_track, snap.ego_track_mask
    idx = scaled_range(cfg.history_stride, 0, cfg.history_steps)   # the track poses of ego_history
    if len(track) == 1:
        return _ego_arrays_one(snap, frame, lane, cfg, idx, ends)
    hist = track[:, idx]                                                       # (B, H, 4)
    hmask = tmask[:, idx].astype(bool, copy=False)
    ego_history = np.empty(hist.shape, np.float32)     # ego frame in float64, stored rounded to float32
    ego_history[..., 0], ego_history[..., 1] = frame.xy(hist[..., 0], hist[..., 1])
    ego_history[..., 2] = wrap_angle(hist[..., 2] - per_sample(frame.yaw))
    ego_history[..., 3] = hist[..., 3]
    if not hmask.all():
        ego_history[~hmask] = 0.0
    accel, yaw_rate = _kinematics(track, tmask, cfg)
    ego_state = np.array([
        track[:, -1, 3], accel, yaw_rate, lane["lateral"], wrap_angle(frame.yaw - lane["heading"]),
        lane["lane_index"], lane["n_lanes"], lane["dist_left_edge"], lane["dist_right_edge"],
        snap.ego_size[:, 0], snap.ego_size[:, 1]], dtype=np.float64)          # (11, B)
    if ends is not None:
        ego_state = np.concatenate([ego_state, ends.T])                         # (14, B)
    return {"ego_history": ego_history, "ego_history_mask": hmask,
            "ego_state": ego_state.T.astype(np.float32, order="C")}


def _ego_arrays_one(snap: WorldSnapshot, frame: EgoFrame, lane: dict[str, np.ndarray], cfg: ObservationConfig,
                    idx: np.ndarray, ends: np.ndarray | None) -> dict[str, np.ndarray]:
    """``_ego_arrays`` of one sample on Python floats: each history pose moved into the ego frame by the products and
    sums of ``EgoFrame.xy`` and ``wrap_angle`` (``wrap_one``), the state as one row of scalars (the same float64
    values, rounded to float32 once)."""
    track, tmask = snap.ego_track[0], snap.ego_track_mask[0]
    px, py, yaw0, c, s = (float(a[0]) for a in (frame.x, frame.y, frame.yaw, frame.cos, frame.sin))
    hmask = tmask[idx]
    hist = []
    for (x, y, yaw, speed), valid in zip(track[idx].tolist(), hmask.tolist(), strict=True):
        dx, dy = x - px, y - py
        hist.append((c * dx + s * dy, -s * dx + c * dy, wrap_one(yaw - yaw0), speed) if valid else (0.0,) * 4)
    accel, yaw_rate = _kinematics_one(track, tmask, cfg)
    state = [track[-1, 3], accel, yaw_rate, lane["lateral"][0], wrap_one(yaw0 - float(lane["heading"][0])),
             lane["lane_index"][0], lane["n_lanes"][0], lane["dist_left_edge"][0], lane["dist_right_edge"][0],
             snap.ego_size[0, 0], snap.ego_size[0, 1]]
    return {"ego_history": np.array([hist], np.float32), "ego_history_mask": hmask.astype(bool, copy=False)[None],
            "ego_state": np.array([state if ends is None else state + ends[0].tolist()], np.float32)}


def build_observation(snap: WorldSnapshot, road: Road | RoadGeometry, cfg: ObservationConfig,
                      command: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """World snapshot of B anchors on one road -> planner observation arrays.

    ``road`` may be a ``Road`` or its precomputed ``RoadGeometry`` (callers that build many
    batches on one road pass the geometry once). Returns, in the ego frame at each anchor:
    ego_history (B, H, 4) float32 x, y, yaw, speed of the past poses (oldest first, zeros
    where missing); ego_history_mask (B, H) bool; ego_state (B, 11) float32 (see
    ``EGO_STATE_FEATURES``; with ``cfg.lane_ends`` (B, 14): ``LANE_END_FEATURES`` appended); objects (B, K, 10) float32 (see ``OBJECT_FEATURES``), nearest
    first; objects_mask (B, K) bool; command (B,) int64 (0 keep, 1 left, 2 right; zeros when
    None). With ``cfg.lanes_ahead``: lanes_ahead (B, 3, P, 2) float32 lane centre points (ego,
    left, right lane) every ``lanes_ahead_step`` m of arc length ahead of the ego's projection on
    its lane, following the lane onto the lanes it leads to, and lanes_ahead_mask (B, 3, P) bool
    (False past a lane end or where no lane lies beside; zeros there). With ``cfg.neighbours``:
    neighbours (B, 6, F) float32 gap (m), closing speed (m/s) [, lateral offset (m), lateral speed (m/s)
    with ``cfg.neighbour_lateral``] of the nearest observed vehicle
    ahead / behind in the ego, left and right lane (``NEIGHBOUR_SLOTS``, ``lane_features.neighbours``) and
    neighbours_mask (B, 6) bool. Vectorised over B and N.
    """
    _check_snapshot(snap, cfg)
    geom = road if isinstance(road, RoadGeometry) else RoadGeometry(road)
    B = snap.ego_track.shape[0]
    pose, speed = snap.ego_track[:, -1, :3], snap.ego_track[:, -1, 3]
    frame = EgoFrame(pose)
    lane = geom.project(pose[:, 0:2], pose[:, 2])
    chain = ego_lane_chain(geom, lane, frame, cfg) if cfg.lanes_ahead or cfg.neighbours else None
    ends = None
    if cfg.lane_ends:
        centre = None if chain is None else (chain.xy[:, chain.j0], chain.heading[:, chain.j0])
        ends = lane_ends(geom, lane, pose[:, 0:2], cfg.lane_ends_range, centre)
    out = _ego_arrays(snap, frame, lane, cfg, ends)
    objects, objects_mask = perceived_objects(snap, frame, speed, cfg)
    out.update(objects=objects.astype(np.float32), objects_mask=objects_mask,
               command=np.zeros(B, dtype=np.int64) if command is None
               else np.asarray(command, dtype=np.int64).reshape(B))
    if cfg.lanes_ahead:
        out["lanes_ahead"], out["lanes_ahead_mask"] = lanes_ahead(geom, chain, frame, cfg.lanes_ahead_points)
    if cfg.neighbours:
        out["neighbours"], out["neighbours_mask"] = neighbours(
            chain, objects, objects_mask, frame, snap.ego_size[:, 0], speed, geom.align_cos,
            cfg.neighbour_lateral, cfg.neighbour_lookahead_s)
    return out
