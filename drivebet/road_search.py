"""The search structures of ``drivebet.road.RoadGeometry``: runs of grouped arrays (``run_starts``,
``run_argmin``), the road's segments bucketed on a grid (``Buckets``), the nearest segment of each
(point, lane) pair (``Near``) and the links from lane ends to lane starts (``lane_links``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def run_argmin(v: np.ndarray, starts: np.ndarray) -> np.ndarray:
    """Index into ``v`` (G,) of the first minimum of each run ``v[starts[k]:starts[k + 1]]`` (the last
    run ends at G); ``starts`` (R,) ascending, runs non-empty. What ``np.argmin`` gives row by row."""
    if len(starts) == len(v):  # runs of one
        return starts
    hit = (v == np.minimum.reduceat(v, starts).repeat(run_sizes(starts, len(v)))).nonzero()[0]
    return hit[hit.searchsorted(starts)]


def run_starts(key: np.ndarray) -> np.ndarray:
    """(R,) first index of each run of equal consecutive values of ``key`` (G,)."""
    if not len(key):
        return np.zeros(0, np.int64)
    change = np.empty(len(key), bool)
    change[0] = True
    np.not_equal(key[1:], key[:-1], out=change[1:])
    return change.nonzero()[0]


def run_sizes(starts: np.ndarray, n: int) -> np.ndarray:
    """(R,) length of each run given its first index ``starts`` (R,) ascending; the last run ends at ``n``."""
    ends = np.empty_like(starts)
    ends[:-1] = starts[1:]
    ends[-1:] = n
    return ends - starts


@dataclass
class Buckets:
    """Segment ids (the road's flat segment table) bucketed on a square grid, or one bucket of every
    segment (``index`` None). Bucket c holds ``seg[ptr[c]:ptr[c + 1]]``, ascending: by lane, then
    along it. ``index`` (nx, ny) bucket of each cell (-1: no segment passes), cells of ``size`` m
    from cell ``origin`` (2,)."""

    ptr: np.ndarray
    seg: np.ndarray
    origin: np.ndarray | None = None
    index: np.ndarray | None = None
    size: float = 0.0
    _tables: tuple[np.ndarray, ...] | None = field(default=None, init=False, repr=False, compare=False)

    @classmethod
    def every(cls, n_seg: int) -> Buckets:
        return cls(np.array([0, n_seg], np.int64), np.arange(n_seg, dtype=np.int64))

    @classmethod
    def grid(cls, lo: np.ndarray, hi: np.ndarray, size: float, reach: float) -> Buckets:
        """Every segment in each cell its bounding box (S, 2) ``lo`` .. ``hi`` comes within ``reach`` m of."""
        c0 = np.floor((lo - reach) / size).astype(np.int64)
        c1 = np.floor((hi + reach) / size).astype(np.int64)
        ny = c1[:, 1] - c0[:, 1] + 1
        n = (c1[:, 0] - c0[:, 0] + 1) * ny
        seg = np.repeat(np.arange(len(lo)), n)
        k = np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n)
        cx, cy = c0[seg, 0] + k // ny[seg], c0[seg, 1] + k % ny[seg]
        origin = np.array([cx.min(), cy.min()])
        shape = (int(cx.max() - origin[0]) + 1, int(cy.max() - origin[1]) + 1)
        key = (cx - origin[0]) * shape[1] + (cy - origin[1])
        order = np.lexsort((seg, key))
        key, seg = key[order], seg[order]
        first = run_starts(key)
        index = np.full(shape[0] * shape[1], -1, np.int64)
        index[key[first]] = np.arange(len(first))
        return cls(np.append(first, len(key)), seg, origin, index.reshape(shape), float(size))

    def cell_centres(self) -> np.ndarray:
        """(E, 2) world centre of the cell of each entry of ``seg`` (grid buckets)."""
        cells = np.zeros(len(self.ptr) - 1, np.int64)
        cells[self.index[self.index >= 0]] = np.flatnonzero(self.index >= 0)
        cell = np.repeat(cells, np.diff(self.ptr))
        cx, cy = np.divmod(cell, self.index.shape[1])
        return (np.stack([cx, cy], -1) + self.origin + 0.5) * self.size

    def keep(self, entry: np.ndarray) -> Buckets:
        """The buckets with only the entries (E,) bool of ``seg`` where ``entry`` (every cell keeps its number)."""
        counts = np.add.reduceat(entry.astype(np.int64), self.ptr[:-1])    # buckets of a grid are never empty
        return Buckets(np.concatenate([[0], np.cumsum(counts)]), self.seg[entry], self.origin, self.index, self.size)

    def of(self, xy: np.ndarray) -> np.ndarray:
        """(M,) bucket of each world point (M, 2), -1 outside every cell."""
        if self.index is None:
            return np.zeros(len(xy), np.int64)
        padded, corner, top, _, _ = self._lookup()
        c = np.floor(xy / self.size).astype(np.int64)
        np.subtract(c, corner, out=c)                  # cells of the padded index (a border of -1 around it)
        np.maximum(c, 0, out=c)
        np.minimum(c, top, out=c)
        return padded[c[:, 0], c[:, 1]]

    def count(self, bucket: np.ndarray) -> np.ndarray:
        """(M,) segments in each bucket (0 for -1)."""
        if self.index is None:
            return self.ptr[1:].repeat(len(bucket))
        _, _, _, lo, hi = self._lookup()
        return hi[bucket] - lo[bucket]

    def pairs(self, bucket: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(point, segment) pairs (P,) of points in ``bucket`` (M,) holding ``n`` (M,) segments,
        ascending by point, then segment."""
        if self.index is None:     # every point holds every segment
            return np.arange(len(bucket)).repeat(len(self.seg)), self.seg[None].repeat(len(bucket), axis=0).ravel()
        point = np.arange(len(bucket)).repeat(n)
        pos = np.arange(len(point)) + (self._lookup()[3][bucket] - (n.cumsum() - n)).repeat(n)
        return point, self.seg[pos]

    def _lookup(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Tables of ``of``, ``count`` and ``pairs`` (a grid's, built on first use): the index padded by a border of
        -1 cells, the grid cell (2,) of the padded index's first cell and the padded index's last cell (2,), and the
        first and end entries of each bucket, bucket -1 (the last) empty."""
        if self._tables is None:
            padded = np.full((self.index.shape[0] + 2, self.index.shape[1] + 2), -1, np.int64)
            padded[1:-1, 1:-1] = self.index
            self._tables = (padded, self.origin - 1, np.array(padded.shape) - 1, np.append(self.ptr[:-1], 0),
                            np.append(self.ptr[1:], 0))
        return self._tables


@dataclass
class Near:
    """The nearest segment of candidate lanes of points: one entry per (point, lane), the entries of a
    point together and by ascending lane. point, lane (G,) int64; dist (m), lateral (m, left of the
    lane positive), s (m along the lane, unclamped: tells lane ends apart), heading (rad) (G,)."""

    point: np.ndarray
    lane: np.ndarray
    dist: np.ndarray
    lateral: np.ndarray
    s: np.ndarray
    heading: np.ndarray

    @classmethod
    def concat(cls, parts: list[Near]) -> Near:
        if len(parts) == 1:
            return parts[0]
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("point", "lane", "dist", "lateral", "s", "heading")))

    def take(self, idx: np.ndarray) -> Near:
        return Near(self.point[idx], self.lane[idx], self.dist[idx], self.lateral[idx], self.s[idx],
                     self.heading[idx])


def lane_links(a: list[np.ndarray], u: list[np.ndarray], length: list[np.ndarray], align_cos: float,
               tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Successor and predecessor (L,) int64 of each lane (-1: none): the lane whose first point
    lies within ``tol`` m of this lane's last point (nearest such), with aligned directions."""
    end = np.array([ai[-1] + ui[-1] * li[-1] for ai, ui, li in zip(a, u, length, strict=True)])
    start = np.array([ai[0] for ai in a])
    u_end, u_start = np.array([ui[-1] for ui in u]), np.array([ui[0] for ui in u])
    d = np.hypot(*(end[:, None, :] - start[None, :, :]).transpose(2, 0, 1))    # (L, L) end i -> start j
    ok = (d <= tol) & (u_end @ u_start.T > align_cos) & ~np.eye(len(a), dtype=bool)
    d = np.where(ok, d, np.inf)
    succ = np.where(ok.any(axis=1), np.argmin(d, axis=1), -1)
    pred = np.where(ok.any(axis=0), np.argmin(d, axis=0), -1)
    return succ.astype(np.int64), pred.astype(np.int64)
