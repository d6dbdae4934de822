"""PNG plots of an open-loop evaluation (matplotlib, Agg backend: no display needed)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Polygon  # noqa: E402

from data_tools.plot import draw_lanes  # noqa: E402
from drivebet.road import box_corners  # noqa: E402
from eval.metrics.l2 import average_up_to  # noqa: E402


def plot_l2_vs_horizon(metrics: dict[str, Any], path: str | Path) -> None:
    """L2 (m) against horizon (s) for every planner, one panel per convention."""
    dt = metrics["waypoint_dt_s"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for name, m in metrics["planners"].items():
        per_wp = np.array([np.nan if v is None else v for v in m["l2_m"]["per_waypoint"]])
        t = dt * np.arange(1, len(per_wp) + 1)
        axes[0].plot(t, per_wp, marker="o", label=name)
        axes[1].plot(t, average_up_to(per_wp), marker="o", label=name)
    axes[0].set_title("L2 at t (UniAD convention)")
    axes[1].set_title("L2 averaged up to t (ST-P3 / VAD convention)")
    for ax in axes:
        ax.set_xlabel("horizon t (s)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("L2 (m)")
    axes[1].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _corners(box: np.ndarray) -> np.ndarray:
    """(5,) x, y, yaw, length, width -> (4, 2) corners."""
    return box_corners(*np.asarray(box, dtype=np.float64))


def _from_origin(traj: np.ndarray) -> np.ndarray:
    """(T, >=2) waypoints -> (T + 1, 2) starting at the ego (the origin), for drawing."""
    return np.concatenate([[[0.0, 0.0]], np.asarray(traj)[:, :2]])


def plot_bev_examples(examples: list[dict[str, np.ndarray]], planner: str, path: str | Path) -> None:
    """BEV panels (ego frame, x forward drawn to the right, y left drawn up), one per example:
    the lanes of the scene's road (when the example holds ``road`` and ``anchor_pose``), the ego
    box at the anchor, other agents' GT boxes (solid at the first waypoint time, faint
    at 6 s), the GT trajectory (valid waypoints), K sampled plans and the greedy plan."""
    n = len(examples)
    fig, axes = plt.subplots(n, 1, figsize=(12, 2.6 * n), squeeze=False)
    for ax, ex in zip(axes.ravel(), examples, strict=False):
        if ex.get("road") is not None:
            draw_lanes(ax, ex["road"], np.asarray(ex["anchor_pose"], dtype=np.float64))
        ax.add_patch(Polygon(_corners(np.array([0, 0, 0, *ex["ego_size"]])), color="tab:blue", alpha=0.8))
        for k, alpha, label in ((0, 0.6, "agents, first waypoint"), (-1, 0.15, "agents, last waypoint")):
            for j, box in enumerate(ex["gt_boxes"][ex["gt_boxes_mask"][:, k], k]):
                ax.add_patch(Polygon(_corners(box), color="grey", alpha=alpha, label=None if j else label))
        for s, plan in enumerate(ex["sampled"]):
            plan = _from_origin(plan)
            ax.plot(plan[:, 0], plan[:, 1], color="tab:orange", alpha=0.5, lw=1,
                    label=f"{len(ex['sampled'])} sampled" if s == 0 else None)
        valid = ex["target_mask"]
        gt = ex["target"][valid]
        ax.plot(gt[:, 0], gt[:, 1], "k.-", lw=1.5, label="ground truth")
        greedy = _from_origin(ex["greedy"])
        ax.plot(greedy[:, 0], greedy[:, 1], color="tab:red", marker=".", lw=2, label="greedy plan")
        pts = np.concatenate([gt[:, :2], ex["greedy"][:, :2], ex["sampled"][..., :2].reshape(-1, 2), [[0.0, 0.0]]])
        ax.set_xlim(pts[:, 0].min() - 15, pts[:, 0].max() + 15)
        ax.set_ylim(min(pts[:, 1].min(), -6) - 6, max(pts[:, 1].max(), 6) + 6)
        ax.set_aspect("equal")
        ax.set_title(f"{planner}: sample {int(ex['index'])}")
        ax.set_xlabel("x forward (m)")
        ax.set_ylabel("y left (m)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8, ncol=5)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
