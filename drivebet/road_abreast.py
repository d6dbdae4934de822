"""``RoadGeometry.abreast`` of one lane chain's points (the closed loop's ``lanes_ahead``, B = 1) through a table of
each segment's candidate segments beside it, built once per road and kept on its ``RoadGeometry``.

``abreast`` moves a point on a lane centre one lane width to the left or right and asks which lane holds the moved
point: every segment (or every segment of the point's grid bucket) is tested for it. A point of a lane chain lies
on a known segment g (``RoadGeometry.along``'s segment), so its moved point lies on g's copy shifted by its lane's
width, and only the segments that copy passes within half their lane's width of (``BesideTable``) can hold it: the
others fail ``beside``'s half-width test anyway. On those few candidates the operations of ``beside`` / ``abreast``
run, each on the same numbers, so the bytes are the same, on flat contiguous rows (few, cheap numpy calls).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np
import shapely

if TYPE_CHECKING:
    from drivebet.road import RoadGeometry

MARGIN = 0.01   # m beyond half a lane's width a candidate may lie (the chain points lie on their segment to ~1e-8 m)


@dataclass(frozen=True)
class BesideTable:
    """Per side (0: one lane width left, 1: right) and segment g of a road's S segments, its C candidate segments:
    ``cand`` (2 * S * C,) flat, row (side * S + g) * C + c - the segments (ascending; padding repeats g) that g's copy
    shifted to that side by its lane's width passes within half their lane's width (+ ``MARGIN``) of; ``ok`` which
    entries are candidates; ``aligned`` which head g's way (``beside``'s cosine test of g's heading). ``shift`` (2,
    2 * S): per row the move of a point on g, its lane's width (negated on the right) times -sin and cos of g's
    heading, the products ``abreast`` forms."""

    cand: np.ndarray
    ok: np.ndarray
    aligned: np.ndarray
    C: int
    shift: np.ndarray
    neg_sin: np.ndarray     # (S,) -sin and cos of each segment's heading
    cos: np.ndarray
    queries: dict = field(default_factory=dict)    # P -> ``_queries(P)``

    def _queries(self, P: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Of 2P queries (P points left, then the same right): the point of each, the side offset of its table row
        (0 or S) and, with C > 1, the query of each (query, candidate) entry; computed once per P."""
        out = self.queries.get(P)
        if out is None:
            S = len(self.neg_sin)
            two = np.arange(2 * P) % P
            out = self.queries[P] = (two, (np.arange(2 * P) >= P) * S, np.arange(2 * P).repeat(self.C))
        return out


def beside_table(geom: RoadGeometry) -> BesideTable:
    """The ``BesideTable`` of ``geom``: built on first use, kept as an attribute of the geometry (one road's segment
    tables, fixed at its construction), so it lives and dies with it and is never another road's."""
    table = geom.__dict__.get("_beside_table")
    if table is None:
        table = geom._beside_table = _build(geom)
    return table


def _build(geom: RoadGeometry) -> BesideTable:
    S = len(geom._len)
    a = np.stack([geom._ax, geom._ay], axis=1)
    end = a + np.stack([geom._ux, geom._uy], axis=1) * geom._len[:, None]
    normal = np.stack([-np.sin(geom._heading), np.cos(geom._heading)], axis=1) * geom.widths[geom._lane][:, None]
    segs = shapely.linestrings(np.stack([a, end], axis=1))
    half = 0.5 * geom.widths[geom._lane] + MARGIN
    tree = shapely.STRtree(segs)
    rows: list[list[int]] = [[] for _ in range(2 * S)]
    for side, sign in enumerate((1.0, -1.0)):
        moved = shapely.linestrings(np.stack([a + sign * normal, end + sign * normal], axis=1))
        src, dst = tree.query(moved, predicate="dwithin", distance=float(half.max()))
        close = shapely.distance(moved[src], segs[dst]) <= half[dst]
        for g, h in zip(src[close].tolist(), dst[close].tolist(), strict=True):
            rows[side * S + g].append(h)
    C = max(1, max(len(r) for r in rows))
    cand = np.tile(np.arange(S), 2).repeat(C).reshape(2 * S, C)
    ok = np.zeros((2 * S, C), bool)
    for i, r in enumerate(rows):
        cand[i, :len(r)] = sorted(r)
        ok[i, :len(r)] = True
    neg_sin, cos, width = -np.sin(geom._heading), np.cos(geom._heading), geom.widths[geom._lane]
    off = np.concatenate([width, width * -1.0])                                 # (2S,) per row
    own = np.arange(2 * S).repeat(C) % S                                        # each entry's row's segment
    aligned = np.cos(geom._heading[cand.ravel()] - geom._heading[own]) > geom.align_cos
    return BesideTable(cand.ravel(), ok.ravel(), aligned, C, np.array([off * np.tile(neg_sin, 2), off * np.tile(cos, 2)]),
                       neg_sin, cos)


def chain_abreast(geom: RoadGeometry, xy: np.ndarray, seg: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``geom.abreast(concat([xy, xy]), concat([heading, heading]), concat([width, -width]))`` (its bytes) of P points
    xy (P, 2) on the centre lines of segments ``seg`` (P,) (``along``'s, the points valid; heading: each segment's,
    width: its lane's): the centre points x, y (2P,) and valid (2P,), the left ones first."""
    table = beside_table(geom)
    C, P = table.C, len(seg)
    two, side, q = table._queries(P)                                          # each point twice: left, then right
    row = seg[two] + side                                                      # (side * S + g) of each query
    qx = xy[:, 0][two] + table.shift[0][row]
    qy = xy[:, 1][two] + table.shift[1][row]
    if C > 1:   # flat (query, candidate) entries
        ent = (row[:, None] * C + np.arange(C)).ravel()
        qx_e, qy_e = qx[q], qy[q]
    else:
        ent, qx_e, qy_e = row, qx, qy
    g, ok = table.cand[ent], table.ok[ent]
    # ``_nearest_pairs`` on the candidates
    rx, ry = qx_e - geom._ax[g], qy_e - geom._ay[g]
    ux, uy = geom._ux[g], geom._uy[g]
    t = rx * ux + ry * uy
    tc = np.minimum(np.maximum(t, 0.0), geom._len[g])
    px, py = rx - tc * ux, ry - tc * uy
    d2 = px * px + py * py
    kept = ok & (d2 <= geom._half2[g])
    lane = geom._lane[g]
    if C > 1 and not geom._one_segment:     # the first nearest kept pair of each lane of a query
        L2, D2, K2 = lane.reshape(-1, C), d2.reshape(-1, C), kept.reshape(-1, C)
        rival = (K2[:, None, :] & (L2[:, None, :] == L2[:, :, None])
                 & ((D2[:, None, :] < D2[:, :, None]) | ((D2[:, None, :] == D2[:, :, None]) & np.tri(C, C, -1, bool))))
        kept &= ~rival.any(axis=2).ravel()
    # ``beside``'s test of those entries, then the one nearest its lane's centre (the first of equals)
    lateral, s = ux * ry - uy * rx, geom._s0[g] + t
    inside = (kept & (np.sqrt(d2) < geom._half_width[lane]) & (s >= -1e-6) & (s <= geom._lane_end[lane])
              & table.aligned[ent])
    if C > 1:
        key = np.where(inside, np.abs(lateral), np.inf).reshape(-1, C)
        pick = key.argmin(axis=1) + C * np.arange(2 * P)
        inside, lateral, g = inside[pick], lateral[pick], g[pick]
    # the moved point onto that lane's centre line (``abreast``; the sine and cosine of each segment's heading)
    return (np.where(inside, qx - lateral * table.neg_sin[g], qx), np.where(inside, qy - lateral * table.cos[g], qy),
            inside)
