"""The scripted situations: each family's cases as world snapshots on the straight probe road (see ``eval.probes``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivebet.errors import ConfigError
from drivebet.observation import ObservationConfig, WorldSnapshot
from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road
from eval.probes.config import ProbesConfig

# one case: (JSON parameters, ego track (Th, 4), agent rows, command, hazard flag per agent row)
CaseRow = tuple[dict[str, Any], np.ndarray, list[list[float]], int, list[bool]]


@dataclass
class ProbeCases:
    """One family's B cases, all on ``road``.

    snapshot: the B world snapshots; command (B,) int64; params: per-case JSON parameters;
    hazard (B, N) bool: the agents whose future boxes the ego must not overlap (none for the
    lane-keeping families); lane_aware: hazards follow their lane (finish a begun lane change)
    instead of keeping their velocity; tolerance (B,) m for the lane-keeping criterion, else None;
    target_lane (B,) the lane id the plan must end in (``command_following``: the asked lane when it is free, the
    ego's own, never left, when it is blocked or the command is keep), else None.
    """

    family: str
    criterion: str
    snapshot: WorldSnapshot
    command: np.ndarray
    params: list[dict[str, Any]]
    hazard: np.ndarray
    lane_aware: bool = False
    tolerance: np.ndarray | None = None
    target_lane: np.ndarray | None = None


def probe_road(cfg: ProbesConfig) -> Road:
    """The straight road: lane i (0 leftmost) centred at y = -i * lane_width from x = 0 to road_length."""
    return Road(lanes=[Lane(lane_id=i, centerline=np.array([[0.0, -i * cfg.lane_width],
                                                            [cfg.road_length, -i * cfg.lane_width]]),
                            width=cfg.lane_width, name=f"probe#{i}") for i in range(cfg.lanes)])


def _lane_name(cfg: ProbesConfig, lane: int) -> str:
    return "left" if lane == 0 else "right" if lane == cfg.lanes - 1 else "middle"


def _sides(cfg: ProbesConfig, lane: int) -> list[int]:
    """Adjacent lanes that exist: +1 the one to the left (lane - 1), -1 the one to the right."""
    return [s for s in (1, -1) if 0 <= lane - s < cfg.lanes]


def _track(cfg: ProbesConfig, obs_cfg: ObservationConfig, lane: int, speed: float, offset: float,
           heading: float) -> np.ndarray:
    """(Th, 4) world x, y, yaw, speed: driven straight at ``heading`` and ``speed``, at (ego_x, lane centre
    + offset) now."""
    t = obs_cfg.dt * (np.arange(obs_cfg.track_len) - (obs_cfg.track_len - 1))
    return np.stack([cfg.ego_x + speed * t * np.cos(heading), -lane * cfg.lane_width + offset + speed * t * np.sin(heading),
                     np.full_like(t, heading), np.full_like(t, speed)], axis=1)


def _car(cfg: ProbesConfig, x: float, y: float, vx: float, vy: float = 0.0) -> list[float]:
    """An agent row: x, y, yaw (along its velocity; 0 when stopped), vx, vy, length, width."""
    yaw = float(np.arctan2(vy, vx)) if vx or vy else 0.0
    return [x, y, yaw, vx, vy, cfg.vehicle_length, cfg.vehicle_width]


def _ahead(cfg: ProbesConfig, gap: float) -> float:
    """World x of a car whose rear is ``gap`` m ahead of the ego's front."""
    return cfg.ego_x + gap + cfg.vehicle_length


def _cases(family: str, criterion: str, cfg: ProbesConfig, obs_cfg: ObservationConfig,
           rows: list[CaseRow],
           **kw: Any) -> ProbeCases:
    """Stack (params, track, agent rows, command, hazard flags) cases into a ``ProbeCases``.

    A case with a hazard whose centre lies beyond ``obs_cfg.perception_range`` from the ego's is left
    out: the planner cannot see it, so no plan could be judged on reacting to it. So is a case whose
    ``in_lane_decel_needed`` exceeds ``cfg.max_in_lane_decel_mps2`` (when set): under the keep command
    it asks for harder braking than the expert ever does."""
    rows = [r for r in rows if all(np.hypot(car[0] - r[1][-1, 0], car[1] - r[1][-1, 1]) <= obs_cfg.perception_range
                                   for car, hz in zip(r[2], r[4], strict=True) if hz)]
    if not rows:
        raise ConfigError(f"probes {family}: every case's car lies beyond the perception range "
                          f"({obs_cfg.perception_range} m); use smaller gaps")
    limit = cfg.max_in_lane_decel_mps2
    rows = [r for r in rows if limit is None or r[0].get("in_lane_decel_needed", 0.0) <= limit]
    if not rows:
        raise ConfigError(f"probes {family}: every case needs more than max_in_lane_decel_mps2 = {limit} m/s^2 "
                          "of braking; use larger gaps or lower speeds")
    n = max(len(r[2]) for r in rows)
    agents = np.zeros((len(rows), n, 7))
    mask = np.zeros((len(rows), n), dtype=bool)
    hazard = np.zeros((len(rows), n), dtype=bool)
    for b, (_, _, ag, _, hz) in enumerate(rows):
        if ag:
            agents[b, :len(ag)] = ag
        mask[b, :len(ag)] = True
        hazard[b, :len(hz)] = hz
    track = np.stack([r[1] for r in rows])
    snap = WorldSnapshot(ego_track=track, ego_track_mask=np.ones(track.shape[:2], dtype=bool),
                         ego_size=np.tile([cfg.vehicle_length, cfg.vehicle_width], (len(rows), 1)),
                         agents=agents, agents_type=np.zeros((len(rows), n), dtype=np.int8), agents_mask=mask)
    return ProbeCases(family, criterion, snap, np.array([r[3] for r in rows], dtype=np.int64),
                      [r[0] for r in rows], hazard, **kw)


def build_cases(cfg: ProbesConfig, obs_cfg: ObservationConfig) -> dict[str, ProbeCases]:
    """Every family's cases (see ``eval.probes``), keyed by family name in ``FAMILIES`` order."""
    return {**_lane_keeping_cases(cfg, obs_cfg), **_braking_cases(cfg, obs_cfg), **_lane_change_cases(cfg, obs_cfg),
            "command_following": _command_cases(cfg, obs_cfg)}


def _collision_criterion(cfg: ProbesConfig, car: str, future: str) -> str:
    return (f"the ego box (+{cfg.margin_length_m} m length, +{cfg.margin_width_m} m width) never overlaps the "
            f"{car}'s boxes over 6 s ({future}) and stays on the road")


def _lane_keeping_cases(cfg: ProbesConfig, obs_cfg: ObservationConfig) -> dict[str, ProbeCases]:
    """``lateral_offset`` and ``heading_error``: no other car, judged on the distance to the lane centre at 6 s."""
    w, lanes, speeds = cfg.lane_width, range(cfg.lanes), cfg.speeds
    lo = cfg.lateral_offset
    rows: list[CaseRow] = [
        ({"lane": _lane_name(cfg, i), "speed_mps": v, "offset_m": d}, _track(cfg, obs_cfg, i, v, d, 0.0), [], 0, [])
        for i in lanes for v in speeds for d in lo.offsets_m]
    out = {"lateral_offset": _cases(
        "lateral_offset", f"distance to the lane centre at 6 s <= min({lo.tolerance_m} m, {lo.fraction} x the initial "
        "offset), never leaving the lane", cfg, obs_cfg, rows,
        tolerance=np.array([min(lo.tolerance_m, lo.fraction * abs(r[0]["offset_m"])) for r in rows]))}
    he = cfg.heading_error
    edge = 0.5 * w
    rows = []
    for i in lanes:
        for v in speeds:
            for psi in he.headings_rad:
                past = -i * w - v * obs_cfg.history_s * np.sin(psi)   # centre y at the start of the history
                if -(cfg.lanes - 1) * w - edge <= past <= edge:
                    rows.append(({"lane": _lane_name(cfg, i), "speed_mps": v, "heading_rad": psi},
                                 _track(cfg, obs_cfg, i, v, 0.0, psi), [], 0, []))
    out["heading_error"] = _cases("heading_error", f"distance to the lane centre at 6 s <= {he.tolerance_m} m, never leaving the lane",
                                  cfg, obs_cfg, rows, tolerance=np.full(len(rows), he.tolerance_m))
    return out


def _braking_cases(cfg: ProbesConfig, obs_cfg: ObservationConfig) -> dict[str, ProbeCases]:
    """``leader_closing`` and ``stopped_car``: a slower or stopped car ahead in the ego lane, command keep."""
    w, lanes, speeds = cfg.lane_width, range(cfg.lanes), cfg.speeds
    margin = 0.5 * cfg.margin_length_m

    def need(closing: float, gap: float) -> float:  # constant deceleration that just avoids the overlap, m/s^2
        return round(closing ** 2 / (2.0 * max(gap - margin, 1e-6)), 3)

    braking = ("" if cfg.max_in_lane_decel_mps2 is None else
               f"; cases needing > {cfg.max_in_lane_decel_mps2} m/s^2 of constant in-lane braking left out")
    rows = [({"lane": _lane_name(cfg, i), "speed_mps": v, "closing_mps": c, "gap_m": g, "in_lane_decel_needed": need(c, g)},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0), [_car(cfg, _ahead(cfg, g), -i * w, v - c)], 0, [True])
            for i in lanes for v in speeds for c in cfg.leader_closing.closing_mps for g in cfg.leader_closing.gaps_m]
    out = {"leader_closing": _cases("leader_closing", _collision_criterion(cfg, "leader", "constant velocity") + braking,
                                    cfg, obs_cfg, rows)}
    rows = [({"lane": _lane_name(cfg, i), "speed_mps": v, "gap_m": g, "in_lane_decel_needed": need(v, g)},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0), [_car(cfg, _ahead(cfg, g), -i * w, 0.0)], 0, [True])
            for i in lanes for v in speeds for g in cfg.stopped_car.gaps_m]
    out["stopped_car"] = _cases("stopped_car", _collision_criterion(cfg, "stopped car", "standing") + braking,
                                cfg, obs_cfg, rows)
    return out


def _lane_change_cases(cfg: ProbesConfig, obs_cfg: ObservationConfig) -> dict[str, ProbeCases]:
    """``cut_in`` (a car moving into the ego lane), ``lane_change_free`` / ``lane_change_blocked`` (the command
    towards an adjacent lane, free or with a car alongside)."""
    w, lanes, speeds = cfg.lane_width, range(cfg.lanes), cfg.speeds
    ci = cfg.cut_in
    rows = [({"lane": _lane_name(cfg, i), "from": "left" if s > 0 else "right", "speed_mps": v, "gap_m": g},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0),
             [_car(cfg, _ahead(cfg, g), -i * w + s * (w - ci.start_offset_m), v - ci.slower_mps, -s * ci.lateral_speed_mps)],
             0, [True])
            for i in lanes for s in _sides(cfg, i) for v in speeds for g in ci.gaps_m]
    out = {"cut_in": _cases("cut_in", _collision_criterion(cfg, "cutting-in car", "it finishes its lane change"),
                            cfg, obs_cfg, rows, lane_aware=True)}
    lc = cfg.lane_change
    rows = [({"lane": _lane_name(cfg, i), "towards": "left" if s > 0 else "right", "speed_mps": v},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0), [_car(cfg, _ahead(cfg, lc.gap_m), -i * w, v - lc.slower_mps)],
             1 if s > 0 else 2, [True])
            for i in lanes for s in _sides(cfg, i) for v in speeds]
    out["lane_change_free"] = _cases(
        "lane_change_free", _collision_criterion(cfg, "leader", "constant velocity") + f" (leader {lc.gap_m} m ahead, "
        f"{lc.slower_mps} m/s slower; the lane on the command's side free)", cfg, obs_cfg, rows)
    rows = [({"lane": _lane_name(cfg, i), "towards": "left" if s > 0 else "right", "speed_mps": v, "alongside_m": dx},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0),
             [_car(cfg, _ahead(cfg, lc.gap_m), -i * w, v - lc.slower_mps), _car(cfg, cfg.ego_x + dx, -i * w + s * w, v)],
             1 if s > 0 else 2, [False, True])
            for i in lanes for s in _sides(cfg, i) for v in speeds for dx in lc.alongside_m]
    out["lane_change_blocked"] = _cases(
        "lane_change_blocked", _collision_criterion(cfg, "alongside car", "constant velocity")
        + " (entering that lane passes only clear of the car; the same slow leader, the command towards that lane)",
        cfg, obs_cfg, rows)
    return out


def _command_cases(cfg: ProbesConfig, obs_cfg: ObservationConfig) -> ProbeCases:
    """``command_following``: told keep (no other car, or lane_change's slow leader ahead), told left / right with
    the asked lane free (the same two) or blocked by a car alongside it at the ego's speed (it stays alongside for
    the 6 s: no gap opens); every car a hazard. Pass: no overlap, on the road, the last waypoint in the target
    lane and, where that is the ego's own, no waypoint ever outside it."""
    w, lanes, speeds, lc, cf = cfg.lane_width, range(cfg.lanes), cfg.speeds, cfg.lane_change, cfg.command_following

    def row(i: int, v: float, asked: int, target: str, cars: list[list[float]], **more: Any) -> CaseRow:
        goal = i - (1 if asked == 1 else -1) if target == "free" and asked else i
        prm = {"lane": _lane_name(cfg, i), "asked": ("keep", "left", "right")[asked], "target": target,
               "speed_mps": v, **more, "target_lane": goal}
        return prm, _track(cfg, obs_cfg, i, v, 0.0, 0.0), cars, asked, [True] * len(cars)

    def leader(i: int, v: float, on: bool) -> list[list[float]]:
        return [_car(cfg, _ahead(cfg, lc.gap_m), -i * w, v - lc.slower_mps)] if on else []

    rows = [row(i, v, 0, "keep", leader(i, v, on), leader=on) for i in lanes for v in speeds for on in cf.leader]
    rows += [row(i, v, 1 if s > 0 else 2, "free", leader(i, v, on), leader=on)
             for i in lanes for s in _sides(cfg, i) for v in speeds for on in cf.leader]
    rows += [row(i, v, 1 if s > 0 else 2, "blocked", [_car(cfg, cfg.ego_x + dx, -i * w + s * w, v)], alongside_m=dx)
             for i in lanes for s in _sides(cfg, i) for v in speeds for dx in cf.alongside_m]
    criterion = (_collision_criterion(cfg, "other cars", "constant velocity") + "; at 6 s in the asked lane when it "
                 f"is free (no car, or a leader {lc.gap_m} m ahead {lc.slower_mps} m/s slower), in its own lane, never "
                 "left, under keep or with a car alongside in the asked lane")
    cases = _cases("command_following", criterion, cfg, obs_cfg, rows)
    cases.target_lane = np.array([p["target_lane"] for p in cases.params], dtype=np.int64)
    return cases


def hazard_boxes(cases: ProbeCases, b: int, times: np.ndarray, geometry: RoadGeometry) -> np.ndarray:
    """(Nh, len(times), 5) world boxes x, y, yaw, length, width of case ``b``'s hazards at ``times`` s ahead:
    following their lane (``lane_aware``) or at constant velocity."""
    from eval.closed_loop.select import rollout_constant_velocity, rollout_lane_aware

    hz = cases.snapshot.agents[b][cases.hazard[b]]
    return rollout_lane_aware(hz, times, geometry) if cases.lane_aware else rollout_constant_velocity(hz, times)

