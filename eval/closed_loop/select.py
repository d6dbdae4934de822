"""Multimodal sample-and-select, built like tuplan_garage's PDM planner from parts with one job each.

- ``propose``: K plans from the planner in ONE batched, seeded pass (ego frame).
- ``rollout_constant_velocity``: the other vehicles' boxes at the waypoint times, each
  moving on at its current velocity (world frame).
- ``score_proposals``: per plan, where it first collides (exact oriented-box overlap,
  ``eval.metrics.collision.collisions_exact``), where it first leaves the drivable area
  (``RoadGeometry.on_road``) and how far it gets along the road.
- ``choose``: the plan that stays safe longest, then makes the most progress; plans within
  ``progress_tolerance`` of the best progress tie, and the planner's most probable one wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivebet.road import RoadGeometry
from eval.closed_loop.config import SelectConfig
from eval.closed_loop.frames import ego_to_world
from eval.metrics.collision import collisions_exact, headings_from_deltas


@dataclass
class ProposalScores:
    """Per proposal (K,): safe_fraction of the horizon before the first collision or off-road
    waypoint (1.0 = none), collides / off_road anywhere, progress along the road (m)."""

    safe_fraction: np.ndarray
    collides: np.ndarray
    off_road: np.ndarray
    progress: np.ndarray


def propose(planner, obs: dict[str, np.ndarray], k: int, cfg: SelectConfig,
            seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """K sampled plans for one observation (B = 1): ((K, T, 3) ego frame, (K,) probabilities or None)."""
    plan = planner.plan(obs, num_samples=k, greedy=False, temperature=cfg.temperature, top_k=cfg.top_k, seed=seed)
    probs = None if plan.probs is None else np.asarray(plan.probs[0], dtype=np.float64)
    return np.asarray(plan.trajectories[0], dtype=np.float64), probs


def rollout_constant_velocity(agents: np.ndarray, times: np.ndarray) -> np.ndarray:
    """(N, 7) agents (x, y, yaw, vx, vy, length, width) -> (N, T, 5) boxes at ``times`` (T,) s ahead."""
    t = np.asarray(times, dtype=np.float64)[None, :]
    n = len(agents)
    boxes = np.empty((n, t.shape[1], 5), dtype=np.float64)
    boxes[..., 0] = agents[:, None, 0] + agents[:, None, 3] * t
    boxes[..., 1] = agents[:, None, 1] + agents[:, None, 4] * t
    boxes[..., 2] = agents[:, None, 2]
    boxes[..., 3] = agents[:, None, 5]
    boxes[..., 4] = agents[:, None, 6]
    return boxes


def score_proposals(plans: np.ndarray, ego_pose: np.ndarray, ego_size: np.ndarray, agent_boxes: np.ndarray,
                    geometry: RoadGeometry) -> ProposalScores:
    """Score (K, T, 3) ego-frame plans of the ego at world ``ego_pose`` against (N, T, 5) world agent boxes.

    The ego box's heading at each waypoint comes from the waypoint deltas, as in the
    open-loop exact collision metric; ``ego_size`` is (length, width) m.
    """
    k, t = plans.shape[:2]
    yaw = headings_from_deltas(plans[..., :2])                                      # (K, T) ego frame
    world = ego_to_world(np.concatenate([plans[..., :2], yaw[..., None]], axis=-1), ego_pose)
    boxes = np.broadcast_to(agent_boxes[None], (k,) + agent_boxes.shape)             # (K, N, T, 5)
    hits = collisions_exact(world[..., :2], world[..., 2], np.asarray(ego_size, dtype=np.float64), boxes,
                            np.ones(boxes.shape[:3], dtype=bool))                   # (K, T)
    off = ~geometry.on_road(world[..., :2].reshape(-1, 2)).reshape(k, t)
    bad = hits | off
    first_bad = np.where(bad.any(axis=1), np.argmax(bad, axis=1), t)
    heading = geometry.project(ego_pose[None, :2], ego_pose[None, 2:3])["heading"][0]
    direction = np.array([np.cos(heading), np.sin(heading)])
    progress = (world[:, -1, :2] - ego_pose[:2]) @ direction
    return ProposalScores(safe_fraction=first_bad / t, collides=hits.any(axis=1), off_road=off.any(axis=1),
                          progress=progress)


def choose(scores: ProposalScores, probs: np.ndarray | None, progress_tolerance: float) -> int:
    """Index of the plan to execute (see module docstring for the order of preference)."""
    safest = scores.safe_fraction == scores.safe_fraction.max()
    best = np.where(safest, scores.progress, -np.inf).max()
    near = safest & (scores.progress >= best - progress_tolerance)
    if probs is None:
        return int(np.flatnonzero(near)[np.argmax(scores.progress[near])])
    return int(np.argmax(np.where(near, probs, -np.inf)))
