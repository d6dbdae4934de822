"""Reactive agents for log replay: each follows its logged path with IDM that sees the ego (nuPlan's IDMAgents).

An agent's path is the polyline of its logged box centres, one point per frame of the scene
(frames before it appears / after it leaves repeat its first / last point, so point f is where
the log had it at frame f and the arc length at a frame is a table look-up). Along that path the
agent keeps only an arc length ``s`` and a speed ``v``; its box is placed at ``s`` with the logged
yaw interpolated there, so an agent that is never held up drives its logged path, lane changes
included.

Longitudinally it follows the Intelligent Driver Model, by default in its IDM+ form (Schakel et al. 2010),

    IDM:  a = a_max [1 - (v / v0)^delta - (s* / gap)^2]
    IDM+: a = a_max min(1 - (v / v0)^delta, 1 - (s* / gap)^2),   s* = s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a_max b)))

IDM+ keeps ``v0`` behind a leader farther than ``s*``; plain IDM settles below it behind any leader
(at twice ``s*``, 7 % below), so a platoon of IDM agents drops back from its log and a logged ego
behind it rear-ends it (the README's log-replay figures). ``v0`` is the speed the log had at the
agent's current point of its path (so free driving reproduces the logged speed profile, braking
included) and the leader the nearest object (the
ego or another agent) whose centre lies on the path ahead: within ``step_m``/2 along and half
the two widths across of one of the path points sampled every ``step_m`` up to ``lookahead_m``
(nothing is seen past the path's end). ``gap`` is bumper to bumper along the path, ``v_lead``
the leader's speed along it. Objects behind are not seen (an agent hit from behind does not
react). The acceleration is clipped to [-max_decel, a_max] and the speed to >= 0.

Lane changes may yield (MOBIL's safety criterion, Kesting, Treiber and Helbing 2007; ``yield_lane_changes``,
off by default: on the demo's SUMO test scenes it added more crashes than it removed).
An agent held up is elsewhere than in its log, yet its path still changes lanes where the log
did, into a lane whose objects the leader search cannot see while they are beside or behind the
point where the path enters it. So every step each agent whose path ahead moves sideways by at
least half a lane width within ``lookahead_m`` (a logged lane change) checks the objects beside
it:

- Lateral positions come from the road: the path's lateral coordinate ``lam`` (m, left positive)
  is its motion across the direction of the lane under it, summed from its first point, so it
  grows by a lane width over a lane change and not at all where lanes join or the lane count
  changes. An object is projected onto the nearest of the agent's path points sampled every
  ``step_m`` from ``lookahead_m`` behind to ``lookahead_m`` ahead (it must lie within ``step_m``/2
  along of one, driving the same way): it sits at arc ``s_o`` of the path and lateral ``lam_o``
  (that point's ``lam`` plus its offset across the path).
- It is a merge conflict when its box does not overlap the agent's laterally now
  (``|lam_o - lam(s)|`` >= half the two widths: not in the agent's lane) but does at a path point
  ahead (the first such is the merge point ``s_m``, the start of that point's ``step_m`` bin) and
  it is still behind that point (``s_o < s_m``; objects past it lie on the path and are leaders).
- Both are moved on at constant speed to when the agent, at its present speed (at least
  ``min_desired_speed``), reaches ``s_m``. The object is then the new leader (ahead) or the new
  follower (behind). Entering is unsafe when the bumper gap is below ``min_gap`` or the one
  behind, driving at its desired speed, would have to brake harder than ``safe_decel``
  (MOBIL's b_safe) by this IDM.
- An agent with an unsafe conflict yields: the merge point becomes a standing leader
  (gap ``s_m - s``, centre to that point) and the agent takes the stronger of its braking for it
  and for its leader. It waits until the gap is safe, then follows its path, merging behind the
  object. A path is a fixed polyline, so the agent cannot stay in its lane beyond the merge point
  or pick a later gap elsewhere: yielding only slows it down (to a standstill at worst) before the
  lateral move; a lane change already begun (boxes overlapping laterally) is not undone.

An agent enters at its first logged frame at its logged state and leaves once its log ended and
it reached its path's end (an agent held up drives on past its logged end time until then; one
at its path's end before that stands still there).

Everything is vectorised over agents and objects: the (agent, object) pairs close enough to meet
are tested against the agent's K path samples in (pairs, K) arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivebet.config import require
from drivebet.road import RoadGeometry
from drivebet.road_search import run_starts

IDM_MODELS = ("idm", "idm+")
_SPAN = 1e7   # m: longer than any path, so (agent, arc) search keys of different agents never mix
# test only the (agent, object) pairs whose object lies in the box around the agent's path samples (``_leaders``);
# False tests them all: the same leaders, ~2x slower (the reference of tests/test_replay.py)
LEADER_BOX = True


@dataclass
class IDMConfig:
    """IDM parameters of the reactive agents (``replay.idm``)."""

    model: str = "idm+"             # "idm": a_max [1 - (v/v0)^delta - (s*/gap)^2]; "idm+": a_max min(1 - (v/v0)^delta, 1 - (s*/gap)^2)
    max_accel: float = 1.5          # m/s^2, a_max
    comfort_decel: float = 3.0      # m/s^2, b
    max_decel: float = 8.0          # m/s^2, the hardest braking an agent can do
    headway_s: float = 1.0          # s, T (SUMO's drivers keep ~1 s: 1.5 s makes agents drop back from their logs)
    min_gap: float = 2.0            # m, s0 (bumper to bumper, standing)
    delta: float = 4.0              # free-road exponent
    min_desired_speed: float = 1.0  # m/s, floor of v0 where the log stood still
    lookahead_m: float = 120.0      # m of path searched for a leader (and ahead and behind for a lane change's conflicts)
    step_m: float = 2.0             # m between the path points searched
    yield_lane_changes: bool = False  # MOBIL safety check before a logged lane change (False: change as logged,
    #                                   blind; on, the demo's SUMO replay got more crashes, not fewer: configs/replay.yaml)
    safe_decel: float = 4.0         # m/s^2, MOBIL's b_safe: the hardest braking a lane change may force on anyone

    def __post_init__(self) -> None:
        for name in ("max_accel", "comfort_decel", "max_decel", "headway_s", "delta", "min_desired_speed",
                     "lookahead_m", "step_m", "safe_decel"):
            require(getattr(self, name) > 0, f"replay.idm.{name}", "must be > 0")
        require(self.model in IDM_MODELS, "replay.idm.model", f"must be one of {list(IDM_MODELS)}")
        require(self.min_gap >= 0, "replay.idm.min_gap", "must be >= 0")
        require(self.step_m <= self.lookahead_m, "replay.idm.step_m", "must be <= lookahead_m")
        require(isinstance(self.yield_lane_changes, bool), "replay.idm.yield_lane_changes", "must be true or false")


def _filled(values: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(F, N, C) values with each column's invalid frames replaced by its nearest valid frame
    (the last one before, else the first one after); columns never valid become zeros."""
    F = len(valid)
    frames = np.arange(F)[:, None]
    before = np.maximum.accumulate(np.where(valid, frames, -1), axis=0)
    after = np.minimum.accumulate(np.where(valid, frames, F)[::-1], axis=0)[::-1]
    src = np.where(before >= 0, before, np.minimum(after, F - 1))                  # (F, N)
    return np.take_along_axis(values, src[..., None], axis=0) * valid.any(axis=0)[None, :, None]


def path_lateral(xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray, road: RoadGeometry) -> np.ndarray:
    """(F, N, 2) lateral coordinate ``lam`` (m, left positive) and lane width (m) at every point of the
    paths xy (F, N, 2), yaw (F, N) (``_filled``: every frame holds a point), over the points ``valid``
    (F, N) found on the road (``RoadGeometry.lane_of``) and carried to the others.

    ``lam`` is the path's motion across the direction of the lane under it summed from frame 0, so
    it changes by a lane width over a lane change and by nothing where lanes join or lanes are added;
    only differences along one path mean anything.
    """
    lane = np.zeros(valid.shape + (2,))                                          # heading, width
    if valid.any():
        p = road.lane_of(xy[valid], yaw[valid])
        lane[valid] = np.column_stack([p["heading"], p["width"]])
    lane = _filled(lane, valid)
    d = np.diff(xy, axis=0)                                                      # (F-1, N, 2)
    h = lane[:-1, :, 0]
    across = np.cos(h) * d[..., 1] - np.sin(h) * d[..., 0]
    lam = np.concatenate([np.zeros((1, valid.shape[1])), np.cumsum(across, axis=0)])
    return np.stack([lam, lane[..., 1]], axis=-1)


class IDMAgents:
    """The reactive agents of one replayed scene.

    state (F, N, 8) the scene's dense logged states (``data_tools.build.scene.STATE_COLUMNS``: x, y,
    yaw, speed, vx, vy, length, width), valid (F, N) presence, ``frame`` the anchor frame;
    ``exclude`` (N,) bool: columns that never take part (the replayed ego's own); ``road`` the
    scene's road geometry, which lane changes yield by (without one, or with ``yield_lane_changes``
    off, they follow their logged paths blind).
    """

    def __init__(self, state: np.ndarray, valid: np.ndarray, frame: int, cfg: IDMConfig,
                 exclude: np.ndarray, road: RoadGeometry | None = None) -> None:
        F, N = valid.shape
        self.cfg = cfg
        filled = _filled(state[..., [0, 1, 2, 3, 6, 7]], valid)                   # x, y, yaw, speed, length, width
        yaw = np.unwrap(filled[..., 2], axis=0)
        xy = filled[..., :2]
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=2)                         # (F-1, N)
        arc = np.concatenate([np.zeros((1, N)), np.cumsum(seg, axis=0)])          # (F, N) arc length at each frame
        self.arc = arc
        # flat path tables, agent-major: point p of agent n at n * F + p
        self._xy = xy.transpose(1, 0, 2).reshape(-1, 2)
        self._yaw = yaw.T.reshape(-1)
        self._speed = filled[..., 3].T.reshape(-1)
        self._key = (np.arange(N)[:, None] * _SPAN + arc.T).reshape(-1)
        self._F = F
        self.length = arc[-1]                                                       # (N,) path lengths
        self.size = filled[frame, :, 4:6].copy()                                    # (N, 2) length, width (nearest logged)
        present = valid & ~exclude[None, :]
        self.first = np.where(present.any(axis=0), np.argmax(present, axis=0), F)   # (N,) first frame (F: never)
        self.last = np.where(present.any(axis=0), F - 1 - np.argmax(present[::-1], axis=0), -1)
        self._lane: np.ndarray | None = None                                        # flat (lam, lane width) table
        if cfg.yield_lane_changes and road is not None:
            self._lane = path_lateral(xy, yaw, present, road).transpose(1, 0, 2).reshape(-1, 2)
        self.s = arc[frame].copy()
        self.v = np.where(valid[frame], state[frame, :, 3], 0.0)
        self.frame = frame
        self.active = self._active()
        self._boxes: np.ndarray | None = None

    def _active(self) -> np.ndarray:
        """(N,) bool: the agents on the road at ``frame``."""
        return ((self.frame >= self.first) & ((self.frame <= self.last) | (self.s < self.length - 1e-6)))

    def _locate(self, agent: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Flat table row ``j`` and fraction ``frac`` towards row ``j + 1`` of arc lengths ``s`` of the paths
        of ``agent`` (both flattened, same length)."""
        agent, s = agent.reshape(-1), s.reshape(-1)
        lo = agent * self._F
        j = np.clip(np.searchsorted(self._key, agent * _SPAN + s, side="right") - 1, lo, lo + self._F - 2)
        seg = self._key[j + 1] - self._key[j]
        frac = np.where(seg > 0, (agent * _SPAN + s - self._key[j]) / np.where(seg > 0, seg, 1.0), 0.0)
        return j, np.clip(frac, 0.0, 1.0)

    def _at(self, agent: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Points at arc lengths ``s`` of the paths of ``agent`` (same shape): xy (..., 2), yaw, logged
        speed there, and whether ``s`` lies on the path (not past its end)."""
        shape = s.shape
        j, frac = self._locate(agent, s)
        xy = self._xy[j] + frac[:, None] * (self._xy[j + 1] - self._xy[j])
        yaw = self._yaw[j] + frac * (self._yaw[j + 1] - self._yaw[j])
        speed = self._speed[j] + frac * (self._speed[j + 1] - self._speed[j])
        on = s.reshape(-1) <= self.length[agent.reshape(-1)] + 1e-6
        return xy.reshape(shape + (2,)), yaw.reshape(shape), speed.reshape(shape), on.reshape(shape)

    def _lane_at(self, agent: np.ndarray, s: np.ndarray) -> np.ndarray:
        """(..., 2) the lateral coordinate and lane width (``path_lateral``) at arc lengths ``s`` of the paths
        of ``agent`` (same shape)."""
        j, frac = self._locate(agent, s)
        return (self._lane[j] + frac[:, None] * (self._lane[j + 1] - self._lane[j])).reshape(s.shape + (2,))

    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """Every agent's box now: ((N, 7) x, y, yaw, vx, vy, length, width, (N,) active); placed once per step."""
        if self._boxes is None:
            xy, yaw, _, _ = self._at(np.arange(len(self.s)), self.s)
            self._boxes = np.column_stack([xy, yaw, self.v * np.cos(yaw), self.v * np.sin(yaw), self.size])
        return self._boxes.copy(), self.active.copy()

    def _interaction(self, v: np.ndarray, v_lead: np.ndarray, gap: np.ndarray) -> np.ndarray:
        """IDM's interaction term (s* / gap)^2 at speed ``v`` behind a leader at ``v_lead`` ``gap`` m
        ahead (bumper to bumper; 0 for an infinite gap, gaps below 0.1 m count as 0.1 m)."""
        cfg = self.cfg
        s_star = cfg.min_gap + np.maximum(0.0, v * cfg.headway_s
                                          + v * (v - v_lead) / (2.0 * np.sqrt(cfg.max_accel * cfg.comfort_decel)))
        return (s_star / np.maximum(gap, 0.1)) ** 2

    def _braking(self, v: np.ndarray, v_lead: np.ndarray, gap: np.ndarray) -> np.ndarray:
        """IDM acceleration (m/s^2, <= 0) of a vehicle at its desired speed ``v`` behind a leader at
        ``v_lead`` ``gap`` m ahead: what the MOBIL safety criterion compares with -``safe_decel``."""
        interaction = self._interaction(v, v_lead, gap)
        return self.cfg.max_accel * (np.minimum(0.0, 1.0 - interaction) if self.cfg.model == "idm+" else -interaction)

    def accelerations(self, extra: np.ndarray, extra_speed: np.ndarray) -> np.ndarray:
        """(N,) IDM acceleration of every agent, m/s^2 (0 for those not on the road), each seeing the other
        agents on the road and the ``extra`` (E, 7) boxes (as ``boxes``: the ego) moving at ``extra_speed``
        (E,) m/s.

        Only (agent, object) pairs whose centres lie within ``lookahead_m`` (plus half their lengths) are
        tested against the agent's path samples: (pairs, K) arrays. An agent yielding before a lane change
        (``_merge_stops``) brakes for its merge point too: the larger of the two interaction terms counts.
        """
        cfg = self.cfg
        accel = np.zeros(len(self.s))
        act = np.flatnonzero(self.active)
        if not len(act):
            return accel
        boxes, _ = self.boxes()
        objects = np.vstack([boxes[act], extra])                                            # (M, 7)
        speeds = np.concatenate([self.v[act], extra_speed])
        owner = np.concatenate([act, np.full(len(extra), -1)])                              # agent of each object
        size = self.size[act]                                                               # (n, 2)
        d = np.hypot(objects[None, :, 0] - boxes[act, None, 0], objects[None, :, 1] - boxes[act, None, 1])
        reach = cfg.lookahead_m + 0.5 * (size[:, 0:1] + objects[None, :, 5])
        a, o = np.nonzero((d <= reach) & (owner[None, :] != act[:, None]))                 # (P,) candidate pairs
        offsets = (np.arange(round(cfg.lookahead_m / cfg.step_m)) + 0.5) * cfg.step_m       # (K,)
        p, h, _, on = self._at(np.repeat(act[:, None], len(offsets), axis=1),
                               self.s[act, None] + offsets[None, :])                        # (n, K, 2), (n, K)
        gap, v_lead = self._leaders(act, objects, speeds, a, o, offsets, p, h, on)
        _, _, logged, _ = self._at(act, self.s[act])
        v0 = np.maximum(logged, cfg.min_desired_speed)
        v = self.v[act]
        interaction = self._interaction(v, v_lead, gap)
        if self._lane is not None:
            stop = self._merge_stops(act, objects, speeds, a, o, offsets, on)
            interaction = np.maximum(interaction, self._interaction(v, np.zeros(len(act)), stop))
        free = 1.0 - (v / v0) ** cfg.delta
        raw = np.minimum(free, 1.0 - interaction) if cfg.model == "idm+" else free - interaction
        accel[act] = np.clip(cfg.max_accel * raw, -cfg.max_decel, cfg.max_accel)
        return accel

    def _leaders(self, act: np.ndarray, objects: np.ndarray, speeds: np.ndarray, a: np.ndarray, o: np.ndarray,
                 offsets: np.ndarray, p: np.ndarray, h: np.ndarray, on: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) bumper gap to and speed along the path of each active agent's leader (inf and 0: none) among the
        candidate pairs ``a`` (into ``act``), ``o`` (into ``objects`` (M, 7), moving at ``speeds``), seen at the
        path samples ``p`` (n, K, 2) with headings ``h`` (n, K) and ``on`` (n, K) the samples on the path.

        A pair whose object lies outside the box around the agent's samples on the path, grown by what the
        search allows (half a step along plus half the two widths across, 1 mm to spare), cannot be seen at any
        sample, so only the others are tested: the leaders, and the order among ties, of testing them all."""
        cfg = self.cfg
        size = self.size[act]
        if LEADER_BOX:
            lo = np.where(on[..., None], p, np.inf).min(axis=1)                            # (n, 2); an agent with
            hi = np.where(on[..., None], p, -np.inf).max(axis=1)                           # no sample on: empty
            grow = 0.5 * cfg.step_m + 0.5 * (size[a, 1] + objects[o, 6]) + 1e-3
            inside = np.all((objects[o, :2] >= lo[a] - grow[:, None]) & (objects[o, :2] <= hi[a] + grow[:, None]),
                            axis=1)
            a, o = a[inside], o[inside]
        c, sn = np.cos(h[a]), np.sin(h[a])                                                  # (P, K)
        dx = objects[o, 0, None] - p[a, :, 0]
        dy = objects[o, 1, None] - p[a, :, 1]
        u = c * dx + sn * dy                                                                # along the path there
        w = -sn * dx + c * dy                                                               # across it
        seen = (np.abs(u) <= 0.5 * cfg.step_m) & (np.abs(w) <= 0.5 * (size[a, 1] + objects[o, 6])[:, None]) & on[a]
        along = np.where(seen, offsets[None, :] + u, np.inf)
        k = np.argmin(along, axis=1)                                                        # nearest path sample hit
        pair = np.arange(len(a))
        gap_p = along[pair, k] - 0.5 * (size[a, 0] + objects[o, 5])                         # inf where unseen
        v_lead_p = speeds[o] * np.cos(objects[o, 2] - h[a, k])
        gap = np.full(len(act), np.inf)
        v_lead = np.zeros(len(act))
        if len(a):
            order = np.lexsort((gap_p, a))
            first = order[run_starts(a[order])]                                             # each agent's leader
            gap[a[first]], v_lead[a[first]] = gap_p[first], v_lead_p[first]
        return gap, v_lead

    def _merge_stops(self, act: np.ndarray, objects: np.ndarray, speeds: np.ndarray, a: np.ndarray, o: np.ndarray,
                     offsets: np.ndarray, on: np.ndarray) -> np.ndarray:
        """(n,) m from each active agent ``act`` (n,) to the merge point it yields at (inf: none), the
        module docstring's lane-change check over the candidate pairs ``a`` (into ``act``), ``o`` (into
        ``objects`` (M, 7), moving at ``speeds`` (M,)); ``offsets`` (K,) the path samples ahead, ``on``
        (n, K) those on the path."""
        cfg = self.cfg
        stop = np.full(len(act), np.inf)
        s, v, size = self.s[act], self.v[act], self.size[act]
        K = len(offsets)
        around = np.concatenate([-offsets[::-1], offsets])            # (2K,) lookahead_m behind to lookahead_m ahead
        arc = s[:, None] + around[None, :]
        agent = np.repeat(act[:, None], 2 * K, axis=1)
        lane_now = self._lane_at(act, s)                                                     # (n, 2) lam, lane width
        lam = self._lane_at(agent, arc)[..., 0]                                              # (n, 2K)
        moves = np.where(on, np.abs(lam[:, K:] - lane_now[:, 0:1]), 0.0).max(axis=1) >= 0.5 * lane_now[:, 1]
        sel = moves[a]
        a, o = a[sel], o[sel]
        if not len(a):
            return stop
        p, h, _, on_p = self._at(agent, arc)
        on_p &= arc >= 0.0
        c, sn = np.cos(h[a]), np.sin(h[a])
        dx = objects[o, 0, None] - p[a, :, 0]
        dy = objects[o, 1, None] - p[a, :, 1]
        u = c * dx + sn * dy
        w = -sn * dx + c * dy
        pair = np.arange(len(a))
        k = np.argmin(np.where(on_p[a], u * u + w * w, np.inf), axis=1)
        u, w = u[pair, k], w[pair, k]
        s_o = arc[a, k] + u                                                                  # the object's arc on the path
        lam_o = lam[a, k] + w
        heading = np.cos(objects[o, 2] - h[a, k])
        half_w = 0.5 * (size[a, 1] + objects[o, 6])
        # the first path sample ahead whose box overlaps the object's laterally: the merge point
        overlap = on[a] & (np.abs(lam[a, K:] - lam_o[:, None]) < half_w[:, None])         # (Q, K)
        s_m = s[a] + offsets[np.argmax(overlap, axis=1)] - 0.5 * cfg.step_m
        conflict = (on_p[a, k] & (np.abs(u) <= 0.5 * cfg.step_m) & (heading > 0.0) & overlap.any(axis=1)
                    & (np.abs(lam_o - lane_now[a, 0]) >= half_w) & (s_o < s_m))
        # both moved on at constant speed to when the agent reaches the merge point
        v_o = speeds[o] * heading
        ahead = s_o + v_o * (s_m - s[a]) / np.maximum(v[a], cfg.min_desired_speed) - s_m   # object - agent, centres
        gap = np.abs(ahead) - 0.5 * (size[a, 0] + objects[o, 5])
        brake = np.where(ahead >= 0.0, self._braking(v[a], v_o, gap), self._braking(v_o, v[a], gap))
        unsafe = conflict & ((gap < cfg.min_gap) | (brake < -cfg.safe_decel))
        np.minimum.at(stop, a[unsafe], (s_m - s[a])[unsafe])
        return stop

    def step(self, accel: np.ndarray, dt: float) -> None:
        """Move every active agent ``dt`` s along its path with ``accel`` (N,), then let agents enter / leave."""
        move = self.active
        self.s = np.where(move, np.minimum(self.s + self.v * dt, self.length), self.s)
        self.v = np.where(move, np.maximum(self.v + accel * dt, 0.0), self.v)
        self.v = np.where(self.s >= self.length - 1e-6, 0.0, self.v)
        self.frame += 1
        self._boxes = None
        entering = self.frame == self.first
        if entering.any():
            f = min(self.frame, self._F - 1)
            self.s = np.where(entering, self.arc[f], self.s)
            self.v = np.where(entering, self._speed.reshape(-1, self._F)[:, f], self.v)
        self.active = self._active()
