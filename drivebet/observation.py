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

import math
from dataclasses import dataclass

import numpy as np

from drivebet.config import require
from drivebet.errors import DataError
from drivebet.road import RoadGeometry, wrap_angle
from drivebet.road_search import run_starts
from drivebet.scenelog import Road

_OCCLUSION_CHUNK = 1024  # samples per block of the (B, C, C) ray-box test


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


LANE_ROWS = ("ego", "left", "right")
LANE_POINT_FEATURES = [("x", "m, ego frame"), ("y", "m, ego frame")]
NEIGHBOUR_SLOTS = ("ego_ahead", "ego_behind", "left_ahead", "left_behind", "right_ahead", "right_behind")
NEIGHBOUR_FEATURES = [
    ("gap", "m, bumper to bumper along the ego lane (negative: the boxes overlap alongside)"),
    ("closing", "m/s, rate at which the gap shrinks (positive = closing)"),
]
NEIGHBOUR_LATERAL_FEATURES = [   # with neighbour_lateral
    ("lateral", "m, the vehicle's centre from the ego lane's centre, left positive"),
    ("lateral_speed", "m/s, its speed across the lane, left positive"),
]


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
        "ego_state": _named(EGO_STATE_FEATURES),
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


def to_ego_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """World points (B, ..., 2) -> the ego frame of ``pose`` (B, 3) world x, y, yaw."""
    return np.stack(_ego_frame_xy(xy[..., 0], xy[..., 1], pose), axis=-1)


def _ego_frame_xy(x: np.ndarray, y: np.ndarray, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``to_ego_frame`` of world points given as components x, y (B, ...): ego-frame x, y (B, ...)."""
    p = pose.reshape(pose.shape[0], *([1] * (x.ndim - 1)), 3)
    dx, dy = x - p[..., 0], y - p[..., 1]
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return c * dx + s * dy, -s * dx + c * dy


def to_world_frame(xy: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Ego-frame points (B, ..., 2) of ``pose`` (B, 3) -> world points; inverse of ``to_ego_frame``."""
    p = pose.reshape(pose.shape[0], *([1] * (xy.ndim - 2)), 3)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack([p[..., 0] + c * xy[..., 0] - s * xy[..., 1], p[..., 1] + s * xy[..., 0] + c * xy[..., 1]], axis=-1)


def rotate_to_ego(vxy: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """World vectors (B, ..., 2) expressed in the ego frame of heading ``yaw`` (B,)."""
    y = yaw.reshape(yaw.shape[0], *([1] * (vxy.ndim - 2)))
    c, s = np.cos(y), np.sin(y)
    return np.stack([c * vxy[..., 0] + s * vxy[..., 1], -s * vxy[..., 0] + c * vxy[..., 1]], axis=-1)


def _check_snapshot(snap: WorldSnapshot, cfg: ObservationConfig) -> None:
    B = snap.ego_track.shape[0]
    expected = {
        "ego_track": (B, cfg.track_len, 4),
        "ego_track_mask": (B, cfg.track_len),
        "ego_size": (B, 2),
        "agents": (B, snap.agents.shape[1] if snap.agents.ndim == 3 else -1, 7),
        "agents_type": (B, snap.agents.shape[1] if snap.agents.ndim == 3 else -1),
        "agents_mask": (B, snap.agents.shape[1] if snap.agents.ndim == 3 else -1),
    }
    for name, shape in expected.items():
        got = tuple(getattr(snap, name).shape)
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
    m = mask[:, lo:Th - 1]
    has = m.any(axis=1)
    j = lo + np.argmax(m, axis=1)
    rows = np.arange(len(track))
    span = np.maximum(Th - 1 - j, 1) * cfg.dt
    accel = np.where(has, (track[:, -1, 3] - track[rows, j, 3]) / span, 0.0)
    yaw_rate = np.where(has, wrap_angle(track[:, -1, 2] - track[rows, j, 2]) / span, 0.0)
    return accel, yaw_rate


def _ray_hits_boxes(target: np.ndarray, box_xy: np.ndarray, box_yaw: np.ndarray,
                    box_half: np.ndarray) -> np.ndarray:
    """Does the segment from the origin to each target cross each box?

    target (B, C, 2), box_xy (B, C, 2), box_yaw (B, C), box_half (B, C, 2) half length, half
    width; all ego frame. Returns hit (B, C_target, C_box) and origin_inside (B, C_box).
    Slab test in each box's own frame, segment parameter clipped to [0, 1].
    """
    c, s = np.cos(box_yaw)[:, None, :], np.sin(box_yaw)[:, None, :]
    # box-local coordinates of the origin (p0) and of the segment direction (d = target)
    ox, oy = -box_xy[..., 0][:, None, :], -box_xy[..., 1][:, None, :]
    p0 = np.stack([c * ox + s * oy, -s * ox + c * oy], axis=-1)             # (B, 1, Cb, 2)
    tx, ty = target[..., 0][:, :, None], target[..., 1][:, :, None]
    d = np.stack([c * tx + s * ty, -s * tx + c * ty], axis=-1)              # (B, Ct, Cb, 2)
    h = box_half[:, None, :, :]
    flat = np.abs(d) < 1e-9
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (-h - p0) / d
        t2 = (h - p0) / d
    inside = np.abs(p0) <= h
    lo = np.where(flat, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(flat, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    tmin = np.maximum(np.maximum(lo[..., 0], lo[..., 1]), 0.0)
    tmax = np.minimum(np.minimum(hi[..., 0], hi[..., 1]), 1.0)
    return tmin <= tmax, inside[:, 0].all(axis=-1)


def _occluded(xy: np.ndarray, yaw: np.ndarray, size: np.ndarray, dist: np.ndarray,
              present: np.ndarray) -> np.ndarray:
    """(B, C) bool: the centre ray to object i crosses the box of a nearer present object j."""
    out = np.zeros(present.shape, dtype=bool)
    C = present.shape[1]
    not_self = ~np.eye(C, dtype=bool)[None]
    for i in range(0, len(xy), _OCCLUSION_CHUNK):  # blocks of samples bound the (B, C, C) memory
        sl = slice(i, i + _OCCLUSION_CHUNK)
        hit, origin_inside = _ray_hits_boxes(xy[sl], xy[sl], yaw[sl], 0.5 * size[sl])
        occluder = present[sl] & ~origin_inside                                # (b, Cb)
        nearer = dist[sl][:, None, :] < dist[sl][:, :, None]                   # box j nearer than target i
        out[sl] = (hit & nearer & occluder[:, None, :] & not_self).any(axis=2)
    return out & present


def _gather(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[b, idx[b, c]] (B, C, ...) of a (B, N, ...) and idx (B, C): ``np.take_along_axis`` on axis 1, as one
    take of whole rows of the flat (B * N, ...) array (2-4x faster)."""
    B, N = a.shape[:2]
    return np.take(a.reshape(B * N, *a.shape[2:]), idx + N * np.arange(B)[:, None], axis=0)


def _objects(snap: WorldSnapshot, pose: np.ndarray, ego_speed: np.ndarray,
             cfg: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Perceived objects (B, K, Fo) float64 nearest first, and their mask (B, K)."""
    B, N = snap.agents_mask.shape
    K = cfg.max_objects
    ag = snap.agents
    rel = to_ego_frame(ag[..., 0:2], pose)                                     # (B, N, 2)
    dist = np.hypot(rel[..., 0], rel[..., 1])
    perceived = snap.agents_mask & (dist <= cfg.perception_range)
    C = min(N, cfg.occlusion_candidates if cfg.occlusion else K)
    order = np.argsort(np.where(perceived, dist, np.inf), axis=1, kind="stable")[:, :C]
    present = _gather(perceived, order)
    rel, dist, ag = _gather(rel, order), _gather(dist, order), _gather(ag, order)
    is_truck = _gather(snap.agents_type, order) == 1
    ryaw = wrap_angle(ag[..., 2] - pose[:, None, 2])
    if cfg.occlusion and C > 1:
        present &= ~_occluded(rel, ryaw, ag[..., 5:7], dist, present)
        # visible objects first, keeping nearest-first order among them
        keep = np.argsort(~present, axis=1, kind="stable")[:, :K]
        present, rel, dist, ag, ryaw, is_truck = (
            _gather(x, keep) for x in (present, rel, dist, ag, ryaw, is_truck))
    ego_v = ego_speed[:, None] * np.stack([np.cos(pose[:, 2]), np.sin(pose[:, 2])], axis=-1)
    rel_v = rotate_to_ego(ag[..., 3:5] - ego_v[:, None, :], pose[:, 2])
    n = present.shape[1]
    feats = np.zeros((B, K, len(OBJECT_FEATURES)))         # filled slot by slot; fewer agents than slots: zeros
    f = feats[:, :n]
    f[..., 0:2], f[..., 2:4], f[..., 4], f[..., 5] = rel, rel_v, np.cos(ryaw), np.sin(ryaw)
    f[..., 6:8], f[..., 8], f[..., 9] = ag[..., 5:7], is_truck, dist
    f[~present] = 0.0
    out = np.zeros((B, K), dtype=bool)
    out[:, :n] = present
    return feats, out


def _ego_lane_chain(geom: RoadGeometry, lane: dict[str, np.ndarray], cfg: ObservationConfig
                    ) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The ego's lane followed along its links: ``RoadGeometry.along`` arrays (B, J, ...) at arc
    offsets (J,) m from the ego's projection: every ``lanes_ahead_step`` from behind the
    perception range (with ``neighbours``) to the last lane point ahead or the range ahead."""
    back = math.ceil(cfg.perception_range / cfg.lanes_ahead_step) if cfg.neighbours else 0
    fwd = max(cfg.lanes_ahead_points if cfg.lanes_ahead else 0, back)
    offsets = cfg.lanes_ahead_step * np.arange(-back, fwd + 1)
    B, J = len(lane["lane"]), len(offsets)
    w = geom.along(np.repeat(lane["lane"], J), (lane["s"][:, None] + offsets).ravel())
    return {k: v.reshape(B, J, *v.shape[1:]) for k, v in w.items()}, offsets


def _lanes_ahead(geom: RoadGeometry, chain: dict[str, np.ndarray], offsets: np.ndarray, pose: np.ndarray,
                 cfg: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Lane centre points ahead (B, 3, P, 2) float32 ego frame (rows ``LANE_ROWS``; zeros where not
    valid) and valid (B, 3, P): the ego lane at the chain points, its neighbours abreast of them."""
    k0 = int(np.searchsorted(offsets, 0.0)) + 1
    sl = slice(k0, k0 + cfg.lanes_ahead_points)
    xy, heading, width, valid = chain["xy"][:, sl], chain["heading"][:, sl], chain["width"][:, sl], chain["valid"][:, sl]
    B, P = valid.shape
    # one query for both sides: the points one lane width to the left, then to the right
    c, v = geom.abreast(np.tile(xy.reshape(-1, 2), (2, 1)), np.tile(heading.ravel(), 2),
                        np.concatenate([width.ravel(), -width.ravel()]))
    mask = np.concatenate([valid[:, None], v.reshape(2, B, P).transpose(1, 0, 2)], axis=1)       # (B, 3, P)
    side = c.reshape(2, B, P, 2).transpose(1, 0, 2, 3)                                           # (B, 2, P, 2)
    out = np.empty((B, 3, P, 2), np.float32)    # ego frame in float64, stored rounded to float32
    out[:, 0, :, 0], out[:, 0, :, 1] = _ego_frame_xy(xy[..., 0], xy[..., 1], pose)
    out[:, 1:, :, 0], out[:, 1:, :, 1] = _ego_frame_xy(side[..., 0], side[..., 1], pose)
    out[~mask] = 0.0
    return out, mask


def _neighbours(chain: dict[str, np.ndarray], offsets: np.ndarray, objects: np.ndarray, present: np.ndarray,
                pose: np.ndarray, ego_length: np.ndarray, speed: np.ndarray, align_cos: float,
                lateral: bool = False, lookahead_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Nearest observed vehicle ahead and behind in the ego, left and right lane.

    objects (B, K, Fo) / present (B, K): the observation's object slots (``OBJECT_FEATURES``,
    ego frame). Each object is placed along the ego lane's chain (a polyline through the chain
    points, its first and last segments extended; the nearer of the two segments at the object's
    nearest chain point): arc s from the ego's projection and signed
    offset d (left positive). With w the ego lane's width there, it is in the ego lane when
    |d| <= w/2, the left lane when w/2 < d <= 3w/2, the right lane when -3w/2 <= d < -w/2, and
    only when it heads the lane's way (cos > ``align_cos``). Ahead: s > 0. Gap = |s| - half of
    both lengths; closing = ego minus object speed along the lane (ahead), the reverse (behind),
    each speed taken along the lane direction at its place (the chain points' lane headings,
    interpolated).
    With ``lateral`` also d and the object's velocity along the lane's left normal at its place. With
    ``lookahead_s`` > 0 an object is in the ego lane as well when |d + lookahead_s x that velocity| <= w/2.
    Returns (B, 6, F) gap, closing[, d, lateral speed] in ``NEIGHBOUR_SLOTS`` order (0 where empty)
    and present (B, 6).
    """
    B, K = present.shape
    cx, cy = _ego_frame_xy(chain["xy"][..., 0], chain["xy"][..., 1], pose)     # (B, J) chain points
    S = cx.shape[1] - 1                                                         # segments
    dx, dy = np.diff(cx, axis=1), np.diff(cy, axis=1)
    seg_len = np.maximum(np.hypot(dx, dy), 1e-9)                               # (B, S)
    ux, uy = dx / seg_len, dy / seg_len
    idx = np.flatnonzero(present)                                               # the present objects, (P,)
    b, k = idx // K, idx % K
    o = objects.reshape(B * K, -1)[idx]                                         # (P, Fo)
    x, y = o[:, 0], o[:, 1]
    # candidates: the two segments at each object's nearest chain point
    near_pt = _nearest_point(x, y, cx, cy, b)                                   # (P,)
    # (B, J) point and (B, S) segment arrays are read flat, at rows b (one take instead of 2-D indexing)
    cxf, cyf, uxf, uyf, lenf = cx.ravel(), cy.ravel(), ux.ravel(), uy.ravel(), seg_len.ravel()
    bj, bs = b * (S + 1), b * S
    best = np.empty(len(idx), np.int64)
    t = np.empty(len(idx))
    d2 = np.full(len(idx), np.inf)
    for seg in (np.maximum(near_pt - 1, 0), np.minimum(near_pt, S - 1)):      # the segment ending / starting there
        rx, ry = x - cxf[bj + seg], y - cyf[bj + seg]
        sx, sy = uxf[bs + seg], uyf[bs + seg]
        tc = np.clip(rx * sx + ry * sy, np.where(seg == 0, -np.inf, 0.0), np.where(seg == S - 1, np.inf, lenf[bs + seg]))
        e = (rx - tc * sx) ** 2 + (ry - tc * sy) ** 2
        closer = e < d2
        best, t, d2 = np.where(closer, seg, best), np.where(closer, tc, t), np.where(closer, e, d2)
    pj, ps = bj + best, bs + best
    rx, ry = x - cxf[pj], y - cyf[pj]
    s = offsets[best] + t
    lat = uxf[ps] * ry - uyf[ps] * rx
    w = chain["width"].ravel()[pj]
    # the lane direction at the object: the chain points' lane headings, interpolated (ego frame)
    h = wrap_angle(chain["heading"] - pose[:, 2:3])                            # (B, J)
    hf = h.ravel()
    h0 = hf[pj]
    hd = h0 + np.clip(t / lenf[ps], 0.0, 1.0) * wrap_angle(hf[pj + 1] - h0)
    lx, ly = np.cos(hd), np.sin(hd)
    across = -(o[:, 2] + speed[b]) * ly + o[:, 3] * lx                          # velocity on the lane's left normal
    in_ego = np.abs(lat) <= 0.5 * w
    if lookahead_s > 0:
        in_ego |= np.abs(lat + lookahead_s * across) <= 0.5 * w
    row = np.where(in_ego, 0, np.where(lat > 0, 1, 2))
    aligned = o[:, 4] * lx + o[:, 5] * ly > align_cos
    ahead = s > 0.0
    slot = np.where((np.abs(lat) <= 1.5 * w) & aligned, 2 * row + ~ahead, -1)   # (P,) into NEIGHBOUR_SLOTS
    # the nearest (smallest |s|, then first slot k) object of each (sample, slot)
    n_slots = len(NEIGHBOUR_SLOTS)
    key = np.full((B * n_slots, K), np.inf)
    f = slot >= 0
    key[b[f] * n_slots + slot[f], k[f]] = np.abs(s[f])
    pick = np.argmin(key, axis=1)                                              # (B * 6,)
    found = np.isfinite(key[np.arange(B * n_slots), pick]).reshape(B, n_slots)
    j0 = int(np.searchsorted(offsets, 0.0))                                    # the chain point at the ego
    obj_along = (o[:, 2] + speed[b]) * lx + (o[:, 3] + 0.0) * ly               # relative velocity + ego's, along the lane
    columns = [np.where(ahead, s, -s) - 0.5 * (ego_length[b] + o[:, 6]),                   # gap
               np.where(ahead, 1.0, -1.0) * ((speed * np.cos(h[:, j0]))[b] - obj_along)]  # closing
    if lateral:
        columns += [lat, across]                                               # offset; velocity across
    per_object = np.zeros((B * K, len(columns)))
    per_object[idx] = np.stack(columns, -1)                                     # (P, F) scattered to slots
    feats = per_object.reshape(B, K, -1)[np.arange(B)[:, None], pick.reshape(B, n_slots)]   # (B, 6, F)
    return np.where(found[..., None], feats, 0.0), found


def _nearest_point(x: np.ndarray, y: np.ndarray, cx: np.ndarray, cy: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Index j (P,) of the first nearest of the points (cx[b], cy[b]) (rows of (B, J)) to each point
    (x, y) (P,): ``np.argmin((x - cx[b]) ** 2 + (y - cy[b]) ** 2, axis=1)`` (same formula), testing
    only the points whose x lies within the distance to the nearest-in-x point (a point farther in x
    alone is farther), found by searching each row sorted by x."""
    B, J = cx.shape
    order = np.argsort(cx, axis=1, kind="stable")
    span = 2.0 * (np.abs(cx).max(initial=0.0) + np.abs(x).max(initial=0.0) + 1.0)  # keeps the rows apart
    keys = (np.take_along_axis(cx, order, axis=1) + span * np.arange(B)[:, None]).ravel()
    flat_order = order.ravel()
    base, first = span * b, b * J
    guess = flat_order[np.clip(np.searchsorted(keys, x + base), first, first + J - 1)]
    cxf, cyf = cx.ravel(), cy.ravel()
    ex, ey = x - cxf[first + guess], y - cyf[first + guess]
    r = np.sqrt(ex * ex + ey * ey) * (1.0 + 1e-9) + 1e-12 * span * B + 1e-9    # covers the keys' rounding
    lo = np.clip(np.searchsorted(keys, x + base - r, side="left"), first, first + J)
    hi = np.clip(np.searchsorted(keys, x + base + r, side="right"), first, first + J)
    n = hi - lo
    q = np.repeat(np.arange(len(x)), n)                                         # (point, candidate) pairs
    j = flat_order[np.arange(n.sum()) + np.repeat(lo - (np.cumsum(n) - n), n)]
    fq = first[q] + j
    ex, ey = x[q] - cxf[fq], y[q] - cyf[fq]
    d2 = ex * ex + ey * ey
    starts = run_starts(q)
    nearest = np.repeat(np.minimum.reduceat(d2, starts), np.diff(np.append(starts, len(q)))) if len(q) else d2
    return np.minimum.reduceat(np.where(d2 == nearest, j, J), starts) if len(q) else np.zeros(0, np.int64)


def build_observation(snap: WorldSnapshot, road: Road | RoadGeometry, cfg: ObservationConfig,
                      command: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """World snapshot of B anchors on one road -> planner observation arrays.

    ``road`` may be a ``Road`` or its precomputed ``RoadGeometry`` (callers that build many
    batches on one road pass the geometry once). Returns, in the ego frame at each anchor:
    ego_history (B, H, 4) float32 x, y, yaw, speed of the past poses (oldest first, zeros
    where missing); ego_history_mask (B, H) bool; ego_state (B, 11) float32 (see
    ``EGO_STATE_FEATURES``); objects (B, K, 10) float32 (see ``OBJECT_FEATURES``), nearest
    first; objects_mask (B, K) bool; command (B,) int64 (0 keep, 1 left, 2 right; zeros when
    None). With ``cfg.lanes_ahead``: lanes_ahead (B, 3, P, 2) float32 lane centre points (ego,
    left, right lane) every ``lanes_ahead_step`` m of arc length ahead of the ego's projection on
    its lane, following the lane onto the lanes it leads to, and lanes_ahead_mask (B, 3, P) bool
    (False past a lane end or where no lane lies beside; zeros there). With ``cfg.neighbours``:
    neighbours (B, 6, F) float32 gap (m), closing speed (m/s) [, lateral offset (m), lateral speed (m/s)
    with ``cfg.neighbour_lateral``] of the nearest observed vehicle
    ahead / behind in the ego, left and right lane (``NEIGHBOUR_SLOTS``, ``_neighbours``) and
    neighbours_mask (B, 6) bool. Vectorised over B and N.
    """
    _check_snapshot(snap, cfg)
    geom = road if isinstance(road, RoadGeometry) else RoadGeometry(road)
    track, tmask = snap.ego_track, snap.ego_track_mask
    B = track.shape[0]
    pose = track[:, -1, :3]
    speed = track[:, -1, 3]

    idx = np.arange(cfg.history_steps) * cfg.history_stride
    hist = track[:, idx]                                                       # (B, H, 4)
    hmask = tmask[:, idx]
    hxy = to_ego_frame(hist[..., 0:2], pose)
    hyaw = wrap_angle(hist[..., 2] - pose[:, None, 2])
    ego_history = np.concatenate([hxy, hyaw[..., None], hist[..., 3:4]], axis=-1)
    ego_history = np.where(hmask[..., None], ego_history, 0.0)

    accel, yaw_rate = _kinematics(track, tmask, cfg)
    lane = geom.project(pose[:, 0:2], pose[:, 2])
    ego_state = np.stack([
        speed, accel, yaw_rate, lane["lateral"], wrap_angle(pose[:, 2] - lane["heading"]),
        lane["lane_index"], lane["n_lanes"], lane["dist_left_edge"], lane["dist_right_edge"],
        snap.ego_size[:, 0], snap.ego_size[:, 1]], axis=-1)

    objects, objects_mask = _objects(snap, pose, speed, cfg)
    cmd = np.zeros(B, dtype=np.int64) if command is None else np.asarray(command, dtype=np.int64).reshape(B)
    out = {
        "ego_history": ego_history.astype(np.float32),
        "ego_history_mask": hmask.astype(bool),
        "ego_state": ego_state.astype(np.float32),
        "objects": objects.astype(np.float32),
        "objects_mask": objects_mask,
        "command": cmd,
    }
    if cfg.lanes_ahead or cfg.neighbours:
        chain, offsets = _ego_lane_chain(geom, lane, cfg)
    if cfg.lanes_ahead:
        points, mask = _lanes_ahead(geom, chain, offsets, pose, cfg)
        out.update(lanes_ahead=points, lanes_ahead_mask=mask)
    if cfg.neighbours:
        feats, mask = _neighbours(chain, offsets, objects, objects_mask, pose, snap.ego_size[:, 0], speed,
                                  geom.align_cos, cfg.neighbour_lateral, cfg.neighbour_lookahead_s)
        out.update(neighbours=feats.astype(np.float32), neighbours_mask=mask)
    return out
