"""Top-down frames of a log-replay episode for ``--video`` (numpy + Pillow: a scene log has no simulator to render).

The view follows the ego: its centre sits at (``ego_at`` x width, height / 2) px, heading to the right,
``scale`` px per metre. Drawn back to front:

- the road: every lane of the log's road (``Road.lanes``: centre polyline, width) as an asphalt strip
  (centre line +- half its width), its boundaries light, its centre line dim;
- the ghost: the ego's logged track from the anchor to its end (light line) and the logged ego's box at
  this frame (outline), i.e. where the logged driver was;
- the other agents' oriented boxes: logged (blue: where the log has them at this frame, every agent of
  ``--mode non-reactive``), reactive (orange: an IDM agent more than ``REACTED_M`` m off its logged
  position, i.e. it left its log: it reacted to the ego or to other agents), the crash partner magenta on
  every frame;
- the plan being tracked (red) and the other proposals of sample-and-select (light blue), as the
  highway-env videos draw them (``eval.closed_loop.video``), then the ego box (green);
- a text line: scene, ego id and anchor frame, driver, t, speed, and CRASH / OFF-ROAD.

``ReplayRecorder`` is the harness's step callback: during the episode it only copies what it reads from
the world (it changes nothing, so the figures are those of the episode without a video); it draws the
frames afterwards (``frames``), when the crash partner is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from drivebet.config import require
from drivebet.road import box_corners
from drivebet.scenelog import Road
from eval.closed_loop.drivers import Decision
from eval.closed_loop.frames import ego_to_world
from eval.closed_loop.video import PLAN_COLOUR, PROPOSAL_COLOUR

BACKGROUND = (34, 52, 38)
ASPHALT = (92, 92, 96)
BOUNDARY = (225, 225, 225)
CENTRE = (140, 140, 146)
GHOST = (200, 230, 200)
EGO_COLOUR = (40, 210, 80)
LOGGED_COLOUR = (70, 130, 235)
REACTIVE_COLOUR = (245, 165, 30)
PARTNER_COLOUR = (255, 0, 255)
OUTLINE = (20, 20, 20)
REACTED_M = 2.0       # m off its logged position from which an IDM agent is drawn as reactive (it left its log)
# every colour drawn, then a grey ramp for the text's anti-aliased edges: the GIF's one palette (``write_gif``)
PALETTE = [BACKGROUND, ASPHALT, BOUNDARY, CENTRE, GHOST, EGO_COLOUR, LOGGED_COLOUR, REACTIVE_COLOUR, PARTNER_COLOUR,
           OUTLINE, tuple(int(c) for c in PLAN_COLOUR), tuple(int(c) for c in PROPOSAL_COLOUR),
           *((g, g, g) for g in range(0, 256, 17))]
LEGEND = (f"green ego | blue on its log | orange IDM agent > {REACTED_M:g} m off its log | magenta crash partner | "
          "red plan | light: logged ego track and box")


@dataclass
class ReplayVideoConfig:
    """The replay video's view (``replay.video``; frame rate and stride: the closed-loop config's ``video``)."""

    width: int = 800        # px
    height: int = 320       # px
    scale: float = 5.0      # px per m
    ego_at: float = 0.3     # the ego centre's column, as a fraction of the width (more road ahead than behind)
    hold_s: float = 1.5     # s the last frame (the crash) stays before the GIF loops

    def __post_init__(self) -> None:
        require(self.width >= 64 and self.height >= 64, "replay.video.width", "width and height must be >= 64")
        require(self.scale > 0, "replay.video.scale", "must be > 0")
        require(0.0 < self.ego_at < 1.0, "replay.video.ego_at", "must be in (0, 1)")
        require(self.hold_s >= 0, "replay.video.hold_s", "must be >= 0")


def offset_polyline(points: np.ndarray, offset: float) -> np.ndarray:
    """(P, 2) ``points`` moved ``offset`` m to the left of the direction of travel (vertex normals)."""
    d = np.diff(points, axis=0)
    d /= np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
    t = np.vstack([d[:1], d[:-1] + d[1:], d[-1:]])
    t /= np.maximum(np.hypot(t[:, 0], t[:, 1]), 1e-9)[:, None]
    return points + offset * np.column_stack([-t[:, 1], t[:, 0]])


class RoadLayer:
    """Every lane's centre line and both boundaries in one (3 x sum P, 2) world array, transformed in one
    operation per frame; of each lane only the stretch whose centre-line segments pass within view is drawn."""

    def __init__(self, road: Road) -> None:
        parts, self.spans, seg_start, seg_lane, half = [], [], [], [], []
        start = 0
        for lane in road.lanes:
            c = np.asarray(lane.centerline, dtype=np.float64).reshape(-1, 2)
            c = c[np.concatenate([[True], np.hypot(*np.diff(c, axis=0).T) > 1e-9])]
            if len(c) < 2:
                continue
            parts += [c, offset_polyline(c, 0.5 * lane.width), offset_polyline(c, -0.5 * lane.width)]
            seg_start += range(start, start + len(c) - 1)
            seg_lane += [len(self.spans)] * (len(c) - 1)
            half += [0.5 * float(lane.width)] * (len(c) - 1)
            self.spans.append((start, len(c)))
            start += 3 * len(c)
        self.points = np.vstack(parts) if parts else np.zeros((0, 2))
        first = np.array(seg_start, dtype=np.int64)
        self._a, self._d = self.points[first], self.points[first + 1] - self.points[first]
        self._len2 = np.maximum((self._d ** 2).sum(axis=1), 1e-12)
        self._seg_lane, self._seg_index = np.array(seg_lane, dtype=np.int64), first
        self._half = np.array(half)

    def _in_view(self, view: View) -> np.ndarray:
        """(S,) bool: centre-line segments passing within the view's radius (plus half their lane's width)."""
        p = view.pose[:2]
        t = np.clip(((p - self._a) * self._d).sum(axis=1) / self._len2, 0.0, 1.0)
        gap = np.hypot(*(self._a + t[:, None] * self._d - p).T)
        return gap < view.radius + self._half + 1.0

    def draw(self, draw: ImageDraw.ImageDraw, view: View) -> None:
        """Asphalt strips first, then every boundary and centre line, so a lane never hides a neighbour's
        line."""
        seen = self._in_view(view)
        px = view.pixels(self.points)
        lanes = []
        for k, (start, n) in enumerate(self.spans):
            segs = self._seg_index[seen & (self._seg_lane == k)] - start
            if not len(segs):
                continue
            lo, hi = int(segs[0]), int(segs[-1]) + 2                # the points of the first to the last segment
            c, left, right = (px[start + j * n + lo:start + j * n + hi] for j in range(3))
            lanes.append((c, left, right))
            draw.polygon(np.vstack([left, right[::-1]]).ravel().tolist(), fill=ASPHALT)
        for c, left, right in lanes:
            draw.line(c.ravel().tolist(), fill=CENTRE, width=1)
            draw.line(left.ravel().tolist(), fill=BOUNDARY, width=1)
            draw.line(right.ravel().tolist(), fill=BOUNDARY, width=1)


@dataclass
class View:
    """World -> pixel mapping of one frame: ``pose`` (3,) the ego's x, y, yaw at ``origin`` (2,) px, heading right."""

    pose: np.ndarray
    origin: np.ndarray
    scale: float
    radius: float           # m from the ego to the farthest image corner

    @classmethod
    def of(cls, pose: np.ndarray, cfg: ReplayVideoConfig) -> View:
        origin = np.array([cfg.ego_at * cfg.width, cfg.height / 2.0])
        far = np.hypot(max(origin[0], cfg.width - origin[0]), cfg.height / 2.0) / cfg.scale
        return cls(np.asarray(pose, dtype=np.float64), origin, cfg.scale, float(far))

    def pixels(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) world points -> (..., 2) float pixel (column, row): the ego frame, y up, scaled."""
        c, s = np.cos(self.pose[2]), np.sin(self.pose[2])
        d = np.asarray(xy, dtype=np.float64) - self.pose[:2]
        ahead, left = c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]
        return np.stack([self.origin[0] + self.scale * ahead, self.origin[1] - self.scale * left], axis=-1)


@dataclass
class Snapshot:
    """What one kept step of the episode showed, copied from the world right after the step."""

    t: float
    frame: int
    ego: np.ndarray            # (4,) x, y, yaw, speed
    boxes: np.ndarray          # (N, 7) the other agents, as ``World.agents`` rows
    columns: np.ndarray        # (N,) their dense scene columns
    reacted: np.ndarray        # (N,) bool: off their logged box of this frame by > REACTED_M
    plan: np.ndarray | None    # (P, 2) world polyline of the plan being tracked, from its anchor
    proposals: list[np.ndarray]
    crashed: bool
    off_road: bool


class ReplayRecorder:
    """``run_episode`` step callback of a ``ReplayWorld``: keeps every ``every``-th step (and the crash step)
    as a ``Snapshot``; ``frames`` draws them, labelled ``label`` (the driver)."""

    palette = PALETTE

    def __init__(self, label: str, every: int, cfg: ReplayVideoConfig) -> None:
        self.label, self.every, self.cfg = label, every, cfg
        self.hold_s = cfg.hold_s
        self._font = ImageFont.load_default()
        self._legend = Image.new("RGB", (cfg.width, 14), (0, 0, 0))
        ImageDraw.Draw(self._legend).text((4, 1), LEGEND, fill=(200, 200, 200), font=self._font)
        self.count = 0
        self.snapshots: list[Snapshot] = []
        self.partner: int | None = None     # dense column of the crash partner
        self._world = None

    def __call__(self, world, decision: Decision, anchor: np.ndarray | None, plan: np.ndarray | None) -> None:
        if self._world is None:
            self._world, self._road = world, RoadLayer(world.road)
            self._ghost = world.scene.dense.state[world.anchor:world.log_end + 1, world.ego_col, :2].astype(float)
        self.count += 1
        crash_now = world.crashed           # the harness ends the episode at its crash step: one call
        if crash_now:
            self.partner = self._partner_column(world)
        if (self.count - 1) % self.every and not crash_now:
            return
        self.snapshots.append(self._snapshot(world, decision, anchor, plan))

    @staticmethod
    def _partner_column(world) -> int | None:
        """The dense column of the agent the world reports as hit (its box is a copy of that row)."""
        partner, (boxes, _) = world.crash_partner(), world.agents()
        rows = np.flatnonzero(np.all(boxes == partner[None], axis=1)) if partner is not None else []
        return int(world.agent_columns()[rows[0]]) if len(rows) else None

    def _snapshot(self, world, decision: Decision, anchor: np.ndarray | None, plan: np.ndarray | None) -> Snapshot:
        dense, f = world.scene.dense, world.frame
        boxes, _ = world.agents()
        cols = world.agent_columns()
        off_log = np.hypot(*(boxes[:, :2] - dense.state[f, cols, :2]).T) > REACTED_M
        reacted = (world.mode == "reactive") & (~dense.valid[f, cols] | off_log)
        path, proposals = None, []
        if anchor is not None and plan is not None:
            path = np.vstack([anchor[None, :2], ego_to_world(plan, anchor)[:, :2]])
        if anchor is not None and decision.proposals is not None:
            proposals = [ego_to_world(p, anchor)[:, :2] for i, p in enumerate(decision.proposals)
                         if i != decision.chosen and np.isfinite(p).all()]
        ego = world.ego_state()
        return Snapshot(world.time, f, ego, boxes, cols, reacted, path, proposals, world.crashed,
                        not bool(world.geometry.on_road(ego[None, :2])[0]))

    @property
    def frames(self) -> list[np.ndarray]:
        """(H, W, 3) uint8 images, one per snapshot."""
        return [self.draw(s) for s in self.snapshots]

    def draw(self, s: Snapshot) -> np.ndarray:
        """One frame (see the module docstring for what is drawn, back to front)."""
        cfg, world = self.cfg, self._world
        image = Image.new("RGB", (cfg.width, cfg.height), BACKGROUND)
        d = ImageDraw.Draw(image)
        view = View.of(s.ego[:3], cfg)
        self._road.draw(d, view)
        d.line(_points(view.pixels(self._ghost)), fill=GHOST, width=1)
        if s.frame <= world.log_end:
            logged = world.scene.dense.state[s.frame, world.ego_col]
            _boxes(d, view, logged[None, [0, 1, 2, 6, 7]], [None], GHOST)
        near = np.hypot(*(s.boxes[:, :2] - s.ego[None, :2]).T) < view.radius + 20.0
        colours = [PARTNER_COLOUR if c == self.partner else REACTIVE_COLOUR if r else LOGGED_COLOUR
                   for c, r in zip(s.columns[near], s.reacted[near], strict=True)]
        _boxes(d, view, s.boxes[near][:, [0, 1, 2, 5, 6]], colours, OUTLINE)
        for p in s.proposals:
            d.line(_points(view.pixels(p)), fill=PALETTE[11], width=1)
        if s.plan is not None:
            d.line(_points(view.pixels(s.plan)), fill=PALETTE[10], width=2)
        size = world.ego_size()
        _boxes(d, view, np.array([[*s.ego[:3], *size]]), [EGO_COLOUR], OUTLINE)
        self._caption(d, s)
        image.paste(self._legend, (0, cfg.height - 14))
        return np.asarray(image)

    def _caption(self, d: ImageDraw.ImageDraw, s: Snapshot) -> None:
        """The text line at the top: where, who, when, how fast, what went wrong."""
        world = self._world
        ego_id = int(world.scene.dense.agent_ids[world.ego_col])
        text = (f"{world.scene.meta.scene_id}  ego {ego_id} @ frame {world.anchor}  {world.mode}  |  {self.label}"
                f"  |  t {s.t:4.1f} s  {s.ego[3]:4.1f} m/s" + ("  CRASH" if s.crashed else "")
                + ("  OFF-ROAD" if s.off_road else ""))
        d.rectangle((0, 0, self.cfg.width, 14), fill=(0, 0, 0))
        d.text((4, 1), text, fill=(255, 255, 255), font=self._font)


def _points(px: np.ndarray) -> list[float]:
    """(P, 2) pixels as the flat [c0, r0, c1, r1, ...] list Pillow draws from."""
    return np.asarray(px, dtype=np.float64).ravel().tolist()


def _boxes(d: ImageDraw.ImageDraw, view: View, boxes: np.ndarray, fills: list, outline) -> None:
    """Oriented boxes (M, 5) x, y, yaw, length, width: filled (None: outline only), a dark nose line at the front."""
    if not len(boxes):
        return
    x, y, yaw, length, width = boxes.T
    corners = view.pixels(box_corners(x, y, yaw, length, width))
    ahead = np.stack([np.cos(yaw), np.sin(yaw)], axis=-1)
    nose = view.pixels(np.stack([boxes[:, :2] + (0.2 * length)[:, None] * ahead,
                                 boxes[:, :2] + (0.5 * length)[:, None] * ahead], axis=1))
    for poly, n, fill in zip(corners, nose, fills, strict=True):
        d.polygon(_points(poly), fill=fill, outline=outline)
        if fill is not None:
            d.line(_points(n), fill=OUTLINE, width=2)
