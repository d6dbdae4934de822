"""Partial observation of the other agents: the ``max_objects`` nearest within ``perception_range`` of the ego
centre, nearest first, optionally without those occluded by nearer vehicles (see ``drivebet.observation``)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from drivebet.ego_frame import EgoFrame, per_sample, wrap_one
from drivebet.road import wrap_angle

if TYPE_CHECKING:
    from drivebet.observation import ObservationConfig, WorldSnapshot

_OCCLUSION_CHUNK = 1024  # samples per block of the (B, C, C) ray-box test
N_OBJECT_FEATURES = 10   # drivebet.observation.OBJECT_FEATURES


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


def perceived_objects(snap: WorldSnapshot, frame: EgoFrame, ego_speed: np.ndarray,
                      cfg: ObservationConfig) -> tuple[np.ndarray, np.ndarray]:
    """Perceived objects (B, K, ``N_OBJECT_FEATURES``) float64 nearest first (``OBJECT_FEATURES``, the ego
    frames of ``frame``; zeros in empty slots), and their mask (B, K)."""
    B, N = snap.agents_mask.shape
    K = cfg.max_objects
    if B == 1 and not cfg.occlusion:
        return _perceived_one(snap, frame, ego_speed, K, cfg.perception_range)
    ag = snap.agents
    rx, ry = frame.xy(ag[..., 0], ag[..., 1])                                  # (B, N)
    dist = np.hypot(rx, ry)
    perceived = snap.agents_mask & (dist <= cfg.perception_range)
    C = min(N, cfg.occlusion_candidates if cfg.occlusion else K)
    order = np.where(perceived, dist, np.inf).argsort(axis=1, kind="stable")[:, :C]
    rows = order.ravel() if B == 1 else (order + N * np.arange(B)[:, None]).ravel()   # into the flat (B * N, ...) arrays
    rx, ry, dist, present = (a.reshape(B * N)[rows].reshape(B, C) for a in (rx, ry, dist, perceived))
    ag = ag.reshape(B * N, 7)[rows].reshape(B, C, 7)
    is_truck = snap.agents_type.reshape(B * N)[rows].reshape(B, C) == 1
    # per-sample terms (B, 1) broadcast along the objects; one sample's as scalars (the same products)
    yaw, c, s, ego_vx, ego_vy = map(per_sample, (frame.yaw, frame.cos, frame.sin, ego_speed * frame.cos,
                                                 ego_speed * frame.sin))
    ryaw = wrap_angle(ag[..., 2] - yaw)
    if cfg.occlusion and C > 1:
        rel = np.stack([rx, ry], axis=-1)
        present &= ~_occluded(rel, ryaw, ag[..., 5:7], dist, present)
        # visible objects first, keeping nearest-first order among them
        keep = np.argsort(~present, axis=1, kind="stable")[:, :K]
        present, rx, ry, dist, ag, ryaw, is_truck = (
            _gather(x, keep) for x in (present, rx, ry, dist, ag, ryaw, is_truck))
    vx, vy = ag[..., 3] - ego_vx, ag[..., 4] - ego_vy
    n = present.shape[1]
    feats = np.zeros((B, K, N_OBJECT_FEATURES))            # filled slot by slot; fewer agents than slots: zeros
    f = feats[:, :n]
    f[..., 0], f[..., 1], f[..., 2], f[..., 3] = rx, ry, c * vx + s * vy, -s * vx + c * vy
    f[..., 4], f[..., 5], f[..., 6:8], f[..., 8], f[..., 9] = np.cos(ryaw), np.sin(ryaw), ag[..., 5:7], is_truck, dist
    f[~present] = 0.0
    out = np.zeros((B, K), dtype=bool)
    out[:, :n] = present
    return feats, out


def _perceived_one(snap: WorldSnapshot, frame: EgoFrame, ego_speed: np.ndarray, K: int, reach: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``perceived_objects`` of one sample without occlusion: every agent's distance, then the features of the nearest
    K perceived ones object by object on Python floats (the same products and sums, ``wrap_one`` for ``wrap_angle``,
    the cosines and sines through numpy). Sorted by distance, the perceived come first: the slots after them are the
    empty ones."""
    agents = snap.agents[0]
    rx, ry = frame.xy(agents[:, 0], agents[:, 1])
    dist = np.hypot(rx, ry)
    perceived = snap.agents_mask[0] & (dist <= reach)
    order = np.where(perceived, dist, np.inf).argsort(kind="stable")[:min(np.count_nonzero(perceived), K)]
    yaw0, c, s, v = (float(a[0]) for a in (frame.yaw, frame.cos, frame.sin, ego_speed))
    ego_vx, ego_vy = v * c, v * s
    rows = agents[order].tolist()
    ryaw = np.array([wrap_one(r[2] - yaw0) for r in rows])
    slots = []
    for x, y, d, (_, _, _, avx, avy, length, width), kind, cos, sin in zip(
            rx[order].tolist(), ry[order].tolist(), dist[order].tolist(), rows, snap.agents_type[0, order].tolist(),
            np.cos(ryaw).tolist(), np.sin(ryaw).tolist(), strict=True):
        vx, vy = avx - ego_vx, avy - ego_vy                                     # relative velocity, world frame
        slots.append((x, y, c * vx + s * vy, -s * vx + c * vy, cos, sin, length, width, kind == 1, d))
    feats = np.zeros((1, K, N_OBJECT_FEATURES))     # fewer perceived agents than slots: zeros
    if slots:
        feats[0, :len(slots)] = slots
    out = np.zeros((1, K), dtype=bool)
    out[0, :len(slots)] = True
    return feats, out
