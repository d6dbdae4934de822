"""``drivebet data record-highway``: highway-env episodes driven by the expert, as a scene log.

Each episode is one scene: a fresh env reset with a seed derived from (``--seed``,
episode index), the expert installed as ego, then one frame per 10 Hz simulation step
with every vehicle's world-frame box, speed and lane, and every static obstacle of ``road.objects``
(``agent_type`` static, speed 0; never an ego candidate), and each vehicle's refused lane-change wish
(``refused_wish``: the expert's, ``ExpertVehicle.refused_wish``; 0 for highway-env's own traffic and the
obstacles, which log none). Agent ids are given in order of
first appearance (``road.vehicles`` order, then the objects, so the recorded ego is agent 0 on the
shipped envs). An episode ends after ``duration_s``, when the expert crashes (recorded, with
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

from data_tools.highway.convert import lane_keys, road_agents, road_from_env, static_objects, vehicle_rows
from data_tools.highway.cut_ins import CutInConfig, CutInEvents, anticipate_cut_ins, make_cutting_in
from data_tools.highway.env import SIM_DT, SIM_HZ, check_env_config, check_env_id, make_env, step_simulation
from data_tools.highway.expert import ExpertConfig, ExpertVehicle, install_expert
from data_tools.highway.noise import BurstInjector, NoiseConfig
from drivebet import parallel
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import DataError
from drivebet.io import atomic_path
from drivebet.scenelog import REFUSED_NONE, SceneMeta, agents_frame, write_scenes_index

SOURCE = "highway-env"
# env config keys that count things: ``env_ranges`` draws them as integers
INTEGER_ENV_KEYS = frozenset({"lanes_count", "vehicles_count", "controlled_vehicles", "initial_lane_id"})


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
    # per-episode draws of env config keys, uniform in [low, high] and applied over ``env_config`` (integers for the
    # env's integer keys): e.g. {lanes_count: [2, 5], vehicles_density: [0.5, 2.5]} records every lane count and
    # density in one run; drawn from a seed stream of their own (``env_draw_seed``); {}: none
    env_ranges: dict[str, list[float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        check_env_id(self.env_id)
        check_env_config(self.env_id, self.env_config)
        for key, span in self.env_ranges.items():
            require(isinstance(span, (list, tuple)) and len(span) == 2
                    and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in span),
                    f"env_ranges.{key}", f"expected [low, high], got {span!r}")
            require(span[0] <= span[1], f"env_ranges.{key}", f"expected low <= high, got {list(span)}")
            check_env_config(self.env_id, {key: span[0]}, "env_ranges")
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




def env_draw_seed(run_seed: int, episode: int) -> int:
    """Seed of one episode's draws of ``env_ranges`` (a stream of its own)."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(7)[6])


def drawn_env_config(cfg: HighwayRecordConfig, run_seed: int, episode: int) -> dict[str, Any]:
    """``env_config`` with this episode's draws of ``env_ranges`` over it (``INTEGER_ENV_KEYS`` drawn as integers,
    both bounds included)."""
    if not cfg.env_ranges:
        return cfg.env_config
    rng = np.random.default_rng(env_draw_seed(run_seed, episode))
    drawn = {}
    for key, (lo, hi) in sorted(cfg.env_ranges.items()):
        if key in INTEGER_ENV_KEYS:
            drawn[key] = int(rng.integers(round(lo), round(hi) + 1))
        else:
            drawn[key] = round(float(rng.uniform(lo, hi)), 6)
    return {**cfg.env_config, **drawn}


def set_traffic_speed(vehicles: list, speeds: tuple[float, float], rng: np.random.Generator) -> None:
    """Give every vehicle of ``vehicles`` a speed and IDM target speed drawn uniformly from ``speeds`` m/s."""
    for v, speed in zip(vehicles, rng.uniform(*speeds, size=len(vehicles)), strict=True):
        v.speed = v.target_speed = float(speed)


def record_episode(cfg: HighwayRecordConfig, run_seed: int, episode: int) -> tuple[SceneMeta, pd.DataFrame]:
    """Simulate one episode with the expert ego; return its metadata and scene-log agent table."""
    env_seed, expert_seed = episode_seeds(run_seed, episode)
    env_config = drawn_env_config(cfg, run_seed, episode)
    env = make_env(cfg.env_id, env_config, env_seed)
    ego = install_expert(env, np.random.default_rng(expert_seed), cfg.expert)
    road = env.unwrapped.road
    if cfg.anticipate_s > 0:
        anticipate_cut_ins(road, cfg.anticipate_s)
    others = [v for v in road.vehicles if v is not ego]
    if cfg.traffic_speed is not None:
        set_traffic_speed(others, cfg.traffic_speed, np.random.default_rng(traffic_seed(run_seed, episode)))
    cutting_in = (make_cutting_in(others, cfg.cut_in, np.random.default_rng(cut_in_seed(run_seed, episode)))
                  if cfg.cut_in.enabled else [])
    bursts = BurstInjector(cfg.noise, np.random.default_rng(noise_seed(run_seed, episode)), SIM_DT)
    events = (CutInEvents(cfg.cut_in, cutting_in, np.random.default_rng(events_seed(run_seed, episode)))
              if cfg.cut_in.events else None)
    frames, agent_of, end, crash_frame = _drive(env, ego, cfg, bursts, events)
    env.close()
    columns = {k: np.concatenate([f[k] for f in frames]) for k in frames[0]}
    columns["t"] = columns["frame"] * SIM_DT
    scene_id = scene_id_of(cfg.env_id, run_seed, episode)
    ego_id = agent_of[id(ego)]
    cut_ids = sorted(agent_of[id(v)] for v in cutting_in)
    meta = SceneMeta(
        scene_id=scene_id, source=SOURCE, dt=SIM_DT, n_frames=len(frames), road=road_from_env(road),
        ego_candidates=_ego_candidates(cfg, road, ego, agent_of, cut_ids, columns["agent_id"]), seed=env_seed,
        recorded_ego=ego_id, crashed=bool(ego.crashed), crash_frame=crash_frame,
        perturbed={agent_of[key]: iv for key, iv in bursts.intervals.items()},
        generator=_generator(cfg, run_seed, episode, env_seed, expert_seed, cut_ids, events, env_config),
        extra={"expert": ego.params.to_json(), "expert_lane_changes": dict(ego.stats), "end": end},
    )
    return meta, agents_frame(columns, scene_id)


def _drive(env: Any, ego: Any, cfg: HighwayRecordConfig, bursts: BurstInjector, events: CutInEvents | None
           ) -> tuple[list[dict[str, np.ndarray]], dict[int, int], str, int]:
    """Step the episode to its end, one frame per 10 Hz step: (per frame the vehicles' columns, agent id by
    ``id(vehicle)``, why it ended: duration / crash / terminated, the ego's crash frame or -1)."""
    road = env.unwrapped.road
    lane_id_of = {key: i for i, key in enumerate(lane_keys(road))}
    agent_of: dict[int, int] = {}  # id(vehicle) -> agent id; vehicles live the whole episode, so ids are not reused
    frames: list[dict[str, np.ndarray]] = []
    end, crash_frame = "duration", -1
    perturbed = [ego] if cfg.noise.vehicles == "ego" else road.vehicles
    for frame in range(round(cfg.duration_s * SIM_HZ) + 1):
        if events is not None and frame > 0:  # every vehicle on the road has its id from the frame before
            events.step(road, frame, agent_of)
        perturb = partial(bursts.perturb, perturbed, frame) if cfg.noise.enabled else None
        terminated = frame > 0 and step_simulation(env, perturb)
        vehicles = road_agents(road)
        cols = vehicle_rows(vehicles, lane_id_of)
        cols["agent_id"] = np.array([agent_of.setdefault(id(v), len(agent_of)) for v in vehicles], dtype=np.int32)
        cols["frame"] = np.full(len(vehicles), frame, dtype=np.int32)
        cols["refused_wish"] = refused_wishes(vehicles) if frame > 0 else np.zeros(len(vehicles), np.int8)
        frames.append(cols)
        if ego.crashed:
            end, crash_frame = "crash", frame
            break
        if terminated:
            end = "terminated"
            break
    return frames, agent_of, end, crash_frame


def refused_wishes(vehicles: list) -> np.ndarray:
    """(N,) int8 scene-log ``refused_wish`` of road agents after a step: an ``ExpertVehicle``'s decision of that
    step (0 none, 1 left, 2 right); 0 for any other vehicle or object."""
    return np.array([getattr(v, "refused_wish", REFUSED_NONE) if isinstance(v, ExpertVehicle) else REFUSED_NONE
                     for v in vehicles], dtype=np.int8)


def _ego_candidates(cfg: HighwayRecordConfig, road: Any, ego: Any, agent_of: dict[int, int], cut_ids: list[int],
                    agent_ids: np.ndarray) -> list[int]:
    """The agents present ``min_candidate_s`` or longer (rows ``agent_ids``, one per agent and frame), the recorded
    ego always: another vehicle that crashed is no example of driving, nor is a cutting-in vehicle (``cut_in``):
    its lane changes break the expert's safety rule on purpose; a static obstacle never drives."""
    ego_id = agent_of[id(ego)]
    excluded = ({agent_of[id(v)] for v in road.vehicles if v.crashed and v is not ego} | set(cut_ids)
                | {agent_of[id(o)] for o in static_objects(road)})
    present = np.bincount(agent_ids, minlength=len(agent_of))
    long_enough = np.flatnonzero(present >= round(cfg.min_candidate_s * SIM_HZ) + 1)
    return sorted({ego_id} | {int(a) for a in long_enough if a not in excluded})


def _generator(cfg: HighwayRecordConfig, run_seed: int, episode: int, env_seed: int, expert_seed: int,
               cut_ids: list[int], events: CutInEvents | None, env_config: dict[str, Any]) -> dict[str, Any]:
    """``SceneMeta.generator``: the config and every seed that drew the episode, the drawn env keys (of
    ``env_config``, the episode's), the cutting-in vehicles and the scripted events' log (keys only for what is
    turned on)."""
    return {"config": to_dict(cfg), "run_seed": run_seed, "episode": episode, "env_seed": env_seed,
            "expert_seed": expert_seed, **({"noise_seed": noise_seed(run_seed, episode)} if cfg.noise.enabled else {}),
            **({"traffic_seed": traffic_seed(run_seed, episode)} if cfg.traffic_speed is not None else {}),
            **({"env_draw_seed": env_draw_seed(run_seed, episode),
                "env_drawn": {k: env_config[k] for k in sorted(cfg.env_ranges)}}
               if cfg.env_ranges else {}),
            **({"cut_in_seed": cut_in_seed(run_seed, episode), "cutting_in": cut_ids} if cfg.cut_in.enabled else {}),
            **({"events_seed": events_seed(run_seed, episode), "events": events.log} if events is not None else {})}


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
