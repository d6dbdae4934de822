"""Bird's-eye-view drawing (matplotlib, Agg): lanes, boxes, tracks; a scene or a sample to PNG.

The small helpers (``box_corners``, ``draw_lanes``, ``draw_boxes``, ``save_figure``) are
meant for reuse by evaluation plots; ``plot_scene`` and ``plot_sample`` are what
``drivebet data inspect --plot`` draws.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection, PolyCollection  # noqa: E402

from drivebet.io import atomic_path  # noqa: E402
from drivebet.observation import EGO_STATE_FEATURES, OBJECT_FEATURES, to_ego_frame  # noqa: E402
from drivebet.road import box_corners  # noqa: E402
from drivebet.scenelog import Road  # noqa: E402

CAR_COLOUR, TRUCK_COLOUR, EGO_COLOUR = "#4c72b0", "#8172b2", "#dd8452"
_EGO = {n: i for i, (n, _) in enumerate(EGO_STATE_FEATURES)}
_OBJ = {n: i for i, (n, _) in enumerate(OBJECT_FEATURES)}


def draw_lanes(ax: plt.Axes, road: Road, pose: np.ndarray | None = None) -> None:
    """Lane surfaces and dashed centre lines; in the ego frame of ``pose`` (3,) when given."""
    polys, lines = [], []
    for lane in road.lanes:
        pts = np.asarray(lane.centerline, dtype=np.float64)
        d = np.diff(pts, axis=0)
        n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)[:, None]
        n = np.concatenate([n[:1], 0.5 * (n[1:] + n[:-1]), n[-1:]])  # vertex normals
        left, right = pts + 0.5 * lane.width * n, pts - 0.5 * lane.width * n
        poly = np.concatenate([left, right[::-1]])
        if pose is not None:
            poly, pts = to_ego_frame(poly[None], pose[None])[0], to_ego_frame(pts[None], pose[None])[0]
        polys.append(poly)
        lines.append(pts)
    ax.add_collection(PolyCollection(polys, facecolors="#e8e8e8", edgecolors="#9a9a9a", linewidths=0.6, zorder=0))
    ax.add_collection(LineCollection(lines, colors="#b0b0b0", linewidths=0.5, linestyles="--", zorder=1))


def draw_boxes(ax: plt.Axes, corners: np.ndarray, colours: list[str] | str, alpha: float = 0.85,
               filled: bool = True, zorder: int = 3) -> None:
    """Boxes from ``box_corners`` output (M, 4, 2)."""
    if filled:
        coll = PolyCollection(list(corners), facecolors=colours, edgecolors="black", linewidths=0.5, alpha=alpha)
    else:
        coll = PolyCollection(list(corners), facecolors="none", edgecolors=colours, linewidths=0.6, alpha=alpha)
    coll.set_zorder(zorder)
    ax.add_collection(coll)


def save_figure(fig: plt.Figure, out: str | Path) -> Path:
    """Save a figure as PNG atomically and close it."""
    with atomic_path(out) as tmp:
        fig.savefig(tmp, format="png", dpi=120, bbox_inches="tight")
    plt.close(fig)
    return Path(out)


def plot_scene(road: Road, state: np.ndarray, valid: np.ndarray, agent_type: np.ndarray, frame: int,
               out: str | Path, title: str = "", ego_columns: np.ndarray | None = None,
               window: float = 200.0) -> Path:
    """World-frame BEV of a scene: every agent's track (top, y stretched), and lanes with
    the boxes at ``frame`` in a ``window`` m wide true-scale view around the ego (bottom).

    state (F, N, 8) x, y, yaw, speed, vx, vy, length, width; valid (F, N); agent_type (F, N);
    ego_columns: agents drawn in the ego colour (the first one centres the window).
    """
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(14, 7), height_ratios=[1, 1])
    tracks = [state[valid[:, n], n, 0:2] for n in range(state.shape[1]) if valid[:, n].sum() > 1]
    now = np.flatnonzero(valid[frame])
    s = state[frame, now]
    egos = set([] if ego_columns is None else ego_columns.tolist())
    colours = [EGO_COLOUR if n in egos else TRUCK_COLOUR if agent_type[frame, n] == 1 else CAR_COLOUR for n in now]
    corners = box_corners(s[:, 0], s[:, 1], s[:, 2], s[:, 6], s[:, 7])
    for ax in (top, bottom):
        draw_lanes(ax, road)
        ax.add_collection(LineCollection(tracks, colors="#55a868", linewidths=0.6, alpha=0.6, zorder=2))
        ax.set_xlabel("x east (m)")
        ax.set_ylabel("y north (m)")
    top.scatter(s[:, 0], s[:, 1], c=colours, s=12, zorder=3)  # boxes would be distorted by the stretch
    draw_boxes(bottom, corners, colours)
    top.autoscale_view()
    top.set_title((title or f"frame {frame}") + ": all tracks (y stretched)")
    centre = state[frame, ego_columns[0], 0:2] if ego_columns is not None and len(ego_columns) and \
        valid[frame, ego_columns[0]] else (s[:, 0:2].mean(axis=0) if len(s) else np.zeros(2))
    bottom.set_xlim(centre[0] - 0.5 * window, centre[0] + 0.5 * window)
    bottom.set_ylim(centre[1] - 0.1 * window, centre[1] + 0.1 * window)
    bottom.set_aspect("equal")
    bottom.set_title(f"frame {frame}: {window:.0f} m around the ego, true scale")
    return save_figure(fig, out)


def plot_sample(sample: dict[str, np.ndarray], out: str | Path, road: Road | None = None,
                title: str = "") -> Path:
    """Ego-frame BEV of ONE sample (arrays without the batch axis, as in ``load_samples``).

    Draws lanes (when ``road`` is given), perceived objects, the ego box, the history, the
    target future and the ground-truth future boxes of the other agents (outlines).
    """
    fig, ax = plt.subplots(figsize=(12, 5))
    if road is not None:
        draw_lanes(ax, road, sample["anchor_pose"])
    gt, gm = sample["gt_boxes"], sample["gt_boxes_mask"]
    if gm.any():
        g = gt[gm]
        draw_boxes(ax, box_corners(g[:, 0], g[:, 1], g[:, 2], g[:, 3], g[:, 4]), "#c44e52",
                   alpha=0.35, filled=False, zorder=2)
    ob = sample["objects"][sample["objects_mask"]]
    yaw = np.arctan2(ob[:, _OBJ["sin_yaw"]], ob[:, _OBJ["cos_yaw"]])
    colours = [TRUCK_COLOUR if t > 0.5 else CAR_COLOUR for t in ob[:, _OBJ["is_truck"]]]
    draw_boxes(ax, box_corners(ob[:, _OBJ["x"]], ob[:, _OBJ["y"]], yaw, ob[:, _OBJ["length"]], ob[:, _OBJ["width"]]),
               colours)
    es = sample["ego_state"]
    draw_boxes(ax, box_corners(np.zeros(1), np.zeros(1), np.zeros(1), es[_EGO["length"]:_EGO["length"] + 1],
                               es[_EGO["width"]:_EGO["width"] + 1]), EGO_COLOUR)
    h = sample["ego_history"][sample["ego_history_mask"]]
    ax.plot(h[:, 0], h[:, 1], "o-", color="#555555", ms=3, lw=1, label="history", zorder=4)
    tg = sample["target"][sample["target_mask"]]
    ax.plot(tg[:, 0], tg[:, 1], "o-", color=EGO_COLOUR, ms=3, lw=1.5, label="target", zorder=4)
    pts = np.concatenate([h[:, :2], tg[:, :2], ob[:, :2], np.zeros((1, 2))])
    ax.set_xlim(min(pts[:, 0].min(), -30.0) - 10.0, max(pts[:, 0].max(), 60.0) + 10.0)
    half = max(np.abs(pts[:, 1]).max(), 10.0) + 5.0
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_xlabel("x forward (m, ego frame)")
    ax.set_ylabel("y left (m)")
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(title)
    return save_figure(fig, out)
