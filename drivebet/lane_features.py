"""Lane features of the observation: the ego's lane chain (its centre line followed along the lane links),
the lane centre points ahead of the ego (``lanes_ahead``) and the nearest observed vehicle ahead and behind in
the ego, left and right lane (``neighbours``); see ``drivebet.observation``."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from drivebet.ego_frame import EgoFrame, scaled_range, wrap_one
from drivebet.road import RoadGeometry, wrap_angle
from drivebet.road_abreast import chain_abreast
from drivebet.road_point import along_lane
from drivebet.road_search import run_starts

if TYPE_CHECKING:
    from drivebet.observation import ObservationConfig

LANE_ROWS = ("ego", "left", "right")
NEIGHBOUR_SLOTS = ("ego_ahead", "ego_behind", "left_ahead", "left_behind", "right_ahead", "right_behind")
_SLOT = np.array([4, 2, 0, 0])  # slot of an object (in the ego lane, left of its centre): right, left, ego, ego
_SLOT_LIST = _SLOT.tolist()
_DENSE_PAIRS = 1 << 14  # (object, chain point) pairs up to which ``_nearest_point`` tests every pair


@dataclass
class LaneChain:
    """The ego's lane followed along its links, sampled at arc ``offsets`` (J,) m from the ego's projection
    (offset 0 at index ``j0``): world ``xy`` (B, J, 2), lane ``heading`` rad, ``width`` m, ``valid``, ``seg`` (B, J)
    (``RoadGeometry.along``), and the points in the ego frame, ``x``, ``y`` (B, J) m."""

    offsets: np.ndarray
    j0: int
    xy: np.ndarray
    heading: np.ndarray
    width: np.ndarray
    valid: np.ndarray
    seg: np.ndarray
    x: np.ndarray
    y: np.ndarray


def ego_lane_chain(geom: RoadGeometry, lane: dict[str, np.ndarray], frame: EgoFrame,
                   cfg: ObservationConfig) -> LaneChain:
    """The chain of the ego's lane (``lane``: ``RoadGeometry.project`` of the ego poses) every
    ``lanes_ahead_step`` from behind the perception range (with ``neighbours``) to the last lane point ahead
    or the range ahead."""
    back = math.ceil(cfg.perception_range / cfg.lanes_ahead_step) if cfg.neighbours else 0
    fwd = max(cfg.lanes_ahead_points if cfg.lanes_ahead else 0, back)
    offsets = scaled_range(cfg.lanes_ahead_step, -back, fwd + 1)
    B, J = len(lane["lane"]), len(offsets)
    if B == 1:      # one chain: the walk along one lane
        w = along_lane(geom, int(lane["lane"][0]), lane["s"][0] + offsets)
    else:
        w = geom.along(lane["lane"].repeat(J), (lane["s"][:, None] + offsets).ravel())
    xy = w["xy"].reshape(B, J, 2)
    x, y = frame.xy(xy[..., 0], xy[..., 1])
    return LaneChain(offsets, back, xy, w["heading"].reshape(B, J), w["width"].reshape(B, J),
                     w["valid"].reshape(B, J), w["seg"].reshape(B, J), x, y)


def lanes_ahead(geom: RoadGeometry, chain: LaneChain, frame: EgoFrame, points: int) -> tuple[np.ndarray, np.ndarray]:
    """Lane centre points ahead (B, 3, P = ``points``, 2) float32 ego frame (rows ``LANE_ROWS``; zeros where not
    valid) and valid (B, 3, P): the ego lane at the chain points, its neighbours abreast of them."""
    sl = slice(chain.j0 + 1, chain.j0 + 1 + points)
    if len(chain.x) == 1 and chain.valid[0, sl].all():    # one chain on the road: the road's candidates beside it
        return _lanes_ahead_one(geom, chain, frame, sl)
    xy, heading, width = chain.xy[:, sl].reshape(-1, 2), chain.heading[:, sl].ravel(), chain.width[:, sl].ravel()
    B, P = len(chain.x), points
    # one query for both sides: the points one lane width to the left, then to the right
    c, v = geom.abreast(np.concatenate([xy, xy]), np.concatenate([heading, heading]),
                        np.concatenate([width, -width]))
    mask = np.empty((B, 3, P), bool)
    mask[:, 0], mask[:, 1:] = chain.valid[:, sl], v.reshape(2, B, P).transpose(1, 0, 2)
    out = np.empty((B, 3, P, 2), np.float32)    # ego frame in float64, stored rounded to float32
    out[:, 0, :, 0], out[:, 0, :, 1] = chain.x[:, sl], chain.y[:, sl]
    side = c.reshape(2, B, P, 2)
    sx, sy = frame.xy(side[..., 0], side[..., 1], axis=1)                     # (2, B, P)
    out[:, 1:, :, 0], out[:, 1:, :, 1] = sx.transpose(1, 0, 2), sy.transpose(1, 0, 2)
    out[~mask] = 0.0
    return out, mask


def _lanes_ahead_one(geom: RoadGeometry, chain: LaneChain, frame: EgoFrame, sl: slice) -> tuple[np.ndarray, np.ndarray]:
    """``lanes_ahead`` of one chain whose points ``sl`` all lie on the road (``road_abreast.chain_abreast``)."""
    P = sl.stop - sl.start
    cx, cy, valid = chain_abreast(geom, chain.xy[0, sl], chain.seg[0, sl])
    mask = np.empty((1, 3, P), bool)
    mask[0, 0], mask[0, 1:] = True, valid.reshape(2, P)     # the ego lane's points all valid
    out = np.zeros((1, 3, P, 2), np.float32)    # ego frame in float64, stored rounded to float32
    out[0, 0, :, 0], out[0, 0, :, 1] = chain.x[0, sl], chain.y[0, sl]
    sx, sy = frame.xy(cx, cy)
    np.copyto(out[0, 1:, :, 0], sx.reshape(2, P), where=mask[0, 1:])
    np.copyto(out[0, 1:, :, 1], sy.reshape(2, P), where=mask[0, 1:])
    return out, mask


def _place_on_chain(chain: LaneChain, x: np.ndarray, y: np.ndarray, b: np.ndarray, yaw: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ego-frame points (x, y) (P,) of samples b (P,) along their chain (a polyline through the chain points,
    its first and last segments extended; the nearer of the two segments at the point's nearest chain point):
    arc s from the ego's projection, signed offset d (left positive), the ego lane's width there and the lane
    direction at the place (cos, sin; the chain points' lane headings interpolated, ego frame of ``yaw``)."""
    cx, cy = chain.x, chain.y
    B, J = cx.shape
    S, P = J - 1, len(x)                                                        # segments, points
    dx, dy = cx[:, 1:] - cx[:, :-1], cy[:, 1:] - cy[:, :-1]
    seg_len = np.maximum(np.hypot(dx, dy), 1e-9)                               # (B, S)
    ux, uy = (dx / seg_len).ravel(), (dy / seg_len).ravel()
    lenf, cxf, cyf = seg_len.ravel(), cx.ravel(), cy.ravel()  # (B, J) / (B, S) arrays read flat at rows b
    near_pt = _nearest_point(x, y, cx, cy, b)                                   # (P,)
    seg = np.empty((2, P), np.int64)                    # candidates: the segments ending / starting there
    np.maximum(near_pt - 1, 0, out=seg[0])
    np.minimum(near_pt, S - 1, out=seg[1])
    pj, ps = b * J + seg, b * S + seg                                          # (2, P)
    rx, ry = x - cxf[pj], y - cyf[pj]
    sx, sy = ux[ps], uy[ps]
    lo, hi = np.zeros(seg.shape), lenf[ps]          # the first and last segments extended
    lo[seg == 0] = -np.inf
    hi[seg == S - 1] = np.inf
    tc = np.minimum(np.maximum(rx * sx + ry * sy, lo), hi)
    e = (rx - tc * sx) ** 2 + (ry - tc * sy) ** 2
    second = e[1] < np.fmin(e[0], np.inf)                                      # the first nearer one wins ties
    pick = second * P + np.arange(P)                    # of the two candidates, into the flat (2 * P,) arrays
    best, t, pj, ps = (a.ravel()[pick] for a in (seg, tc, pj, ps))
    s = chain.offsets[best] + t
    lat = sx.ravel()[pick] * ry.ravel()[pick] - sy.ravel()[pick] * rx.ravel()[pick]
    hf = wrap_angle(chain.heading - yaw[:, None]).ravel()                      # (B * J,) ego frame
    h0 = hf[pj]
    hd = h0 + np.minimum(np.maximum(t / lenf[ps], 0.0), 1.0) * wrap_angle(hf[pj + 1] - h0)
    return s, lat, chain.width.ravel()[pj], np.cos(hd), np.sin(hd)


def neighbours(chain: LaneChain, objects: np.ndarray, present: np.ndarray, frame: EgoFrame, ego_length: np.ndarray,
               speed: np.ndarray, align_cos: float, lateral: bool = False, lookahead_s: float = 0.0
               ) -> tuple[np.ndarray, np.ndarray]:
    """Nearest observed vehicle ahead and behind in the ego, left and right lane.

    objects (B, K, Fo) / present (B, K): the observation's object slots (``OBJECT_FEATURES``, ego frame). Each
    object is placed along the ego lane's chain (``_place_on_chain``): arc s from the ego's projection and signed
    offset d (left positive). With w the ego lane's width there, it is in the ego lane when |d| <= w/2, the left
    lane when w/2 < d <= 3w/2, the right lane when -3w/2 <= d < -w/2, and only when it heads the lane's way
    (cos > ``align_cos``). Ahead: s > 0. Gap = |s| - half of both lengths; closing = ego minus object speed along
    the lane (ahead), the reverse (behind), each speed taken along the lane direction at its place.
    With ``lateral`` also d and the object's velocity along the lane's left normal at its place. With
    ``lookahead_s`` > 0 an object is in the ego lane as well when |d + lookahead_s x that velocity| <= w/2.
    Returns (B, 6, F) float32 gap, closing[, d, lateral speed] in ``NEIGHBOUR_SLOTS`` order (0 where empty)
    and present (B, 6).
    """
    B, K = present.shape
    if B == 1:
        return _neighbours_one(chain, objects[0, present[0]], frame, float(ego_length[0]), float(speed[0]), align_cos,
                               lateral, lookahead_s)
    idx = present.ravel().nonzero()[0]                                          # the present objects, (P,)
    b, k = np.divmod(idx, K)
    o = objects.reshape(B * K, -1)[idx].T                                       # (Fo, P)
    s, lat, w, lx, ly = _place_on_chain(chain, o[0], o[1], b, frame.yaw)
    return _slots((chain, o, k, s, lat, w, lx, ly), b, K, frame, ego_length, speed, align_cos, lateral, lookahead_s)


def _slots(placed: tuple, b: np.ndarray, K: int, frame: EgoFrame, ego_length: np.ndarray, speed: np.ndarray,
           align_cos: float, lateral: bool, lookahead_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``neighbours``' slots and features of the placed objects (``_place_on_chain`` of the present objects o (Fo, P),
    slots k, samples b (P,)) of B = len(speed) samples."""
    chain, o, k, s, lat, w, lx, ly = placed
    B = len(speed)
    idx = b * K + k
    vx = o[2] + speed[b]                                                        # relative velocity + ego's
    across = -vx * ly + o[3] * lx                                               # velocity on the lane's left normal
    half, dist = 0.5 * w, np.abs(lat)
    in_ego = dist <= half
    if lookahead_s > 0:
        in_ego |= np.abs(lat + lookahead_s * across) <= half
    aligned = o[4] * lx + o[5] * ly > align_cos
    behind = s <= 0.0                                                           # not ahead (s > 0)
    # (P,) into NEIGHBOUR_SLOTS: 0 ego lane, 2 left, 4 right, + 1 behind
    slot = _SLOT[in_ego * 2 + (lat > 0)] + behind
    # the nearest (smallest |s|, then first slot k) object of each (sample, slot)
    n_slots = len(NEIGHBOUR_SLOTS)
    key = np.empty((B * n_slots, K))
    key.fill(np.inf)
    f = ((dist <= 1.5 * w) & aligned).nonzero()[0]
    key[b[f] * n_slots + slot[f], k[f]] = np.abs(s[f])
    pick = key.argmin(axis=1)                                                   # (B * 6,)
    rows = pick + K * (np.arange(B * n_slots) // n_slots)                       # into the flat (B * K,) objects
    found = np.isfinite(key.min(axis=1))                                        # its key: the object's |s|
    n_feats = 4 if lateral else 2
    per_object = np.zeros((B * K, n_feats))
    gap = s.copy()                                                              # |s| as s ahead, -s behind
    np.negative(s, out=gap, where=behind)
    per_object[idx, 0] = gap - 0.5 * (ego_length[b] + o[6])                    # gap
    obj_along = vx * lx + (o[3] + 0.0) * ly
    per_object[idx, 1] = (1.0 - 2.0 * behind) * ((speed * np.cos(wrap_angle(chain.heading[:, chain.j0] - frame.yaw)))[b]
                                                 - obj_along)
    if lateral:
        per_object[idx, 2], per_object[idx, 3] = lat, across                  # offset; velocity across
    out = np.zeros((B * n_slots, n_feats), np.float32)
    np.copyto(out, per_object[rows], where=found[:, None])
    return out.reshape(B, n_slots, n_feats), found.reshape(B, n_slots)


def _neighbours_one(chain: LaneChain, o: np.ndarray, frame: EgoFrame, ego_length: float, speed: float,
                    align_cos: float, lateral: bool, lookahead_s: float) -> tuple[np.ndarray, np.ndarray]:
    """``neighbours`` of one sample, o (P, Fo) its present objects in slot order, on Python floats object by object:
    ``_place_on_chain``'s and ``_slots``' sums, products and comparisons in the same order (a few objects cost less
    this way than ~70 numpy calls), the nearest chain point and the cosines and sines through numpy as there."""
    yaw = float(frame.yaw[0])
    s, lat, w, hd = _place_one(chain, o[:, 0], o[:, 1], yaw)
    angles = np.array([*hd, wrap_one(float(chain.heading[0, chain.j0]) - yaw)])   # + the lane's way at the ego
    lx, ly = np.cos(angles).tolist(), np.sin(angles[:-1]).tolist()
    ego_along = speed * lx.pop()
    n_feats = 4 if lateral else 2
    best: list[tuple | None] = [None] * len(NEIGHBOUR_SLOTS)      # per slot: (|s|, features) of its nearest
    for si, di, wi, xi, yi, (_, _, rvx, rvy, c, sn, length) in zip(s, lat, w, lx, ly, o[:, :7].tolist(), strict=True):
        vx = rvx + speed
        across = -vx * yi + rvy * xi
        dist = abs(di)
        if not (dist <= 1.5 * wi and c * xi + sn * yi > align_cos):
            continue
        half = 0.5 * wi
        in_ego = dist <= half or (lookahead_s > 0 and abs(di + lookahead_s * across) <= half)
        behind = si <= 0.0
        slot = _SLOT_LIST[in_ego * 2 + (di > 0)] + behind
        if best[slot] is not None and not abs(si) < best[slot][0]:     # the first of equals (lowest slot k)
            continue
        feats = [(-si if behind else si) - 0.5 * (ego_length + length),
                 (1.0 - 2.0 * behind) * (ego_along - (vx * xi + (rvy + 0.0) * yi))]
        if lateral:
            feats += [di, across]
        best[slot] = (abs(si), feats)
    flat = []
    for b in best:
        flat += b[1] if b is not None else [0.0] * n_feats
    return (np.array(flat, np.float32).reshape(1, len(best), n_feats),
            np.array([b is not None for b in best]).reshape(1, len(best)))


def _place_one(chain: LaneChain, x: np.ndarray, y: np.ndarray, yaw: float
               ) -> tuple[list[float], list[float], list[float], list[float]]:
    """``_place_on_chain`` of points (x, y) (P,) on a one-sample chain, point by point on Python floats: s, d, the
    width and the lane direction's angle (ego frame of ``yaw``; its cosine and sine are the caller's) as lists. The
    chain's segments are numpy rows as there; for finite points each clamp is ``np.maximum`` / ``np.minimum``'s
    (``t if t > lo else lo``: the second of equals, -0.0 or 0.0 as numpy gives it; a bound of -inf / inf keeps t),
    the squares are products as numpy's, and one candidate segment (the nearest point at a chain end) is itself."""
    cx, cy = chain.x[0], chain.y[0]                                             # (J,)
    S = len(cx) - 1
    dx, dy = cx[1:] - cx[:-1], cy[1:] - cy[:-1]
    seg_len = np.maximum(np.hypot(dx, dy), 1e-9)                              # (S,)
    ux, uy, length = (dx / seg_len).tolist(), (dy / seg_len).tolist(), seg_len.tolist()
    cx, cy, heading, width = cx.tolist(), cy.tolist(), chain.heading[0].tolist(), chain.width[0].tolist()
    offsets = chain.offsets.tolist()
    near = _nearest_point(x, y, chain.x, chain.y, np.zeros(len(x), np.int64)).tolist()
    s, lat, w, hd = [], [], [], []
    for px, py, n in zip(x.tolist(), y.tolist(), near, strict=True):
        # of the segments ending (g) and starting (n) at the nearest point, the nearer; the end segments extended
        g = n - 1 if n > 0 else 0
        rx, ry, sx, sy = px - cx[g], py - cy[g], ux[g], uy[g]
        t = rx * sx + ry * sy
        if g > 0:
            t = t if t > 0.0 else 0.0
        if g < S - 1:
            t = t if t < length[g] else length[g]
        if 0 < n < S:
            rx1, ry1, sx1, sy1 = px - cx[n], py - cy[n], ux[n], uy[n]
            t1 = rx1 * sx1 + ry1 * sy1
            t1 = t1 if t1 > 0.0 else 0.0
            if n < S - 1:
                t1 = t1 if t1 < length[n] else length[n]
            ex, ey, ex1, ey1 = rx - t * sx, ry - t * sy, rx1 - t1 * sx1, ry1 - t1 * sy1
            if ex1 * ex1 + ey1 * ey1 < ex * ex + ey * ey:                     # ties: the first
                g, t, rx, ry, sx, sy = n, t1, rx1, ry1, sx1, sy1
        s.append(offsets[g] + t)
        lat.append(sx * ry - sy * rx)
        w.append(width[g])
        f = t / length[g]
        f = f if f > 0.0 else 0.0
        f = f if f < 1.0 else 1.0
        h0 = wrap_one(heading[g] - yaw)             # the lane's way at both ends of the segment, ego frame
        hd.append(h0 + f * wrap_one(wrap_one(heading[g + 1] - yaw) - h0))
    return s, lat, w, hd


def _nearest_point(x: np.ndarray, y: np.ndarray, cx: np.ndarray, cy: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Index j (P,) of the first nearest of the points (cx[b], cy[b]) (rows of (B, J)) to each point
    (x, y) (P,): ``np.argmin((x - cx[b]) ** 2 + (y - cy[b]) ** 2, axis=1)``, that formula itself up to
    ``_DENSE_PAIRS`` pairs; beyond, testing only the points whose x lies within the distance to the
    nearest-in-x point (a point farther in x alone is farther), found by searching each row sorted by x."""
    B, J = cx.shape
    if len(x) * J <= _DENSE_PAIRS:      # one sample: its one row broadcast
        cb, yb = (cx, cy) if B == 1 else (cx[b], cy[b])
        d2, ey = x[:, None] - cb, y[:, None] - yb                               # that formula, in place
        d2 *= d2
        ey *= ey
        d2 += ey
        return d2.argmin(axis=1)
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
