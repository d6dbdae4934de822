"""Multimodal sample-and-select, built like tuplan_garage's PDM planner from parts with one job each.

- ``propose``: K plans from the planner in ONE batched, seeded pass (ego frame).
- ``rollout_constant_velocity`` / ``rollout_lane_aware``: the other vehicles' boxes at the
  check times (world frame), under two hypotheses: each keeps its current velocity, or
  each follows its lane and finishes the lane change it has begun. A plan is safe only
  where it is safe under both: a car cutting into the ego's target lane moves *across* it
  under constant velocity (its heading is extrapolated past the lane it is entering), so
  constant velocity alone calls merging into that car safe.
- ``score_proposals``: per plan, when it first collides (exact oriented-box overlap of the
  ego box grown by a safety margin, ``eval.metrics.collision.collisions_exact``, tested
  ``substeps`` times per waypoint interval so that fast encounters between two waypoints
  are not missed), how much of the horizon a corner of its box spends off the drivable
  area (``RoadGeometry.on_road``) and how far it gets along the road.
- ``choose``: the plan that stays collision-free longest, then spends the least time off
  the road, then makes the most progress; plans within ``progress_tolerance`` of the best
  progress tie, and the planner's most probable one wins. Off-road is ranked after, not
  merged into, the collision time: once the ego is off the road every plan starts off it,
  and the one that returns soonest must still win.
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
    """Per proposal (K,): safe_fraction of the horizon before the first colliding check time
    (1.0 = none), off_road_fraction of the check times with a box corner off the road,
    collides / off_road anywhere, progress along the road (m)."""

    safe_fraction: np.ndarray
    off_road_fraction: np.ndarray
    collides: np.ndarray
    off_road: np.ndarray
    progress: np.ndarray


def propose(planner, obs: dict[str, np.ndarray], k: int, cfg: SelectConfig,
            seed: int) -> tuple[np.ndarray, np.ndarray | None]:
    """K sampled plans for one observation (B = 1): ((K, T, 3) ego frame, (K,) probabilities or None)."""
    plan = planner.plan(obs, num_samples=k, greedy=False, temperature=cfg.temperature, top_k=cfg.top_k, seed=seed)
    probs = None if plan.probs is None else np.asarray(plan.probs[0], dtype=np.float64)
    return np.asarray(plan.trajectories[0], dtype=np.float64), probs


def check_times(times: np.ndarray, substeps: int) -> np.ndarray:
    """(T * substeps,) times at which plans are checked: ``substeps`` equal steps per interval of the
    waypoint times ``times`` (T,) = dt, 2 dt, ..., T dt s after the anchor (the anchor itself excluded)."""
    times = np.asarray(times, dtype=np.float64)
    return times[0] * np.arange(1, len(times) * substeps + 1) / substeps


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


def rollout_lane_aware(agents: np.ndarray, times: np.ndarray, geometry: RoadGeometry) -> np.ndarray:
    """(N, 7) agents -> (N, T, 5) boxes at ``times`` (T,) s ahead, each following its lane.

    Along the direction of its lane at its projection the agent keeps its speed along the
    lane; across it, it keeps its lateral speed until it reaches the centre of the lane it
    is moving towards (the next lane's centre, or its own lane's when it is returning to
    it), then holds that offset. The box is aligned with the lane. Lanes are taken as
    straight over the horizon (the tangent at the projection).
    """
    t = np.asarray(times, dtype=np.float64)[None, :]
    if len(agents) == 0:
        return np.zeros((0, t.shape[1], 5))
    lane = geometry.project(agents[:, :2], agents[:, 2])
    h, offset, width = lane["heading"], lane["lateral"], lane["width"]
    c, s = np.cos(h), np.sin(h)
    v_along = agents[:, 3] * c + agents[:, 4] * s
    v_lat = -agents[:, 3] * s + agents[:, 4] * c
    moving = np.sign(v_lat)
    # moving away from its lane centre: bound for the next lane's centre; towards it: for that centre
    target = np.where(moving * offset >= 0.0, moving * width, 0.0)
    shift = np.minimum(np.abs(v_lat)[:, None] * t, np.abs(target - offset)[:, None]) * moving[:, None]  # (N, T)
    along = v_along[:, None] * t
    boxes = np.empty((len(agents), t.shape[1], 5), dtype=np.float64)
    boxes[..., 0] = agents[:, None, 0] + c[:, None] * along - s[:, None] * shift
    boxes[..., 1] = agents[:, None, 1] + s[:, None] * along + c[:, None] * shift
    boxes[..., 2] = h[:, None]
    boxes[..., 3] = agents[:, None, 5]
    boxes[..., 4] = agents[:, None, 6]
    return boxes


def box_corners(poses: np.ndarray, size: np.ndarray) -> np.ndarray:
    """(..., 3) box centre poses (x, y, yaw) of boxes of ``size`` (length, width) m -> (..., 4, 2) corners."""
    c, s = np.cos(poses[..., 2:3]), np.sin(poses[..., 2:3])                      # (..., 1)
    half_l = 0.5 * size[0] * np.array([1.0, 1.0, -1.0, -1.0])
    half_w = 0.5 * size[1] * np.array([1.0, -1.0, -1.0, 1.0])
    x = poses[..., 0:1] + c * half_l - s * half_w
    y = poses[..., 1:2] + s * half_l + c * half_w
    return np.stack([x, y], axis=-1)


def score_proposals(plans: np.ndarray, ego_pose: np.ndarray, ego_size: np.ndarray, agent_boxes: np.ndarray,
                    geometry: RoadGeometry, substeps: int = 1,
                    margin: tuple[float, float] = (0.0, 0.0)) -> ProposalScores:
    """Score (K, T, 3) ego-frame plans of the ego at world ``ego_pose`` against (N, T * substeps, 5)
    world agent boxes at ``check_times(times, substeps)``.

    Between waypoints (and from the anchor, the ego-frame origin, to the first one) the ego
    moves on straight lines at constant speed; its box heading on each interval is the
    direction of that step, as in the open-loop exact collision metric. ``ego_size`` is
    (length, width) m; ``margin`` (m) is added to both before the overlap test.
    """
    k, t = plans.shape[:2]
    xy = plans[..., :2]
    yaw = headings_from_deltas(xy)                                                  # (K, T) ego frame
    prev = np.concatenate([np.zeros_like(xy[:, :1]), xy[:, :-1]], axis=1)
    frac = np.arange(1, substeps + 1) / substeps                                    # (m,)
    dense_xy = (prev[:, :, None] + (xy - prev)[:, :, None] * frac[None, None, :, None]).reshape(k, t * substeps, 2)
    dense_yaw = np.repeat(yaw, substeps, axis=1)
    world = ego_to_world(np.concatenate([dense_xy, dense_yaw[..., None]], axis=-1), ego_pose)
    size = np.asarray(ego_size, dtype=np.float64)
    boxes = np.broadcast_to(agent_boxes[None], (k,) + agent_boxes.shape)             # (K, N, Td, 5)
    hits = collisions_exact(world[..., :2], world[..., 2], size + np.asarray(margin, dtype=np.float64), boxes,
                            np.ones(boxes.shape[:3], dtype=bool))                   # (K, Td)
    corners_on = geometry.on_road(box_corners(world, size).reshape(-1, 2)).reshape(k, t * substeps, 4)
    off = ~corners_on.all(axis=2)
    first_hit = np.where(hits.any(axis=1), np.argmax(hits, axis=1), t * substeps)
    heading = geometry.project(ego_pose[None, :2], ego_pose[None, 2:3])["heading"][0]
    direction = np.array([np.cos(heading), np.sin(heading)])
    progress = (world[:, -1, :2] - ego_pose[:2]) @ direction
    return ProposalScores(safe_fraction=first_hit / (t * substeps), off_road_fraction=off.mean(axis=1),
                          collides=hits.any(axis=1), off_road=off.any(axis=1), progress=progress)


def choose(scores: ProposalScores, probs: np.ndarray | None, progress_tolerance: float) -> int:
    """Index of the plan to execute (see module docstring for the order of preference)."""
    safest = scores.safe_fraction == scores.safe_fraction.max()
    off = np.where(safest, scores.off_road_fraction, np.inf)
    safest &= off == off.min()
    best = np.where(safest, scores.progress, -np.inf).max()
    near = safest & (scores.progress >= best - progress_tolerance)
    if probs is None:
        return int(np.flatnonzero(near)[np.argmax(scores.progress[near])])
    return int(np.argmax(np.where(near, probs, -np.inf)))
