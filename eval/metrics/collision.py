"""Ego-versus-agent collision at each waypoint, in the three rules of METRICS.md.

Shapes: B samples, T waypoints, A ground-truth agents. Boxes are (x, y, yaw, length, width)
with (x, y) the box centre, all in one frame (the ego frame at the anchor for open-loop
samples, the world frame for closed-loop use); metres and radians.

- **stp3** (the ST-P3 grid rule, the only one that may carry ST-P3's name): as
  ``PlanningMetric.evaluate_single_coll`` in ST-P3's ``stp3/metrics.py`` with agents as its
  label rasteriser draws them. The ego's cells are found ONCE, for an unrotated ego box
  ``offset`` m ahead of the origin (8 x 4 = 32 cells for the nuScenes ego at 0.5 m), and moved
  to each waypoint by truncating ``footprint cell + waypoint / cell`` to an integer
  (``astype(int32)``); cells that land outside the grid are clipped onto its border cells.
  Because the footprint index is added before truncating, the move is ``floor(x / cell)``
  cells, also for negative x or y. Agents: corners -> ``round((p - grid min) / cell)``
  (half to even), the polygon filled as ``cv2.fillPoly`` does (boundary included, see
  ``eval.metrics.fillpoly``). Direction-biased by the truncation and rounding, as published.
- **centre_in_box** (idealised, not ST-P3's): agents' boxes and an unrotated ego box placed
  ``offset`` metres ahead of each waypoint on the same grid; a cell belongs to a box when its
  centre lies inside the box (boundary included), for the ego and agents alike. We test only the
  few cells of each ego box that lie near an agent instead of drawing a full grid per sample:
  the answer is the same as rasterising, at a fraction of the memory.
- **exact** (our default): oriented ego box, heading from consecutive waypoint deltas,
  tested against oriented agent boxes by the separating-axis theorem (strict overlap:
  boxes that only touch do not collide).

Every rule first keeps only (sample, agent, waypoint) triples that can meet, then runs the
detailed test on those, so cost grows with close encounters, not with B * A * T.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivebet.road import box_corners
from eval.metrics.fillpoly import rows_hit, surely_filled

# nuScenes ego size the public code uses for every sample, m
NUSCENES_EGO_LENGTH = 4.084
NUSCENES_EGO_WIDTH = 1.85


@dataclass(frozen=True)
class Grid:
    """BEV occupancy grid in the ego frame: cell size and extent, m (x forward, y left)."""

    cell: float = 0.5
    x_min: float = -60.0
    x_max: float = 240.0
    y_min: float = -30.0
    y_max: float = 30.0

    @property
    def shape(self) -> tuple[int, int]:
        """(cells along x, cells along y)."""
        return round((self.x_max - self.x_min) / self.cell), round((self.y_max - self.y_min) / self.cell)


def headings_from_deltas(xy: np.ndarray, min_step: float = 1.0, initial: float = 0.0) -> np.ndarray:
    """Heading of each waypoint from the step that reaches it, rad: xy (B, T, 2) -> (B, T).

    The first step starts at the origin (the ego at the anchor, heading ``initial``). Where a
    step is shorter than ``min_step`` metres its direction is noise, so the previous heading
    is kept (forward fill, vectorised).
    """
    xy = np.asarray(xy, dtype=np.float64)
    prev = np.concatenate([np.zeros_like(xy[:, :1]), xy[:, :-1]], axis=1)
    step = xy - prev
    raw = np.arctan2(step[..., 1], step[..., 0])
    ok = np.hypot(step[..., 0], step[..., 1]) >= min_step
    t = xy.shape[1]
    last = np.maximum.accumulate(np.where(ok, np.arange(t), -1), axis=1)
    filled = np.take_along_axis(raw, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, filled, initial)


def _near_pairs(centre: np.ndarray, radius: np.ndarray, boxes: np.ndarray, boxes_mask: np.ndarray,
                valid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(b, a, t) indices of valid agent boxes whose bounding circle meets the ego's.

    centre (B, T, 2), radius (B,) bounding radius of the ego shape, boxes (B, A, T, 5).
    The one pass over all B * A * T triples is a longitudinal cut against the largest
    possible reach (most agents are far ahead or behind); the circle test runs on the rest.
    """
    centre = centre.astype(boxes.dtype, copy=False)
    dx = boxes[..., 0] - centre[:, None, :, 0]                        # (B, A, T)
    reach_max = radius.max(initial=0.0) + 0.5 * (boxes[..., 3].max(initial=0.0) + boxes[..., 4].max(initial=0.0))
    cand = (np.abs(dx) <= reach_max) & boxes_mask
    if valid is not None:
        cand &= valid[:, None, :]
    flat = np.flatnonzero(cand)
    b, a, k = np.unravel_index(flat, cand.shape)
    box = boxes[b, a, k]
    ddx = dx.ravel()[flat].astype(np.float64)
    ddy = box[:, 1].astype(np.float64) - centre[b, k, 1]
    reach = radius[b] + 0.5 * np.hypot(box[:, 3], box[:, 4])
    keep = ddx * ddx + ddy * ddy <= reach * reach
    return b[keep], a[keep], k[keep]


def _aabb_half(box: np.ndarray) -> np.ndarray:
    """(M, 5) oriented boxes -> (M, 2) half extents of their axis-aligned bounding boxes."""
    c, s = np.abs(np.cos(box[:, 2])), np.abs(np.sin(box[:, 2]))
    return 0.5 * np.stack([box[:, 3] * c + box[:, 4] * s, box[:, 3] * s + box[:, 4] * c], axis=1)


def _ego_sizes(ego_size: np.ndarray | tuple[float, float], n: int) -> np.ndarray:
    """(B, 2) length, width from a per-sample array or one (length, width) pair."""
    return np.broadcast_to(np.asarray(ego_size, dtype=np.float64), (n, 2))


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test of oriented boxes: a (M, 5), b (M, 5) -> (M,) True where they overlap.

    Strict: boxes that only touch along an edge do not overlap.
    """
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    ca, sa, cb, sb = np.cos(a[:, 2]), np.sin(a[:, 2]), np.cos(b[:, 2]), np.sin(b[:, 2])
    dx, dy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
    overlap = np.ones(len(a), dtype=bool)
    # the four candidate separating axes: each box's length and width directions
    for nx, ny in ((ca, sa), (-sa, ca), (cb, sb), (-sb, cb)):
        ra = 0.5 * (a[:, 3] * np.abs(ca * nx + sa * ny) + a[:, 4] * np.abs(-sa * nx + ca * ny))
        rb = 0.5 * (b[:, 3] * np.abs(cb * nx + sb * ny) + b[:, 4] * np.abs(-sb * nx + cb * ny))
        overlap &= np.abs(dx * nx + dy * ny) < ra + rb
    return overlap


def collisions_exact(ego_xy: np.ndarray, ego_yaw: np.ndarray, ego_size: np.ndarray | tuple[float, float],
                     boxes: np.ndarray, boxes_mask: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Exact mode: oriented ego box vs oriented agent boxes at the same waypoint time.

    ego_xy (B, T, 2) box centres, ego_yaw (B, T) rad, ego_size (B, 2) or (2,) length, width;
    boxes (B, A, T, 5), boxes_mask (B, A, T); valid (B, T) restricts which waypoints are
    tested. Returns (B, T) bool: the ego box overlaps at least one agent box.
    """
    n, t = ego_xy.shape[:2]
    size = _ego_sizes(ego_size, n)
    b, a, k = _near_pairs(ego_xy, 0.5 * np.hypot(size[:, 0], size[:, 1]), boxes, boxes_mask, valid)
    ego = np.column_stack([ego_xy[b, k, 0], ego_xy[b, k, 1], ego_yaw[b, k], size[b, 0], size[b, 1]])
    hit = boxes_overlap(ego, boxes[b, a, k])
    out = np.zeros((n, t), dtype=bool)
    out[b[hit], k[hit]] = True
    return out


def collisions_centre_in_box(ego_xy: np.ndarray, boxes: np.ndarray, boxes_mask: np.ndarray, grid: Grid = Grid(),
                             ego_size: np.ndarray | tuple[float, float] = (NUSCENES_EGO_LENGTH, NUSCENES_EGO_WIDTH),
                             offset: float = 0.5, valid: np.ndarray | None = None) -> np.ndarray:
    """Centre-in-box grid rule (idealised, not ST-P3's): unrotated ego box ``offset`` m ahead of the waypoint.

    ego_xy (B, T, 2) waypoints in the grid's frame, boxes (B, A, T, 5), boxes_mask (B, A, T),
    ego_size (2,) or (B, 2) length, width (default the nuScenes ego). A waypoint collides if a
    grid cell whose centre lies inside the ego box also has its centre inside an agent box;
    cells outside the grid extent are neither occupied nor part of the ego box.
    Returns (B, T) bool.
    """
    n, t = ego_xy.shape[:2]
    size = _ego_sizes(ego_size, n)
    centre = np.asarray(ego_xy, dtype=np.float64) + np.array([offset, 0.0])
    b, a, k = _near_pairs(centre, 0.5 * np.hypot(size[:, 0], size[:, 1]), boxes, boxes_mask, valid)
    box = boxes[b, a, k].astype(np.float64)                           # (M, 5)
    half = 0.5 * size[b]                                              # (M, 2) unrotated ego box
    c = centre[b, k]                                                  # (M, 2)
    # second cut: the unrotated ego box must meet the agent's axis-aligned bounding box
    keep = (np.abs(box[:, :2] - c) <= half + _aabb_half(box)).all(axis=1)
    b, k, box, half, c = b[keep], k[keep], box[keep], half[keep], c[keep]
    out = np.zeros((n, t), dtype=bool)
    if len(b) == 0:
        return out
    lo_edge = np.array([grid.x_min, grid.y_min])
    # cells whose centre lo_edge + (i + 0.5) * cell lies in [c - half, c + half], clipped to the grid
    lo = np.ceil((c - half - lo_edge) / grid.cell - 0.5).astype(np.int64)
    hi = np.floor((c + half - lo_edge) / grid.cell - 0.5).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, np.array(grid.shape) - 1)
    span = np.floor(2.0 * size.max(axis=0) / grid.cell).astype(np.int64) + 1  # most cells per axis
    ii = lo[:, :1] + np.arange(span[0])                               # (M, nx) cell columns
    jj = lo[:, 1:] + np.arange(span[1])                               # (M, ny) cell rows
    # cell centres relative to the agent box, in its frame: the rotation is separable in i and j,
    # so u = U_i + V_j and v = P_i + Q_j. Cells past the ego box's last one get an infinite offset,
    # which makes u or v infinite or NaN (inf * 0), and both fail the inside test.
    dx = np.where(ii <= hi[:, :1], grid.x_min + (ii + 0.5) * grid.cell - box[:, :1], np.inf)
    dy = np.where(jj <= hi[:, 1:], grid.y_min + (jj + 0.5) * grid.cell - box[:, 1:2], np.inf)
    cos, sin = np.cos(box[:, 2:3]), np.sin(box[:, 2:3])
    with np.errstate(invalid="ignore"):
        u = (dx * cos)[:, :, None] + (dy * sin)[:, None, :]           # (M, nx, ny)
        v = (-dx * sin)[:, :, None] + (dy * cos)[:, None, :]
        inside = (np.abs(u) <= 0.5 * box[:, 3, None, None]) & (np.abs(v) <= 0.5 * box[:, 4, None, None])
    hit = inside.any(axis=(1, 2))
    out[b[hit], k[hit]] = True
    return out


def stp3_footprint(grid: Grid, ego_size: np.ndarray | tuple[float, float], offset: float) -> np.ndarray:
    """ST-P3's ego cells at the origin: (..., 4) int64 first row, last row, first column, last column.

    Rows index x (forward) and columns y (left), both from the grid's minimum. The cells are
    those ``skimage.draw.polygon`` returns for the unrotated ``ego_size`` (length, width; (2,) or
    (B, 2)) box centred ``offset`` m ahead of the origin, in ST-P3's index frame where cell i is
    centred at ``min + (i + 0.5) * cell``: i with lo <= i < hi (crossing-number test).
    """
    size = np.asarray(ego_size, dtype=np.float64)
    cell = float(np.float32(grid.cell))
    bx, by = (float(np.float32(m + grid.cell / 2.0)) for m in (grid.x_min, grid.y_min))
    half_l, half_w = 0.5 * size[..., 0], 0.5 * size[..., 1]
    edges = [(-half_l + offset - bx) / cell, (half_l + offset - bx) / cell, (-half_w - by) / cell, (half_w - by) / cell]
    lo_r, hi_r, lo_c, hi_c = (np.ceil(e).astype(np.int64) for e in edges)
    return np.stack([lo_r, hi_r - 1, lo_c, hi_c - 1], axis=-1)


def stp3_corner_cells(boxes: np.ndarray, grid: Grid) -> np.ndarray:
    """Agent boxes (..., 5) -> (..., 4, 2) int64 corners as ST-P3's label rasteriser rounds them.

    Each corner p becomes ``round((p - bev_start + cell / 2) / cell)`` (numpy's half-to-even
    round), ``bev_start = min + cell / 2``, and is returned as ``cv2.fillPoly`` takes it:
    (column, row) = (y index, x index).
    """
    corners = box_corners(*(boxes[..., i].astype(np.float64) for i in range(5)))    # (..., 4, 2) x, y
    cell, half = float(np.float32(grid.cell)), float(np.float32(grid.cell / 2.0))
    start = (float(np.float32(grid.y_min + grid.cell / 2.0)), float(np.float32(grid.x_min + grid.cell / 2.0)))
    return np.stack([np.rint((corners[..., 1 - i] - start[i] + half) / cell).astype(np.int64) for i in (0, 1)],
                    axis=-1)


def collisions_stp3(ego_xy: np.ndarray, boxes: np.ndarray, boxes_mask: np.ndarray, grid: Grid = Grid(),
                    ego_size: np.ndarray | tuple[float, float] = (NUSCENES_EGO_LENGTH, NUSCENES_EGO_WIDTH),
                    offset: float = 0.5, valid: np.ndarray | None = None) -> np.ndarray:
    """ST-P3 grid rule: the origin's ego footprint moved by truncation vs agents filled like cv2.fillPoly.

    ego_xy (B, T, 2) waypoints in the grid's frame (x forward, y left), boxes (B, A, T, 5),
    boxes_mask (B, A, T), ego_size (2,) or (B, 2) length, width of the footprint box (default the
    nuScenes ego), offset m ahead of the origin; valid (B, T) restricts which waypoints are
    tested. A waypoint collides if an agent's filled cells include a footprint cell. Footprint
    cells beyond the grid are clipped onto its border cells; agents are drawn only inside the
    grid. Returns (B, T) bool.
    """
    n, t = ego_xy.shape[:2]
    h, w = grid.shape
    foot = np.broadcast_to(stp3_footprint(grid, ego_size, offset), (n, 4))           # (B, 4)
    # ST-P3 divides float32 waypoints by the float32 cell size, adds the integer footprint
    # index (in float64) and truncates; the sum is >= 0 on the grid, so this is a floor there
    v = ego_xy.astype(np.float32) / np.float32(grid.cell)                          # (B, T, 2)

    def moved(index: np.ndarray, shift: np.ndarray, size: int) -> np.ndarray:
        return np.clip(np.trunc(index[:, None] + shift.astype(np.float64)), 0, size - 1).astype(np.int64)

    r_lo, r_hi = moved(foot[:, 0], v[..., 0], h), moved(foot[:, 1], v[..., 0], h)  # (B, T)
    c_lo, c_hi = moved(foot[:, 2], v[..., 1], w), moved(foot[:, 3], v[..., 1], w)
    out = np.zeros((n, t), dtype=bool)
    if boxes.shape[1] == 0:
        return out
    foot_cells = np.stack([r_lo, r_hi, c_lo, c_hi], axis=-1).reshape(n * t, 4)     # per waypoint
    wp, box = _boxes_near_footprints(boxes, boxes_mask, valid, grid, foot_cells)
    corners = stp3_corner_cells(box, grid)                                         # (M, 4, 2) col, row
    r0, r1, c0, c1 = foot_cells[wp].T
    # the fill lies inside the corners' bounding box
    lo = np.minimum(np.minimum(corners[:, 0], corners[:, 1]), np.minimum(corners[:, 2], corners[:, 3]))
    hi = np.maximum(np.maximum(corners[:, 0], corners[:, 1]), np.maximum(corners[:, 2], corners[:, 3]))
    keep = (lo[:, 1] <= r1) & (hi[:, 1] >= r0) & (lo[:, 0] <= c1) & (hi[:, 0] >= c0)
    wp, corners, r0, r1, c0, c1 = wp[keep], corners[keep], r0[keep], r1[keep], c0[keep], c1[keep]
    # most overlaps are deep: the footprint cell nearest the box centre lies strictly inside it
    centre = corners.sum(axis=1) // 4
    hit = surely_filled(corners, np.clip(centre[:, 0], c0, c1), np.clip(centre[:, 1], r0, r1))
    rest = np.flatnonzero(~hit)
    if len(rest):
        span = int((foot[:, 1] - foot[:, 0]).max()) + 1                          # footprint rows
        rows = np.minimum(r0[rest, None] + np.arange(span), r1[rest, None])        # (M', span)
        hit[rest] = rows_hit(corners[rest], rows, c0[rest], c1[rest], w, h).any(axis=1)
    out.ravel()[wp[hit]] = True
    return out


def _boxes_near_footprints(boxes: np.ndarray, boxes_mask: np.ndarray, valid: np.ndarray | None, grid: Grid,
                           foot_cells: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cheap cuts on box centres before any cell is filled: the (M,) waypoints b * T + k and (M, 5) boxes of the
    present (and ``valid``) agent boxes (B, A, T, 5) whose centre lies within the box's corner reach plus one cell
    of the footprint cells ``foot_cells`` (B * T, 4) row lo, row hi, col lo, col hi."""
    n, t = boxes.shape[0], boxes.shape[2]
    r_lo, r_hi, c_lo, c_hi = foot_cells.T
    reach = 0.5 * np.hypot(boxes[..., 3].max(initial=0.0), boxes[..., 4].max(initial=0.0)) + grid.cell
    mid = np.stack([grid.x_min + 0.5 * (r_lo + r_hi + 1) * grid.cell,
                    grid.y_min + 0.5 * (c_lo + c_hi + 1) * grid.cell], axis=-1)
    half = 0.5 * grid.cell * np.stack([r_hi - r_lo + 1, c_hi - c_lo + 1], axis=-1)
    dx = boxes[..., 0] - mid[:, 0].reshape(n, 1, t).astype(boxes.dtype)
    np.abs(dx, out=dx)
    cand = dx <= (half[:, 0] + reach).reshape(n, 1, t).astype(boxes.dtype)
    cand &= boxes_mask
    if valid is not None:
        cand &= valid[:, None, :]
    flat = np.flatnonzero(cand)
    a_t = boxes.shape[1] * t
    wp = flat // a_t * t + flat % t                                                # (M,) waypoint b * T + k
    box = boxes.reshape(-1, 5)[flat]                                               # (M, 5)
    own = 0.5 * np.hypot(box[:, 3], box[:, 4]) + grid.cell                         # this box's reach
    near = np.abs(box[:, :2] - mid[wp]) <= half[wp] + own[:, None]
    keep = near[:, 0] & near[:, 1]
    return wp[keep], box[keep]


def collision_rate(collide: np.ndarray, gt_collide: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per-waypoint collision rate, %: (B, T) plan collisions, GT-ego collisions, validity -> (T,).

    Waypoints where the ground-truth ego itself collides are not counted as collisions, but
    the denominator stays every valid sample at that waypoint (as in the public code).
    NaN where no sample is valid.
    """
    count = valid.sum(axis=0)
    hits = (collide & ~gt_collide & valid).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, 100.0 * hits / np.maximum(count, 1), np.nan)
