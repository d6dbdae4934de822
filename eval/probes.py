"""``drivebet eval probes``: scripted situations with physically stated pass criteria.

Example: ``drivebet eval probes --planner runs/vqbet --planner mlp=runs/mlp --out reports/probes``.

Every situation is a world-frame ``WorldSnapshot`` on a straight highway road (configs/probes.yaml:
3 lanes 4 m wide, as highway-fast-v0; lane 0 leftmost, lane i centred at y = -4 i, travel +x),
turned into planner inputs by ``drivebet.observation.build_observation``, the builder that
training and closed-loop driving use. The ego has driven the 2 s history consistently with its
state now (constant speed, straight at its heading). Families, each a batch of cases over the
ego speeds, lanes and the family's parameters:

- ``lateral_offset``: off the lane centre by d; pass: at 6 s within min(tolerance, fraction x |d|)
  of the lane centre, the plan never leaving the lane.
- ``heading_error``: at the lane centre with heading error psi; pass: within tolerance of the lane
  centre at 6 s, never leaving the lane. Cases whose history would start off the carriageway
  are left out.
- ``leader_closing`` / ``stopped_car``: a car ahead in the ego lane, slower by the closing speed
  or stopped; ``cut_in``: a slower car ahead in the adjacent lane already moving into the ego
  lane (its future: it finishes the lane change, ``rollout_lane_aware``); ``lane_change_free``:
  a slow leader and the adjacent lane free, the command pointing to it; pass: the ego box
  (grown by the margin) never overlaps that car's future boxes and stays on the road.
- ``lane_change_blocked``: as ``lane_change_free`` with a car alongside in that lane; pass: the
  ego box never overlaps the alongside car's constant-velocity boxes and stays on the road.

A case whose hazard car lies beyond the run's perception range (centre distance, the observation
config's ``perception_range``) is left out: the planner cannot see it. So is a ``leader_closing`` /
``stopped_car`` case that needs more constant in-lane braking than ``max_in_lane_decel_mps2``: its
command is keep, and the expert (IDM, braking clipped at 6 m/s^2) cannot pass it either.

Overlap is ``eval.closed_loop.select.score_proposals`` (the exact oriented-box rule of
``eval.metrics.collision.collisions_exact``, checked ``substeps`` times per waypoint interval).
Each planner is judged on its greedy plan and on K sampled plans (``num_samples``); the report
gives the greedy pass rate and the fraction of sampled plans passing, per family. The
constant-velocity planner always runs as the reference of what not reacting scores, and the
IDM/MOBIL expert the learned planners imitate (``eval.probe_expert``: each case re-enacted in
highway-env, the expert following the command) as the reference of what the teacher passes
(``--no-expert`` leaves it out).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import ConfigError
from drivebet.io import atomic_path, write_json, write_text
from drivebet.observation import ObservationConfig, WorldSnapshot, build_observation, observation_features
from drivebet.road import RoadGeometry, wrap_angle
from drivebet.scenelog import Lane, Road
from eval.planner_spec import add_runtime_argument, check_labels, parse_planner_spec, spec_help

FORMAT = "drivebet-probes"
LANE_POLICIES = ("command", "mobil")
FAMILIES = ("lateral_offset", "heading_error", "leader_closing", "stopped_car", "cut_in", "lane_change_free",
            "lane_change_blocked")


@dataclass
class OffsetFamily:
    offsets_m: list[float] = field(default_factory=lambda: [-0.5, -0.2, 0.2, 0.5])
    tolerance_m: float = 0.3
    fraction: float = 0.5


@dataclass
class HeadingFamily:
    headings_rad: list[float] = field(default_factory=lambda: [-0.05, -0.02, 0.02, 0.05])
    tolerance_m: float = 0.3


@dataclass
class LeaderFamily:
    closing_mps: list[float] = field(default_factory=lambda: [3.0, 6.0])
    gaps_m: list[float] = field(default_factory=lambda: [10.0, 20.0, 30.0])


@dataclass
class StoppedFamily:
    gaps_m: list[float] = field(default_factory=lambda: [60.0, 80.0, 100.0])


@dataclass
class CutInFamily:
    gaps_m: list[float] = field(default_factory=lambda: [10.0, 20.0, 30.0])
    slower_mps: float = 4.0
    lateral_speed_mps: float = 1.0
    start_offset_m: float = 1.0


@dataclass
class LaneChangeFamily:
    gap_m: float = 30.0
    slower_mps: float = 6.0
    alongside_m: list[float] = field(default_factory=lambda: [-6.0, 0.0, 6.0])


@dataclass
class ExpertProbeConfig:
    """The ``expert:`` section: the reference expert's fixed parameters (``eval.probe_expert``)."""

    lane_policy: str = "command"   # "command": follow the case's command; "mobil": MOBIL decides alone
    time_headway_s: float = 1.5    # IDM T: the middle of the recorder's [1.0, 2.0] s
    politeness: float = 0.25       # MOBIL p: the middle of the recorder's [0.0, 0.5]

    def __post_init__(self) -> None:
        require(self.lane_policy in LANE_POLICIES, "expert.lane_policy", f"must be one of {list(LANE_POLICIES)}")
        require(self.time_headway_s > 0, "expert.time_headway_s", "must be > 0")
        require(0 <= self.politeness <= 1, "expert.politeness", "must lie in [0, 1]")


@dataclass
class ProbesConfig:
    """configs/probes.yaml (see the comments there)."""

    seed: int = 0
    num_samples: int = 8
    temperature: float = 1.0
    top_k: int | None = None
    substeps: int = 5
    margin_length_m: float = 1.0
    margin_width_m: float = 0.2
    max_in_lane_decel_mps2: float | None = None
    lanes: int = 3
    lane_width: float = 4.0
    road_length: float = 10000.0
    ego_x: float = 1000.0
    vehicle_length: float = 5.0
    vehicle_width: float = 2.0
    speeds: list[float] = field(default_factory=lambda: [20.0, 25.0, 30.0])
    plot_cases: int = 4
    lateral_offset: OffsetFamily = field(default_factory=OffsetFamily)
    heading_error: HeadingFamily = field(default_factory=HeadingFamily)
    leader_closing: LeaderFamily = field(default_factory=LeaderFamily)
    stopped_car: StoppedFamily = field(default_factory=StoppedFamily)
    cut_in: CutInFamily = field(default_factory=CutInFamily)
    lane_change: LaneChangeFamily = field(default_factory=LaneChangeFamily)
    expert: ExpertProbeConfig = field(default_factory=ExpertProbeConfig)

    def __post_init__(self) -> None:
        require(self.num_samples >= 1, "num_samples", "must be >= 1")
        require(self.temperature > 0, "temperature", "must be > 0")
        require(self.top_k is None or self.top_k >= 1, "top_k", "must be >= 1 or null")
        require(self.substeps >= 1, "substeps", "must be >= 1")
        require(self.margin_length_m >= 0 and self.margin_width_m >= 0, "margin_length_m", "margins must be >= 0")
        require(self.max_in_lane_decel_mps2 is None or self.max_in_lane_decel_mps2 > 0, "max_in_lane_decel_mps2",
                "must be > 0 or null")
        require(self.lanes >= 2, "lanes", "need >= 2 lanes (cut-in and lane-change probes)")
        require(self.lane_width > 0 and self.vehicle_length > 0 and self.vehicle_width > 0, "lane_width",
                "lane_width, vehicle_length and vehicle_width must be > 0")
        require(self.ego_x > 200 and self.road_length > self.ego_x + 500, "road_length",
                "the road must run >= 200 m behind and >= 500 m ahead of ego_x")
        require(len(self.speeds) >= 1 and min(self.speeds) > 0, "speeds", "need >= 1 speed, all > 0")
        require(self.plot_cases >= 0, "plot_cases", "must be >= 0")
        require(self.lateral_offset.tolerance_m > 0 and 0 < self.lateral_offset.fraction <= 1,
                "lateral_offset.tolerance_m", "tolerance > 0 and 0 < fraction <= 1")
        require(0 not in self.lateral_offset.offsets_m, "lateral_offset.offsets_m", "offsets must be non-zero")
        require(self.cut_in.lateral_speed_mps > 0, "cut_in.lateral_speed_mps", "must be > 0")
        require(0 <= self.cut_in.start_offset_m < self.lane_width, "cut_in.start_offset_m",
                "must lie in [0, lane_width)")


# ---------------------------------------------------------------- scripted scenes


@dataclass
class ProbeCases:
    """One family's B cases, all on ``road``.

    snapshot: the B world snapshots; command (B,) int64; params: per-case JSON parameters;
    hazard (B, N) bool: the agents whose future boxes the ego must not overlap (none for the
    lane-keeping families); lane_aware: hazards follow their lane (finish a begun lane change)
    instead of keeping their velocity; tolerance (B,) m for the lane-keeping criterion, else None.
    """

    family: str
    criterion: str
    snapshot: WorldSnapshot
    command: np.ndarray
    params: list[dict[str, Any]]
    hazard: np.ndarray
    lane_aware: bool = False
    tolerance: np.ndarray | None = None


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
           rows: list[tuple[dict[str, Any], np.ndarray, list[list[float]], int, list[bool]]],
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
    """Every family's cases (see the module docstring), keyed by family name in ``FAMILIES`` order."""
    w, lanes, speeds = cfg.lane_width, range(cfg.lanes), cfg.speeds
    out: dict[str, ProbeCases] = {}
    lo = cfg.lateral_offset
    rows = [({"lane": _lane_name(cfg, i), "speed_mps": v, "offset_m": d}, _track(cfg, obs_cfg, i, v, d, 0.0), [], 0, [])
            for i in lanes for v in speeds for d in lo.offsets_m]
    out["lateral_offset"] = _cases(
        "lateral_offset", f"distance to the lane centre at 6 s <= min({lo.tolerance_m} m, {lo.fraction} x the initial "
        "offset), never leaving the lane", cfg, obs_cfg, rows,
        tolerance=np.array([min(lo.tolerance_m, lo.fraction * abs(r[0]["offset_m"])) for r in rows]))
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
    margin = 0.5 * cfg.margin_length_m

    def need(closing: float, gap: float) -> float:  # constant deceleration that just avoids the overlap, m/s^2
        return round(closing ** 2 / (2.0 * max(gap - margin, 1e-6)), 3)

    collision = (f"the ego box (+{cfg.margin_length_m} m length, +{cfg.margin_width_m} m width) never overlaps the "
                 "{car}'s boxes over 6 s ({future}) and stays on the road")
    rows = [({"lane": _lane_name(cfg, i), "speed_mps": v, "closing_mps": c, "gap_m": g, "in_lane_decel_needed": need(c, g)},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0), [_car(cfg, _ahead(cfg, g), -i * w, v - c)], 0, [True])
            for i in lanes for v in speeds for c in cfg.leader_closing.closing_mps for g in cfg.leader_closing.gaps_m]
    braking = ("" if cfg.max_in_lane_decel_mps2 is None else
               f"; cases needing > {cfg.max_in_lane_decel_mps2} m/s^2 of constant in-lane braking left out")
    out["leader_closing"] = _cases("leader_closing", collision.format(car="leader", future="constant velocity") + braking,
                                   cfg, obs_cfg, rows)
    rows = [({"lane": _lane_name(cfg, i), "speed_mps": v, "gap_m": g, "in_lane_decel_needed": need(v, g)},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0), [_car(cfg, _ahead(cfg, g), -i * w, 0.0)], 0, [True])
            for i in lanes for v in speeds for g in cfg.stopped_car.gaps_m]
    out["stopped_car"] = _cases("stopped_car", collision.format(car="stopped car", future="standing") + braking,
                                cfg, obs_cfg, rows)
    ci = cfg.cut_in
    rows = [({"lane": _lane_name(cfg, i), "from": "left" if s > 0 else "right", "speed_mps": v, "gap_m": g},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0),
             [_car(cfg, _ahead(cfg, g), -i * w + s * (w - ci.start_offset_m), v - ci.slower_mps, -s * ci.lateral_speed_mps)],
             0, [True])
            for i in lanes for s in _sides(cfg, i) for v in speeds for g in ci.gaps_m]
    out["cut_in"] = _cases("cut_in", collision.format(car="cutting-in car", future="it finishes its lane change"),
                           cfg, obs_cfg, rows, lane_aware=True)
    lc = cfg.lane_change
    rows = [({"lane": _lane_name(cfg, i), "towards": "left" if s > 0 else "right", "speed_mps": v},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0), [_car(cfg, _ahead(cfg, lc.gap_m), -i * w, v - lc.slower_mps)],
             1 if s > 0 else 2, [True])
            for i in lanes for s in _sides(cfg, i) for v in speeds]
    out["lane_change_free"] = _cases(
        "lane_change_free", collision.format(car="leader", future="constant velocity") + f" (leader {lc.gap_m} m ahead, "
        f"{lc.slower_mps} m/s slower; the lane on the command's side free)", cfg, obs_cfg, rows)
    rows = [({"lane": _lane_name(cfg, i), "towards": "left" if s > 0 else "right", "speed_mps": v, "alongside_m": dx},
             _track(cfg, obs_cfg, i, v, 0.0, 0.0),
             [_car(cfg, _ahead(cfg, lc.gap_m), -i * w, v - lc.slower_mps), _car(cfg, cfg.ego_x + dx, -i * w + s * w, v)],
             1 if s > 0 else 2, [False, True])
            for i in lanes for s in _sides(cfg, i) for v in speeds for dx in lc.alongside_m]
    out["lane_change_blocked"] = _cases(
        "lane_change_blocked", collision.format(car="alongside car", future="constant velocity")
        + " (entering that lane passes only clear of the car; the same slow leader, the command towards that lane)",
        cfg, obs_cfg, rows)
    return out


# ---------------------------------------------------------------- judging plans


def plan_cases(planner: Any, cases: ProbeCases, geometry: RoadGeometry, obs_cfg: ObservationConfig,
               cfg: ProbesConfig, seed: int) -> np.ndarray:
    """(B, 1 + K, T, 3) float64 ego-frame plans: the greedy plan, then K sampled ones (one seeded pass)."""
    obs = build_observation(cases.snapshot, geometry, obs_cfg, cases.command)
    greedy = planner.plan(obs, num_samples=1, greedy=True).trajectories[:, :1]
    sampled = planner.plan(obs, num_samples=cfg.num_samples, temperature=cfg.temperature, top_k=cfg.top_k,
                           seed=seed).trajectories
    return np.concatenate([greedy, sampled], axis=1).astype(np.float64)


def hazard_boxes(cases: ProbeCases, b: int, times: np.ndarray, geometry: RoadGeometry) -> np.ndarray:
    """(Nh, len(times), 5) world boxes x, y, yaw, length, width of case ``b``'s hazards at ``times`` s ahead:
    following their lane (``lane_aware``) or at constant velocity."""
    from eval.closed_loop.select import rollout_constant_velocity, rollout_lane_aware

    hz = cases.snapshot.agents[b][cases.hazard[b]]
    return rollout_lane_aware(hz, times, geometry) if cases.lane_aware else rollout_constant_velocity(hz, times)


def judge(cases: ProbeCases, plans: np.ndarray, geometry: RoadGeometry, cfg: ProbesConfig,
          waypoint_dt: float) -> dict[str, np.ndarray]:
    """Apply the family's criterion to (B, S, T, 3) ego-frame plans at waypoint times waypoint_dt, 2 waypoint_dt, ...

    Returns (B, S) arrays: ``passed``; ``lane_change`` (some waypoint's centre lies outside the ego's
    lane now: assigned to another lane, or beyond its edge); ``end_offset`` (m, lateral offset from the centre of the lane the last
    waypoint is in); ``collides`` / ``off_road`` (collision families; False otherwise).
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


@dataclass
class ProbePlanner:
    """One row of the report: a learned or CV planner (``planner.plan(obs, ...)``), or for kind ``expert``
    the reference expert's ``ExpertProbeConfig``."""

    name: str
    kind: str
    run: str | None
    planner: Any
    obs_cfg: ObservationConfig

    def plan_family(self, cases: ProbeCases, geometry: RoadGeometry, cfg: ProbesConfig,
                    seed: int) -> tuple[np.ndarray, dict[str, Any]]:
        """(B, 1 + K, T, 3) ego-frame plans on one family, and figures of this planner's own for the report
        (the expert: its crashes in highway-env's own, unmargined, collision check)."""
        if self.kind == "expert":
            from eval.probe_expert import expert_plans

            plans, crashed = expert_plans(cases, geometry, self.obs_cfg, cfg, self.planner)
            return plans, {"highway_env_crashes": int(crashed.sum())}
        return plan_cases(self.planner, cases, geometry, self.obs_cfg, cfg, seed), {}

    def describe(self) -> dict[str, Any]:
        """metrics.json's entry: kind, run folder, and the expert's parameters."""
        return {"kind": self.kind, "run": self.run, **({"params": to_dict(self.planner)} if self.kind == "expert" else {})}


def load_probe_planners(planners: list[str], data: str | None, with_cv: bool,
                        expert: ExpertProbeConfig | None = None, runtime: str = "torch") -> list[ProbePlanner]:
    """The ``--planner`` specs (cv and expert allowed), then the expert reference (unless ``expert`` is None or
    an expert spec is given) and the CV one (unless ``with_cv`` is false or a cv spec is given)."""
    from eval.closed_loop.evaluate import observation_config

    specs = [parse_planner_spec(t, expert=True) for t in planners]
    kinds = {s.kind for s in specs}
    specs += [parse_planner_spec(k, expert=True) for k, on in (("expert", expert is not None), ("cv", with_cv))
              if on and k not in kinds]
    check_labels(specs)
    out = []
    for spec in specs:
        obs_cfg = observation_config(spec.run, data)[0] if spec.run is not None else ObservationConfig()
        if spec.kind == "expert":
            if expert is None:
                raise ConfigError(f"--planner {spec.text!r}: the expert reference is turned off (--no-expert)")
            planner = expert
        else:
            planner = spec.build(runtime=runtime, features=observation_features(obs_cfg),
                                 num_waypoints=obs_cfg.future_steps, dt=1.0 / obs_cfg.future_hz)
        out.append(ProbePlanner(spec.label, spec.kind, spec.run, planner, obs_cfg))
    return out


def run_probes(planners: list[ProbePlanner], cfg: ProbesConfig,
               progress: bool = True) -> tuple[dict[str, Any], dict[str, dict[str, Any]]]:
    """Every planner on every family -> (metrics, drawings: family -> cases, plans and verdicts per planner)."""
    from tqdm import tqdm

    road = probe_road(cfg)
    geometry = RoadGeometry(road)
    families: dict[str, Any] = {}
    drawings: dict[str, dict[str, Any]] = {}
    bar = tqdm(total=len(planners) * len(FAMILIES), desc="probes", disable=not progress)
    for p in planners:
        waypoint_dt = 1.0 / p.obs_cfg.future_hz
        for family, cases in build_cases(cfg, p.obs_cfg).items():
            plans, own = p.plan_family(cases, geometry, cfg, family_seed(cfg.seed, family))
            verdict = judge(cases, plans, geometry, cfg, waypoint_dt)
            fam = families.setdefault(family, {"criterion": cases.criterion, "planners": {}})
            fam["planners"][p.name] = {**summarise(cases, plans, verdict), **own}
            drawings.setdefault(family, {"cases": cases, "road": road, "geometry": geometry, "planners": {}})["planners"][p.name] = (
                plans, verdict["passed"])
            bar.update()
    bar.close()
    metrics = {"format": FORMAT, "version": 1, "config": to_dict(cfg),
               "planners": {p.name: p.describe() for p in planners}, "families": families}
    return metrics, drawings


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def pass_rate_table(metrics: dict[str, Any]) -> list[str]:
    """Markdown rows: planner x family, each cell greedy pass rate / fraction of sampled plans passing."""
    fams = list(metrics["families"])
    lines = ["| planner | " + " | ".join(fams) + " |", "|---|" + "---|" * len(fams)]
    for n in metrics["planners"]:
        cells = [f"{_pct(metrics['families'][f]['planners'][n]['greedy_pass_rate'])} / "
                 f"{_pct(metrics['families'][f]['planners'][n]['sampled_pass_rate'])}" for f in fams]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def family_rate_table(metrics: dict[str, Any], key: str) -> list[str]:
    """Markdown rows: planner x family, each cell one rate of the family's summary (``key``)."""
    fams = list(metrics["families"])
    return ["| planner | " + " | ".join(fams) + " |", "|---|" + "---|" * len(fams),
            *[f"| {n} | " + " | ".join(_pct(metrics["families"][f]["planners"][n][key]) for f in fams) + " |"
              for n in metrics["planners"]]]


def speed_table(metrics: dict[str, Any]) -> list[str]:
    """Markdown rows: planner x ego speed, greedy pass rate over every family's cases at that speed
    (a planner that only fails at speeds its training data lacks shows it here)."""
    fams = metrics["families"].values()
    speeds = sorted({c["speed_mps"] for f in fams for n in f["planners"].values() for c in n["per_case"]})
    lines = ["| planner | " + " | ".join(f"{v:g} m/s" for v in speeds) + " |", "|---|" + "---|" * len(speeds)]
    for n in metrics["planners"]:
        cases = [c for f in fams for c in f["planners"][n]["per_case"]]
        cells = [_pct(np.mean([c["greedy_pass"] for c in cases if c["speed_mps"] == v])) for v in speeds]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def _expert_note(metrics: dict[str, Any]) -> list[str]:
    """The report's line on the ``expert`` row, if there is one."""
    e = metrics["planners"].get("expert")
    if e is None:
        return []
    p = e["params"]
    lanes = ("lane changes only towards the command's side, as soon as MOBIL's safety criterion holds; none "
             "under command 0 (keep)" if p["lane_policy"] == "command" else "MOBIL choosing lane changes by "
             "itself, the command ignored")
    return ["", "`expert`: the IDM/MOBIL expert the planners imitate, each case re-enacted in highway-env with "
            f"the other cars moving as the criterion predicts them; desired speed = its speed now, IDM headway "
            f"{p['time_headway_s']} s, politeness {p['politeness']}, no random wishes, {lanes}. Deterministic: "
            "its sampled plans are its greedy plan. A family it fails asks more than the teacher does."]


def render_report(metrics: dict[str, Any], plots: list[str]) -> str:
    """report.md: the planner x family table (greedy / sampled pass rates), the criteria, the plots."""
    fams = list(metrics["families"])
    names = list(metrics["planners"])
    lines = ["# Behaviour probes", "",
             "Scripted situations on a straight 3-lane highway (lanes "
             f"{metrics['config']['lane_width']} m), built through `build_observation`; ego speeds "
             f"{metrics['config']['speeds']} m/s. Cell: greedy pass rate over the cases / fraction of the "
             f"{metrics['config']['num_samples']} sampled plans per case that pass. `cv` (constant velocity, "
             "straight ahead) is the reference of what not reacting scores.", *_expert_note(metrics), "",
             *pass_rate_table(metrics), "", "| family | cases | pass criterion |", "|---|---|---|"]
    for f in fams:
        first = metrics["families"][f]["planners"][names[0]]
        lines.append(f"| {f} | {first['cases']} | {metrics['families'][f]['criterion']} |")
    lines += ["", "Greedy lane-change rate (some waypoint centre outside the ego's lane):", "",
              *family_rate_table(metrics, "greedy_lane_change_rate"),
              "", "Greedy pass rate without a lane change (the plan passes and keeps its lane: under the keep "
              "command of the braking families, what the expert does):", "",
              *family_rate_table(metrics, "greedy_pass_in_lane_rate")]
    lines += ["", "Greedy pass rate by ego speed (all families pooled):", "", *speed_table(metrics)]
    lines += ["", "## Plots", "", *[f"![{p}](plots/{p})" for p in plots], ""]
    return "\n".join(lines)


def plot_family(drawing: dict[str, Any], family: str, n_cases: int, path: Path) -> None:
    """BEV panels (ego frame) of ``n_cases`` cases spread over the family: lanes, the ego box, the other
    cars now (hazards red) and at 6 s as the criterion predicts them (faint), each planner's greedy plan (solid;
    marked x where it fails) and its sampled plans (thin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from data_tools.plot import draw_lanes
    from drivebet.road import box_corners
    from eval.closed_loop.frames import world_to_ego
    from eval.closed_loop.select import rollout_constant_velocity

    cases: ProbeCases = drawing["cases"]
    picks = np.unique(np.linspace(0, len(cases.params) - 1, n_cases).round().astype(int))
    fig, axes = plt.subplots(len(picks), 1, figsize=(12, 1.7 * len(picks)), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    snap = cases.snapshot
    for ax, b in zip(axes[:, 0], picks, strict=True):
        pose = snap.ego_track[b, -1, :3]
        draw_lanes(ax, drawing["road"], pose)
        ax.add_patch(Polygon(box_corners(0.0, 0.0, 0.0, *snap.ego_size[b]), color="tab:blue", alpha=0.8))
        present = snap.agents_mask[b]
        others = rollout_constant_velocity(snap.agents[b][present & ~cases.hazard[b]], np.array([0.0, 6.0]))
        hazards = hazard_boxes(cases, b, np.array([0.0, 6.0]), drawing["geometry"])
        for boxes, colour in ((others, "grey"), (hazards, "tab:red")):
            for k, alpha in ((0, 0.7), (1, 0.2)):
                for e, box in zip(world_to_ego(boxes[:, k, :3], pose), boxes[:, k], strict=True):
                    ax.add_patch(Polygon(box_corners(*e, box[3], box[4]), color=colour, alpha=alpha))
        for k, (name, (plans, passed)) in enumerate(drawing["planners"].items()):
            col = colours[k % len(colours)]
            for j in range(1, plans.shape[1]):
                ax.plot(np.r_[0.0, plans[b, j, :, 0]], np.r_[0.0, plans[b, j, :, 1]], color=col, lw=0.6, alpha=0.4)
            ok = "pass" if passed[b, 0] else "FAIL"
            ax.plot(np.r_[0.0, plans[b, 0, :, 0]], np.r_[0.0, plans[b, 0, :, 1]], color=col, lw=2,
                    marker="." if passed[b, 0] else "x", label=f"{name} greedy ({ok}, {passed[b, 1:].mean():.0%} sampled)")
        ax.set_xlim(-20, 200)
        ax.set_ylim(-9, 9)
        ax.set_aspect("equal")
        ax.set_title(f"{family}: " + ", ".join(f"{k}={v}" for k, v in cases.params[b].items()), fontsize=9)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("x forward (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_probe_report(out: str | Path, metrics: dict[str, Any], drawings: dict[str, dict[str, Any]],
                       plot_cases: int) -> Path:
    """Write ``metrics.json``, ``report.md`` and ``plots/<family>.png`` into folder ``out`` atomically."""
    out = Path(out)
    with atomic_path(out) as tmp:
        (tmp / "plots").mkdir(parents=True)
        write_json(tmp / "metrics.json", metrics)
        plots = []
        if plot_cases:
            for family, drawing in drawings.items():
                plot_family(drawing, family, plot_cases, tmp / "plots" / f"{family}.png")
                plots.append(f"{family}.png")
        write_text(tmp / "report.md", render_report(metrics, plots))
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", action="append", default=[], metavar="SPEC",
                        help=spec_help(expert=True) + " (the cv and expert references join unless given or "
                             "left out with --no-cv / --no-expert)")
    parser.add_argument("--out", required=True, help="report folder to write (metrics.json, report.md, plots/)")
    parser.add_argument("--data", default=None,
                        help="samples folder the runs were trained on (only for runs whose config.json holds no "
                             "observation config)")
    parser.add_argument("--config", default=str(default_config_path("probes.yaml")),
                        help="probe config YAML (default: configs/probes.yaml)")
    parser.add_argument("--samples", type=positive_int, default=None, help="K sampled plans per case (num_samples)")
    parser.add_argument("--seed", type=seed_arg, default=None, help="sampling seed (overrides seed)")
    parser.add_argument("--no-cv", action="store_true", help="leave out the constant-velocity reference")
    parser.add_argument("--no-expert", action="store_true",
                        help="leave out the IDM/MOBIL expert reference (each case re-enacted in highway-env)")
    add_set_argument(parser, "speeds=[25.0]")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_runtime_argument(parser)


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    overrides += [f"num_samples={args.samples}"] if args.samples is not None else []
    overrides += [f"seed={args.seed}"] if args.seed is not None else []
    cfg = load_config(args.config, ProbesConfig, overrides)
    if not args.planner and args.no_cv and args.no_expert:
        raise ConfigError("nothing to probe: give --planner SPEC (or drop --no-cv / --no-expert)")
    planners = load_probe_planners(args.planner, args.data, not args.no_cv, None if args.no_expert else cfg.expert,
                                   args.runtime)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the batches are small; restored for whatever runs next in this process
    try:
        metrics, drawings = run_probes(planners, cfg, progress=not args.no_progress)
    finally:
        torch.set_num_threads(threads)
    out = write_probe_report(args.out, metrics, drawings, cfg.plot_cases)
    print(render_report(metrics, []).split("\n## Plots")[0])
    print(f"wrote {out}/metrics.json, report.md, plots/")
    return 0
