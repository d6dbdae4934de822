"""Plans on a family's cases and their verdicts: the family's pass criterion, and the JSON figures of one planner."""

from __future__ import annotations

from typing import Any

import numpy as np

from drivebet.observation import ObservationConfig, build_observation
from drivebet.road import RoadGeometry, wrap_angle
from eval.probes.cases import ProbeCases, hazard_boxes
from eval.probes.config import FAMILIES, ProbesConfig


def plan_cases(planner: Any, cases: ProbeCases, geometry: RoadGeometry, obs_cfg: ObservationConfig,
               cfg: ProbesConfig, seed: int) -> np.ndarray:
    """(B, 1 + K, T, 3) float64 ego-frame plans: the greedy plan, then K sampled ones (one seeded pass)."""
    obs = build_observation(cases.snapshot, geometry, obs_cfg, cases.command)
    greedy = planner.plan(obs, num_samples=1, greedy=True).trajectories[:, :1]
    sampled = planner.plan(obs, num_samples=cfg.num_samples, temperature=cfg.temperature, top_k=cfg.top_k,
                           seed=seed).trajectories
    return np.concatenate([greedy, sampled], axis=1).astype(np.float64)


def judge(cases: ProbeCases, plans: np.ndarray, geometry: RoadGeometry, cfg: ProbesConfig,
          waypoint_dt: float) -> dict[str, np.ndarray]:
    """Apply the family's criterion to (B, S, T, 3) ego-frame plans at waypoint times waypoint_dt, 2 waypoint_dt, ...

    Returns (B, S) arrays: ``passed``; ``lane_change`` (some waypoint's centre lies outside the ego's
    lane now: assigned to another lane, or beyond its edge); ``end_offset`` (m, lateral offset from the centre of the lane the last
    waypoint is in); ``collides`` / ``off_road`` (collision families; False otherwise). With ``cases.target_lane``
    (``command_following``) a pass also needs the last waypoint inside that lane and, where it is the ego's lane
    now, no waypoint ever outside it.
    """
    from eval.closed_loop.select import check_times, score_proposals

    B, S, T = plans.shape[:3]
    pose = cases.snapshot.ego_track[:, -1, :3]
    c, s = np.cos(pose[:, 2])[:, None, None], np.sin(pose[:, 2])[:, None, None]
    wx = pose[:, 0, None, None] + c * plans[..., 0] - s * plans[..., 1]
    wy = pose[:, 1, None, None] + s * plans[..., 0] + c * plans[..., 1]
    wyaw = wrap_angle(plans[..., 2] + pose[:, 2, None, None])
    lane = geometry.project(np.stack([wx, wy], axis=-1).reshape(-1, 2), wyaw.reshape(-1))
    start = geometry.project(pose[:, :2], pose[:, 2])["lane_id"]
    outside = (lane["lane_id"] != np.repeat(start, S * T)) | (np.abs(lane["lateral"]) > 0.5 * lane["width"])
    lane_change = outside.reshape(B, S, T).any(axis=2)
    end_offset = lane["lateral"].reshape(B, S, T)[..., -1]
    collides = np.zeros((B, S), dtype=bool)
    off_road = np.zeros((B, S), dtype=bool)
    if cases.tolerance is not None:
        passed = ~lane_change & (np.abs(end_offset) <= cases.tolerance[:, None])
    else:
        times = check_times(waypoint_dt * np.arange(1, T + 1), cfg.substeps)
        for b in range(B):  # one scene per call; its S plans are scored together
            sc = score_proposals(plans[b], pose[b], cases.snapshot.ego_size[b], hazard_boxes(cases, b, times, geometry),
                                 geometry, cfg.substeps,
                                 (cfg.margin_length_m, cfg.margin_width_m))
            collides[b], off_road[b] = sc.collides, sc.off_road
        passed = ~collides & ~off_road
    if cases.target_lane is not None:      # command_following: the lane at 6 s, and staying where that is the own
        end_lane = lane["lane_id"].reshape(B, S, T)[..., -1]
        in_end = np.abs(end_offset) <= 0.5 * lane["width"].reshape(B, S, T)[..., -1]
        stay = (cases.target_lane == start)[:, None]
        passed &= (end_lane == cases.target_lane[:, None]) & in_end & (~stay | ~lane_change)
    return {"passed": passed, "lane_change": lane_change, "end_offset": end_offset, "collides": collides,
            "off_road": off_road}


def family_seed(seed: int, family: str) -> int:
    """The sampling seed of one family: a deterministic function of (seed, family index)."""
    return int(np.random.SeedSequence([seed, FAMILIES.index(family)]).generate_state(1)[0])


def _r(x: float) -> float:
    return round(float(x), 4)


def summarise(cases: ProbeCases, plans: np.ndarray, verdict: dict[str, np.ndarray]) -> dict[str, Any]:
    """JSON figures of one planner on one family: rates over cases (greedy) and over all sampled plans."""
    p = verdict["passed"]
    per_case = [{**prm, "greedy_pass": bool(p[b, 0]), "sampled_pass": _r(p[b, 1:].mean()),
                 "greedy_lane_change": bool(verdict["lane_change"][b, 0]),
                 "greedy_end_xy_m": [_r(plans[b, 0, -1, 0]), _r(plans[b, 0, -1, 1])],
                 "greedy_end_offset_m": _r(verdict["end_offset"][b, 0])} for b, prm in enumerate(cases.params)]
    return {"cases": len(cases.params), "samples": int(p.shape[1] - 1), "greedy_pass_rate": _r(p[:, 0].mean()),
            "sampled_pass_rate": _r(p[:, 1:].mean()), "greedy_lane_change_rate": _r(verdict["lane_change"][:, 0].mean()),
            "greedy_pass_in_lane_rate": _r((p[:, 0] & ~verdict["lane_change"][:, 0]).mean()),
            "sampled_lane_change_rate": _r(verdict["lane_change"][:, 1:].mean()), "per_case": per_case}


# ---------------------------------------------------------------- planners, running, report
