"""``drivebet data record-highway``: highway-env episodes driven by the expert, as a scene log.

Each episode is one scene: a fresh env reset with a seed derived from (``--seed``,
episode index), the expert installed as ego, then one frame per 10 Hz simulation step
with every vehicle's world-frame box, speed and lane. Agent ids are given in order of
first appearance (``road.vehicles`` order, so the recorded ego is agent 0 on the shipped
envs). An episode ends after ``duration_s``, when the expert crashes (recorded, with
``crashed``/``crash_frame``), or when the env's own termination fires (end of a merge).

With ``noise`` on (configs/highway-fast.yaml), short bursts offset the steering and
acceleration of the expert (or of every vehicle) and ``SceneMeta.perturbed`` records the
frames each burst produced (``data_tools.highway.noise``); the bursts have their own seed
(``noise_seed``), so turning them off gives the same traffic as before.

Episodes are independent tasks (``drivebet.parallel``: local processes or Ray with ``--backend
ray``), so the bytes written do not depend on ``--workers`` or the backend. The whole folder is
written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from highway_env.road.lane import StraightLane

from data_tools.highway.convert import lane_keys, road_from_env, vehicle_rows
from data_tools.highway.env import SIM_DT, SIM_HZ, check_env_config, check_env_id, make_env, step_simulation
from data_tools.highway.expert import ExpertConfig, install_expert
from data_tools.highway.noise import BurstInjector, NoiseConfig
from drivebet import parallel
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import DataError
from drivebet.io import atomic_path
from drivebet.scenelog import SceneMeta, agents_frame, write_scenes_index

SOURCE = "highway-env"


@dataclass
class CutInConfig:
    """Traffic that cuts in close: a share of the other vehicles change lanes with highway-env's MOBIL
    allowed to impose hard braking on their new follower (its default allows 2 m/s^2, so the recorded
    followers, expert or traffic, never brake for a close cut-in). Those vehicles are never ego
    candidates: their lane changes are not driving to learn from, their followers' reactions are."""

    fraction: float = 0.0               # share of the other vehicles, drawn per episode; 0 = off (same bytes)
    max_braking_imposed: float = 6.0    # m/s^2 their new follower may be made to brake (highway-env ACC_MAX)
    min_acc_gain: float = 0.0           # m/s^2 MOBIL incentive threshold (highway-env 0.2)
    politeness: float = 0.0             # MOBIL p (highway-env 0)
    # Scripted events by those vehicles (``CutInEvents``), per minute of an episode; 0 = none (same bytes).
    # MOBIL, even allowed 6 m/s^2, almost never cuts in closer than ~30 m (its IDM prediction of the
    # follower's braking for a 10-20 m cut-in is tens of m/s^2), so close cut-ins must be scripted.
    forced_per_min: float = 0.0         # forced lane changes in front of a non-cutting-in follower
    forced_gap_m: tuple[float, float] = (8.0, 30.0)      # bumper gap to that follower when the change starts
    forced_slower_mps: tuple[float, float] = (0.0, 6.0)  # the cutter's new target speed below the follower's
    # s, the cutter's lateral time constant for that change, drawn per event (highway-env's TAU_LATERAL: 0.6 s,
    # a 2 s lane change at up to ~5 m/s across; 3 s: ~1 m/s across 1 m into its move, as the cut_in probe and
    # slower human lane changes); equal ends: no draw (the same bytes as before this key)
    forced_lateral_tau_s: tuple[float, float] = (0.6, 0.6)
    # m/s, only followers already closing on the cutter by this much (follower minus cutter speed) are cut in on: a
    # slower car cutting in close, as the cut_in probe's (4 m/s); None: any (the same bytes as before this key)
    forced_closing_mps: tuple[float, float] | None = None
    brake_per_min: float = 0.0          # sudden slowdowns in front of a non-cutting-in follower
    brake_gap_m: tuple[float, float] = (5.0, 40.0)       # bumper gap to that follower
    brake_drop_mps: tuple[float, float] = (4.0, 10.0)    # drop of the target speed (IDM then brakes hard)

    def __post_init__(self) -> None:
        require(0.0 <= self.fraction <= 1.0, "cut_in.fraction", "must lie in [0, 1]")
        require(self.max_braking_imposed > 0, "cut_in.max_braking_imposed", "must be > 0 m/s^2")
        require(self.politeness >= 0, "cut_in.politeness", "must be >= 0")
        for name in ("forced_per_min", "brake_per_min"):
            rate = getattr(self, name)
            require(rate >= 0, f"cut_in.{name}", "must be >= 0")
            require(rate == 0 or self.fraction > 0, f"cut_in.{name}",
                    "needs cut_in.fraction > 0: the events are driven by the cutting-in vehicles")
        for name in ("forced_gap_m", "forced_slower_mps", "brake_gap_m", "brake_drop_mps", "forced_lateral_tau_s"):
            lo, hi = getattr(self, name)
            require(0 <= lo <= hi, f"cut_in.{name}", f"expected 0 <= low <= high, got {[lo, hi]}")
        require(self.forced_lateral_tau_s[0] > 0, "cut_in.forced_lateral_tau_s", "must be > 0 s")
        require(self.forced_closing_mps is None or self.forced_closing_mps[0] <= self.forced_closing_mps[1],
                "cut_in.forced_closing_mps", f"expected low <= high or null, got {self.forced_closing_mps}")

    @property
    def events(self) -> bool:
        return self.forced_per_min > 0 or self.brake_per_min > 0

    @property
    def enabled(self) -> bool:
        return self.fraction > 0.0


@dataclass
class HighwayRecordConfig:
    """What to record: the env, its config overrides, episode length and the expert's ranges."""

    env_id: str = "highway-v0"
    env_config: dict[str, Any] = field(default_factory=dict)  # overrides of the env's default_config()
    duration_s: float = 40.0  # s of simulated driving per episode (frames = duration_s * 10 + 1)
    min_candidate_s: float = 8.0  # s a vehicle must be present to serve as ego (history + future)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    noise: NoiseConfig = field(default_factory=NoiseConfig)  # perturbation bursts (recovery data); off by default
    # m/s: every other vehicle's speed and IDM target speed drawn uniformly from [low, high] at reset (faster
    # traffic than highway-env's 0.7-0.8 x the 30 m/s limit); None: the env's own
    traffic_speed: tuple[float, float] | None = None
    cut_in: CutInConfig = field(default_factory=CutInConfig)
    # s: every vehicle (the expert and traffic) also counts another as in its lane (its IDM leader or follower, MOBIL's
    # gaps) when that one's offset from the lane's centre, moved on at its speed across the lane for this long, lies
    # in the lane (``anticipate_cut_ins``): followers brake for a car moving in before it crosses, for what an
    # observer sees (a drift as much as a lane change); 0: highway-env's rule alone (a car counts once its centre is
    # less than 1 m outside the lane's edge; the same bytes as before this key)
    anticipate_s: float = 0.0

    def __post_init__(self) -> None:
        check_env_id(self.env_id)
        check_env_config(self.env_id, self.env_config)
        if self.traffic_speed is not None:
            lo, hi = self.traffic_speed
            require(0 < lo <= hi, "traffic_speed", f"expected 0 < low <= high m/s, got {[lo, hi]}")
        require(self.duration_s >= SIM_DT, "duration_s", f"must be >= {SIM_DT} s (one frame)")
        require(self.min_candidate_s >= 0, "min_candidate_s", "must be >= 0")
        require(self.anticipate_s >= 0, "anticipate_s", "must be >= 0 s")


def scene_id_of(env_id: str, run_seed: int, episode: int) -> str:
    """``hw-<env>-<seed>-<episode:04d>``, e.g. ``hw-highway-v0-0-0003``."""
    return f"hw-{env_id}-{run_seed}-{episode:04d}"


def episode_seeds(run_seed: int, episode: int) -> tuple[int, int]:
    """(env seed, expert seed) of one episode: a deterministic function of (run seed, episode index)."""
    env_seed, expert_seed = np.random.SeedSequence([run_seed, episode]).generate_state(2)
    return int(env_seed), int(expert_seed)


def noise_seed(run_seed: int, episode: int) -> int:
    """Seed of one episode's perturbation bursts (a stream of its own: recordings without noise keep their bytes)."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(3)[2])


def traffic_seed(run_seed: int, episode: int) -> int:
    """Seed of one episode's traffic speeds (``traffic_speed``; a stream of its own, as ``noise_seed``)."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(4)[3])


def cut_in_seed(run_seed: int, episode: int) -> int:
    """Seed of the draw of one episode's cutting-in vehicles (``cut_in``; a stream of its own)."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(5)[4])


def events_seed(run_seed: int, episode: int) -> int:
    """Seed of one episode's scripted cut-ins and slowdowns (``CutInEvents``; a stream of its own)."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(6)[5])


def make_cutting_in(vehicles: list, cfg: CutInConfig, rng: np.random.Generator) -> list:
    """Draw each of ``vehicles`` with probability ``cfg.fraction`` and give the drawn ones the aggressive
    MOBIL parameters (instance attributes shadowing IDMVehicle's class constants); returns them."""
    drawn = [v for v, u in zip(vehicles, rng.random(len(vehicles)), strict=True) if u < cfg.fraction]
    for v in drawn:
        v.LANE_CHANGE_MAX_BRAKING_IMPOSED = cfg.max_braking_imposed
        v.LANE_CHANGE_MIN_ACC_GAIN = cfg.min_acc_gain
        v.POLITENESS = cfg.politeness
    return drawn


MIN_EVENT_TARGET_SPEED = 5.0  # m/s: no event sets a target speed below this (a standstill is no highway)


class CutInEvents:
    """Scripted close cut-ins and sudden slowdowns by the cutting-in vehicles (``CutInConfig`` rates).

    Before each simulation step each kind fires with probability rate x dt / 60. A forced cut-in
    picks, uniformly among every (cutting-in vehicle keeping its lane, side lane, follower there that
    is not a cutting-in vehicle, bumper gap in ``forced_gap_m``), one and sets that vehicle's target
    lane to the follower's and its target speed ``forced_slower_mps`` below the follower's speed:
    highway-env's lane-change controller then steers it across (about 1 m/s laterally) and its IDM
    slows it, while the follower reacts as it would to any car entering its lane. A slowdown picks a
    cutting-in vehicle with such a follower behind it in its own lane (gap ``brake_gap_m``) and lowers
    its target speed by ``brake_drop_mps`` (its IDM brakes at up to 6 m/s^2). ``log`` lists every event.
    """

    def __init__(self, cfg: CutInConfig, cutting_in: list, rng: np.random.Generator):
        self.cfg, self.pool, self.rng = cfg, cutting_in, rng
        self.log: list[dict[str, Any]] = []

    @staticmethod
    def _gap(front: Any, rear: Any) -> float:
        """Bumper gap, m, along ``rear``'s lane from ``rear`` to ``front``."""
        return float(rear.lane_distance_to(front) - 0.5 * (front.LENGTH + rear.LENGTH))

    def _options(self, road: Any, side: bool, gaps: tuple[float, float],
                 closing: tuple[float, float] | None = None) -> list[tuple[Any, Any, Any, float]]:
        """(vehicle, lane index, follower, bumper gap) an event may use now (``closing``: only followers faster
        than the vehicle by that much, m/s)."""
        pool = {id(v) for v in self.pool}
        out = []
        for v in self.pool:
            if v.crashed or v.lane_index != v.target_lane_index:
                continue
            lanes = road.network.side_lanes(v.lane_index) if side else [v.lane_index]
            for lane in lanes:
                _, follower = road.neighbour_vehicles(v, lane)
                if follower is None or id(follower) in pool or follower.crashed:
                    continue
                if closing is not None and not closing[0] <= follower.speed - v.speed <= closing[1]:
                    continue
                gap = self._gap(v, follower)
                if gaps[0] <= gap <= gaps[1]:
                    out.append((v, lane, follower, gap))
        return out

    def step(self, road: Any, frame: int, agent_of: dict[int, int]) -> None:
        """Maybe fire each kind of event before the simulation step that produces ``frame``."""
        c = self.cfg
        for kind, rate in (("cut_in", c.forced_per_min), ("slowdown", c.brake_per_min)):
            if rate <= 0:
                continue
            u, pick, amount = self.rng.random(3)
            if u >= rate * SIM_DT / 60.0:
                continue
            cut = kind == "cut_in"
            options = self._options(road, cut, c.forced_gap_m if cut else c.brake_gap_m,
                                    c.forced_closing_mps if cut else None)
            if not options:
                continue
            v, lane, follower, gap = options[min(int(pick * len(options)), len(options) - 1)]
            lo, hi = c.forced_slower_mps if cut else c.brake_drop_mps
            delta = lo + amount * (hi - lo)
            extra = {}
            if cut:
                v.target_lane_index = lane
                v.target_speed = max(float(follower.speed) - delta, MIN_EVENT_TARGET_SPEED)
                t_lo, t_hi = c.forced_lateral_tau_s
                if t_hi > t_lo:  # this car's lateral gain from now on (an instance attribute over the class's)
                    tau = t_lo + self.rng.random() * (t_hi - t_lo)
                    v.KP_LATERAL = 1.0 / tau
                    extra["lateral_tau_s"] = round(tau, 3)
            else:
                v.target_speed = max(float(v.target_speed) - delta, MIN_EVENT_TARGET_SPEED)
            self.log.append({"frame": frame, "kind": kind, "agent": agent_of[id(v)], "follower": agent_of[id(follower)],
                             "gap_m": round(gap, 3), "target_speed": round(float(v.target_speed), 3), **extra})


def anticipate_cut_ins(road: Any, horizon_s: float) -> None:
    """Make ``road.neighbour_vehicles`` (every IDM's leader and MOBIL's gaps) also count a vehicle predicted to be in
    the lane asked about ``horizon_s`` s from now (``anticipate_s``)."""
    road.neighbour_vehicles = partial(_neighbours_anticipating, road, horizon_s)


def _neighbours_anticipating(road: Any, horizon_s: float, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
    """(leader, follower) of ``vehicle`` in ``lane_index`` (default its own): highway-env's answer, or a vehicle
    whose offset from that lane's centre, moved on ``horizon_s`` s at its speed across the lane, lies within the
    lane's half width, if that one is nearer along the lane."""
    front, rear = type(road).neighbour_vehicles(road, vehicle, lane_index)
    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return front, rear
    lane = road.network.get_lane(lane_index)
    s = lane.local_coordinates(vehicle.position)[0]
    s_front = np.inf if front is None else lane.local_coordinates(front.position)[0]
    s_rear = -np.inf if rear is None else lane.local_coordinates(rear.position)[0]
    for v in _near_lane(road.vehicles, lane, s_rear, s_front):
        if v is vehicle or v is front or v is rear:
            continue
        s_v, lat_v = lane.local_coordinates(v.position)
        half = 0.5 * lane.width_at(s_v)
        if not (s_rear < s_v < s_front) or abs(lat_v) > 3.0 * half:
            continue
        across = v.speed * np.sin(v.heading - lane.heading_at(s_v))
        if abs(lat_v + horizon_s * across) > half:
            continue
        if s_v >= s:
            front, s_front = v, s_v
        else:
            rear, s_rear = v, s_v
    return front, rear


def _near_lane(vehicles: list, lane: Any, lo: float, hi: float) -> list:
    """Those of ``vehicles`` (in order) that may lie between ``lo`` and ``hi`` m along ``lane`` and within 1.5 widths
    of its centre: on a straight lane one projection of all positions at once, kept with 1 mm to spare (the caller
    tests each exactly, with the lane's own ``local_coordinates``); on any other lane all of them."""
    if not isinstance(lane, StraightLane) or not vehicles:
        return vehicles
    d = np.array([v.position for v in vehicles]) - lane.start
    s, lat = d @ lane.direction, d @ lane.direction_lateral
    keep = (s > lo - 1e-3) & (s < hi + 1e-3) & (np.abs(lat) <= 1.5 * lane.width + 1e-3)
    return [vehicles[i] for i in np.flatnonzero(keep)]


def set_traffic_speed(vehicles: list, speeds: tuple[float, float], rng: np.random.Generator) -> None:
    """Give every vehicle of ``vehicles`` a speed and IDM target speed drawn uniformly from ``speeds`` m/s."""
    for v, speed in zip(vehicles, rng.uniform(*speeds, size=len(vehicles)), strict=True):
        v.speed = v.target_speed = float(speed)


def record_episode(cfg: HighwayRecordConfig, run_seed: int, episode: int) -> tuple[SceneMeta, pd.DataFrame]:
    """Simulate one episode with the expert ego; return its metadata and scene-log agent table."""
    env_seed, expert_seed = episode_seeds(run_seed, episode)
    env = make_env(cfg.env_id, cfg.env_config, env_seed)
    ego = install_expert(env, np.random.default_rng(expert_seed), cfg.expert)
    road = env.unwrapped.road
    if cfg.anticipate_s > 0:
        anticipate_cut_ins(road, cfg.anticipate_s)
    others = [v for v in road.vehicles if v is not ego]
    if cfg.traffic_speed is not None:
        set_traffic_speed(others, cfg.traffic_speed, np.random.default_rng(traffic_seed(run_seed, episode)))
    cutting_in = (make_cutting_in(others, cfg.cut_in, np.random.default_rng(cut_in_seed(run_seed, episode)))
                  if cfg.cut_in.enabled else [])
    lane_id_of = {key: i for i, key in enumerate(lane_keys(road))}
    agent_of: dict[int, int] = {}  # id(vehicle) -> agent id; vehicles live the whole episode, so ids are not reused
    frames: list[dict[str, np.ndarray]] = []
    end, crash_frame = "duration", -1
    bursts = BurstInjector(cfg.noise, np.random.default_rng(noise_seed(run_seed, episode)), SIM_DT)
    perturbed = [ego] if cfg.noise.vehicles == "ego" else road.vehicles
    events = (CutInEvents(cfg.cut_in, cutting_in, np.random.default_rng(events_seed(run_seed, episode)))
              if cfg.cut_in.events else None)
    for frame in range(round(cfg.duration_s * SIM_HZ) + 1):
        if events is not None and frame > 0:  # every vehicle on the road has its id from the frame before
            events.step(road, frame, agent_of)
        perturb = partial(bursts.perturb, perturbed, frame) if cfg.noise.enabled else None
        terminated = frame > 0 and step_simulation(env, perturb)
        vehicles = road.vehicles
        cols = vehicle_rows(vehicles, lane_id_of)
        cols["agent_id"] = np.array([agent_of.setdefault(id(v), len(agent_of)) for v in vehicles], dtype=np.int32)
        cols["frame"] = np.full(len(vehicles), frame, dtype=np.int32)
        frames.append(cols)
        if ego.crashed:
            end, crash_frame = "crash", frame
            break
        if terminated:
            end = "terminated"
            break
    env.close()
    columns = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    columns["t"] = columns["frame"] * SIM_DT
    scene_id = scene_id_of(cfg.env_id, run_seed, episode)
    ego_id = agent_of[id(ego)]
    # Another vehicle that crashed is no example of driving; the recorded ego always stays a candidate.
    # Neither is a cutting-in vehicle (``cut_in``): its lane changes break the expert's safety rule on purpose.
    cut_ids = sorted(agent_of[id(v)] for v in cutting_in)
    excluded = {agent_of[id(v)] for v in road.vehicles if v.crashed and v is not ego} | set(cut_ids)
    present = np.bincount(columns["agent_id"], minlength=len(agent_of))
    long_enough = np.flatnonzero(present >= round(cfg.min_candidate_s * SIM_HZ) + 1)
    candidates = sorted({ego_id} | {int(a) for a in long_enough if a not in excluded})
    meta = SceneMeta(
        scene_id=scene_id, source=SOURCE, dt=SIM_DT, n_frames=len(frames), road=road_from_env(road),
        ego_candidates=candidates, seed=env_seed, recorded_ego=ego_id, crashed=bool(ego.crashed),
        crash_frame=crash_frame,
        perturbed={agent_of[key]: iv for key, iv in bursts.intervals.items()},
        generator={"config": to_dict(cfg), "run_seed": run_seed, "episode": episode, "env_seed": env_seed,
                   "expert_seed": expert_seed, **({"noise_seed": noise_seed(run_seed, episode)}
                                                  if cfg.noise.enabled else {}),
                   **({"traffic_seed": traffic_seed(run_seed, episode)} if cfg.traffic_speed is not None else {}),
                   **({"cut_in_seed": cut_in_seed(run_seed, episode),
                       "cutting_in": cut_ids} if cfg.cut_in.enabled else {}),
                   **({"events_seed": events_seed(run_seed, episode), "events": events.log} if events is not None
                      else {})},
        extra={"expert": ego.params.to_json(), "expert_lane_changes": dict(ego.stats), "end": end},
    )
    return meta, agents_frame(columns, scene_id)


def record_highway(cfg: HighwayRecordConfig, episodes: int, seed: int, out: str | Path, workers: int = 1,
                   progress: bool = True, backend: parallel.Backend | None = None) -> list[SceneMeta]:
    """Record ``episodes`` episodes into scene-log folder ``out`` (replaced atomically); return their metas.

    One task per episode on ``backend`` (default: ``workers`` local 'spawn' processes); this
    process writes each episode's table as it comes back, in episode order, so the files are
    the same for any backend and worker count. Episodes that fail twice are left out, then
    ``drivebet.parallel.TasksFailed`` names them (the folder holds the others).
    """
    backend = backend or parallel.Backend("local", workers)
    out = Path(out)
    if out.exists() and not (out.is_dir() and ((out / "scenes.json").is_file() or not any(out.iterdir()))):
        raise DataError(f"{out}: exists and is not a scene-log folder; refusing to replace it")
    tasks = [parallel.Task(scene_id_of(cfg.env_id, seed, ep), record_episode, (cfg, seed, ep)) for ep in range(episodes)]
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        metas, failures = parallel.write_scene_outcomes(
            parallel.run_tasks(tasks, backend, "record-highway", "episode", progress), tmp, "episode")
        write_scenes_index(tmp, metas)
    parallel.raise_failures("episode(s)", failures)
    return metas


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(default_config_path("highway.yaml")),
                        help="recording config YAML (default: configs/highway.yaml)")
    parser.add_argument("--episodes", type=positive_int, default=10, help="number of episodes = scenes (default 10)")
    parser.add_argument("--seed", type=seed_arg, default=0, help="run seed; episode seeds derive from it (default 0)")
    parser.add_argument("--out", default="out/highway", help="output scene-log folder (default out/highway)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="worker processes (or local Ray CPUs); output is identical for any value (default 1)")
    parallel.add_backend_arguments(parser, "episode")
    add_set_argument(parser, "env_config.vehicles_count=20")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, HighwayRecordConfig, args.overrides)
    metas = record_highway(cfg, args.episodes, args.seed, args.out, backend=parallel.backend_from_args(args))
    frames = sum(m.n_frames for m in metas)
    left = sum(m.extra["expert_lane_changes"]["left"] for m in metas)
    right = sum(m.extra["expert_lane_changes"]["right"] for m in metas)
    crashes = sum(m.crashed for m in metas)
    print(f"wrote {len(metas)} scenes ({frames} frames, {frames * SIM_DT / 60:.1f} min of expert driving, "
          f"{left} left / {right} right lane changes, {crashes} crashes) to {args.out}")
    return 0
