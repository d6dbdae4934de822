"""``drivebet data dagger``: expert labels at the states a learned planner visits (DAgger).

The planner of ``--planner SPEC`` (a run, ``NAME=RUN`` or ``cv``) drives highway-env episodes (of ``--env``,
or of a scenario of the suite with ``--scenario``: its road, traffic and scripted hazards) through
the closed-loop harness (``eval.closed_loop.harness.run_episode``, the same seeds, observation builder and plan
tracker as ``eval closed-loop``). Every ``--label-every-s`` of driving, once the ego has
``history_s`` of track, the simulation is copied (``copy.deepcopy`` of the env: road, every
vehicle, random state), the copy's ego is replaced by the IDM/MOBIL expert in the same pose
and speed (``data_tools.highway.expert.install_expert``, the closed-loop config's ``expert``
ranges) and the copy is driven ``future_s`` forward, every vehicle reacting to the expert; a scenario's
hazards are copied with the road and go on acting in the branch (a cut-in still to come cuts in, a braking
leader keeps braking), so the expert answers the hazard the planner faced.

Each branch is one scene of a scene log in the existing format (source ``"dagger"``): the
last ``history_s`` of the planner's own driving (frames 0 .. H, H = history_s / dt, the
observation's history), then the expert's ``future_s`` (frames H+1 .., the target horizon). The ego is the only ego candidate and frames 0 .. H are
its ``perturbed`` frames (driving that is not the expert's), so ``data build`` keeps exactly
the anchor at frame H: the planner's state as observation, the expert's recovery as target.
A branch whose expert crashes is kept with ``crashed`` / ``crash_frame`` (no sample, as in
recordings). The expert's frames carry its ``refused_wish`` (a lane change it wants and refuses as unsafe; 0 in
the planner's frames), as the recordings do, so a build with ``refused_wish_commands`` turns a labelling
expert's refused wish at the branch into a told-left / right sample whose target keeps the lane - on the
planner's own states. A labeller that may change lanes (not ``--keep-lane``) gives no label where its expert
stands (< ``STANDING_MPS``) in its lane the whole branch: highway-env's IDM / MOBIL does not pull out from a
standstill (no lane change below 1 m/s), so behind a stopped car it would teach standing where passing is the
answer; a keep-lane labeller's standing is its answer and is kept. With drawn route commands (``--set
route.draw_rate=R`` and a ``+route`` planner: ``eval.closed_loop.route``) the planner is told left / right of its
own accord, beside a free lane or a blocked one, and a branch taken while it is told one starts its expert with a
wish to that side (``wish_patience_s``): it changes lanes where MOBIL's safety rule lets it - a told-left / right
sample that changes - and refuses where not - a refused wish, so a told-left / right sample that keeps its lane.
Same ``--seed``, same bytes; episodes are independent tasks (``drivebet.parallel``:
``--workers`` local processes or ``--backend ray``), written in episode order by this process.

    drivebet data dagger --planner runs/vqbet --episodes 20 --seed 2000 --out data/dagger1
    drivebet data build --logs data/highway data/dagger1 --out data/samples_dagger1
    drivebet data dagger --planner runs/vqbet --scenario hard-brake --episodes 40 --seed 2100 --out data/dagger_hb
    drivebet data dagger --planner runs/vqbet --scenario stopped-car --keep-lane --episodes 30 --seed 2200 --out data/dagger_keep
"""

from __future__ import annotations

import argparse
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from data_tools.highway.convert import lane_keys, road_agents, road_from_env, vehicle_rows
from data_tools.highway.cut_ins import anticipate_cut_ins
from data_tools.highway.env import SIM_DT, SIM_HZ, SUPPORTED_ENVS
from data_tools.highway.expert import LEFT as EXPERT_LEFT
from data_tools.highway.expert import RIGHT as EXPERT_RIGHT
from data_tools.highway.expert import ExpertConfig, install_expert
from data_tools.highway.record import episode_seeds, refused_wishes
from drivebet import parallel
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.io import atomic_path
from drivebet.scenelog import SceneMeta, agents_frame, write_scenes_index
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec, cached_driver
from eval.closed_loop.harness import run_episode, source_of
from eval.closed_loop.route import LEFT, RIGHT
from eval.closed_loop.world import HighwaySource
from eval.planner_spec import parse_planner_spec, spec_help
from eval.scenarios.config import load_scenario

SOURCE = "dagger"
WISH_OF_COMMAND = {LEFT: EXPERT_LEFT, RIGHT: EXPERT_RIGHT}      # a drawn command -> the labelling expert's wish
STANDING_MPS = 1.0          # m/s: highway-env's vehicles change lanes only above this speed


def stands(df: pd.DataFrame, ego_id: int, first: int) -> bool:
    """Whether the ego of a branch scene ``df`` stands (< ``STANDING_MPS``) in one lane from frame ``first`` on."""
    ego = df[(df["agent_id"] == ego_id) & (df["frame"] >= first)]
    return bool(len(ego)) and bool((ego["speed"] < STANDING_MPS).all()) and ego["lane_id"].nunique() == 1


def dagger_seed(run_seed: int, episode: int) -> int:
    """Seed of one episode's labelling experts (parameters and lane-change wishes)."""
    return int(np.random.SeedSequence([run_seed, episode]).generate_state(4)[3])


class _Frames:
    """Scene-log columns of the agents of one road (vehicles, static obstacles), one dict per frame, with stable
    agent ids."""

    def __init__(self, road, agent_of: dict[Any, int]):
        self.lane_id_of = {key: i for i, key in enumerate(lane_keys(road))}
        # vehicle -> agent id, keyed by the vehicle itself (identity hash): the dict holds every vehicle it numbered,
        # so one taken off the road mid-episode (a hazard clearing room) is never freed and its address reused by a
        # later one - keyed by id(vehicle), that one took the removed one's agent id (a teleporting agent, and bytes
        # that depended on the allocator)
        self.agent_of = agent_of
        self.next_id = max(agent_of.values(), default=-1) + 1

    def rows(self, vehicles: list) -> dict[str, np.ndarray]:
        """``vehicle_rows`` of ``vehicles`` plus their agent ids (a vehicle seen first gets the next id) and
        refused wishes (``refused_wishes``: the labelling expert's in a branch; 0 for the planner and traffic)."""
        for v in vehicles:
            if v not in self.agent_of:
                self.agent_of[v] = self.next_id
                self.next_id += 1
        cols = vehicle_rows(vehicles, self.lane_id_of)
        cols["agent_id"] = np.array([self.agent_of[v] for v in vehicles], dtype=np.int32)
        cols["refused_wish"] = refused_wishes(vehicles)
        return cols


def since_lane_change(history: list[dict[str, np.ndarray]], ego_id: int, free_s: float) -> float:
    """Seconds since the ego's lane id last changed in ``history`` (frames SIM_DT apart, the branch state
    last), or ``free_s`` when it kept one lane throughout: what the labelling expert's lane-change timer
    (``ExpertVehicle.since_change``) would read had it driven those frames itself. Without it a fresh
    expert may start a change at once, right after the planner finished one, which no recording shows."""
    lanes = [r["lane_id"][r["agent_id"] == ego_id] for r in history]
    lanes = [int(x[0]) if len(x) else None for x in lanes]
    for k in range(len(lanes) - 1, 0, -1):
        if lanes[k] != lanes[k - 1]:
            return (len(lanes) - 1 - k) * SIM_DT
    return free_s


def branch_scene(world, history: list[dict[str, np.ndarray]], frames: _Frames, expert_cfg: ExpertConfig,
                 rng: np.random.Generator, n_future: int, scene_id: str,
                 anticipate_s: float = 0.0, wish: int = 0) -> tuple[SceneMeta, pd.DataFrame]:
    """One labelled scene: ``history`` (the planner's last frames, the branch state last), then the expert
    driving ``n_future`` steps from a deep copy of ``world``'s env and its scripted events (copied together,
    so an event's vehicles are the copy's and it acts on every step of the branch as in the episode); the
    original world is not touched. With
    ``anticipate_s`` > 0 every vehicle of the copy, the expert included, also counts a car predicted in its
    lane within that many s (``record-highway``'s ``anticipate_s``: label with the rule the recordings' teacher
    drove by). ``wish`` (the expert's LEFT / RIGHT, 0 none): the expert starts wishing that lane change, as if it
    had drawn it (module docstring). The scene's ``seed`` and ``generator`` are left for the caller."""
    base = world.env
    ego_id = frames.agent_of[base.vehicle]
    branch = world.branch()
    sim = branch.env
    if anticipate_s > 0:
        anticipate_cut_ins(sim.road, anticipate_s)
    # the copy's vehicles keep their agent ids: same list order as the original's at the branch
    ids = {c: frames.agent_of[v] for c, v in zip(road_agents(sim.road), road_agents(base.road), strict=True)}
    expert = install_expert(sim, rng, expert_cfg)
    expert.since_change = timer = since_lane_change(history, ego_id, expert_cfg.min_interval_s)
    if wish:
        expert.wish = (int(wish), expert.clock + expert_cfg.wish_patience_s)
        expert.stats["wishes"] += 1
    ids[expert] = ego_id                   # the replaced ego copy stays a key: held, its address never reused
    future = _Frames(sim.road, ids)
    rows = [dict(r) for r in history]      # copies: the frame numbers below are this branch's, not the caller's
    end, crash_frame = "duration", -1
    for _ in range(n_future):
        terminated = branch.step()
        rows.append(future.rows(road_agents(sim.road)))
        if expert.crashed:
            end, crash_frame = "crash", len(rows) - 1
            break
        if terminated:
            end = "terminated"
            break
    sim.close()
    for f, r in enumerate(rows):
        r["frame"] = np.full(len(r["agent_id"]), f, dtype=np.int32)
    columns = {k: np.concatenate([r[k] for r in rows]) for k in rows[0]}
    columns["t"] = columns["frame"] * SIM_DT
    meta = SceneMeta(scene_id=scene_id, source=SOURCE, dt=SIM_DT, n_frames=len(rows), road=road_from_env(sim.road),
                     ego_candidates=[ego_id], recorded_ego=ego_id, crashed=bool(expert.crashed),
                     crash_frame=crash_frame, perturbed={ego_id: [[0, len(history) - 1]]},
                     extra={"expert": expert.params.to_json(), "end": end, "since_change_s": timer,
                            "anticipate_s": anticipate_s, **({"wish": int(wish)} if wish else {})})
    return meta, agents_frame(columns, scene_id)


class _Labeller:
    """``run_episode``'s ``on_step``: keeps the last frames of the road and branches every ``every`` steps."""

    def __init__(self, source: HighwaySource, run_seed: int, episode: int, cfg: ClosedLoopConfig, obs_cfg,
                 every: int, driver_name: str, anticipate_s: float = 0.0, driver=None):
        self.every, self.n_future = every, obs_cfg.future_stride * obs_cfg.future_steps
        self.anticipate_s = anticipate_s
        self.driver = driver            # read for its drawn route command at a branch (``draws``), if any
        self.keep_standing = cfg.expert.keeps_lane       # a keep-lane labeller's standing is its answer (docstring)
        self.history: deque[dict[str, np.ndarray]] = deque(maxlen=obs_cfg.track_len)
        self.expert_cfg = cfg.expert
        self.rng = np.random.default_rng(dagger_seed(run_seed, episode))
        self.prefix = f"dagger-{source.name}-{run_seed}-{episode:04d}"
        env_seed, _ = episode_seeds(run_seed, episode)
        self.generator = {"driver": driver_name, "env_id": source.env_id, "run_seed": run_seed, "episode": episode,
                          "env_seed": env_seed, "dagger_seed": dagger_seed(run_seed, episode),
                          "label_every_s": every * SIM_DT, "anticipate_s": anticipate_s}
        if source.name != source.env_id:                 # a scenario: named by its name
            self.generator["scenario"] = source.name
        self.frames: _Frames | None = None
        self.step = 0
        self.scenes: list[tuple[SceneMeta, pd.DataFrame]] = []

    def __call__(self, world, decision, anchor, plan) -> None:
        base = world.env
        if self.frames is None:
            self.frames = _Frames(base.road, {})
        self.step += 1
        self.history.append(self.frames.rows(road_agents(base.road)))
        if base.vehicle.crashed or len(self.history) < self.history.maxlen or self.step % self.every:
            return
        draws = getattr(self.driver, "draws", None)
        wish = WISH_OF_COMMAND.get(draws.side, 0) if draws is not None else 0
        meta, df = branch_scene(world, list(self.history), self.frames, self.expert_cfg, self.rng, self.n_future,
                                f"{self.prefix}-{self.step:04d}", self.anticipate_s, wish)
        if not self.keep_standing and stands(df, meta.recorded_ego, len(self.history)):
            return
        meta.seed = self.generator["env_seed"]
        meta.generator = {**self.generator, "branch_step": self.step}
        self.scenes.append((meta, df))


def dagger_episode(driver, source: str | HighwaySource, run_seed: int, episode: int, cfg: ClosedLoopConfig,
                   label_every_s: float, anticipate_s: float = 0.0) -> list[tuple[SceneMeta, pd.DataFrame]]:
    """Drive one closed-loop episode of ``source`` (a highway-env id, or a scenario's HighwaySource) with
    ``driver``; return a labelled scene every ``label_every_s`` s once the ego has the observation's history
    (``driver.obs_cfg.history_s``) behind it (``branch_scene`` for ``anticipate_s``). Scene ids and
    ``generator.env_id`` name the source (a scenario by its name, ``generator.scenario``)."""
    every = round(label_every_s * SIM_HZ)
    if every < 1 or abs(label_every_s * SIM_HZ - every) > 1e-6:
        raise ConfigError(f"--label-every-s: {label_every_s} s is not a positive multiple of the {SIM_DT} s step")
    source = source_of(source, cfg)
    labeller = _Labeller(source, run_seed, episode, cfg, driver.obs_cfg, every, driver.name, anticipate_s, driver)
    run_episode(driver, source, run_seed, episode, cfg, on_step=labeller)
    return labeller.scenes


def _dagger_task(spec: DriverSpec, source: str | HighwaySource, run_seed: int, episode: int, cfg: ClosedLoopConfig,
                 label_every_s: float, anticipate_s: float) -> list[tuple[SceneMeta, pd.DataFrame]]:
    """Task: ``dagger_episode`` with this process's driver of ``spec`` (built once per process)."""
    return dagger_episode(cached_driver(spec, cfg), source, run_seed, episode, cfg, label_every_s, anticipate_s)


def run_dagger(planner: str, source: str | HighwaySource, episodes: int, seed: int, out: str | Path, cfg: ClosedLoopConfig,
               label_every_s: float = 1.0, data: str | None = None, progress: bool = True,
               backend: parallel.Backend | None = None, anticipate_s: float = 0.0) -> list[SceneMeta]:
    """Label ``episodes`` closed-loop episodes of ``source`` (a highway-env id or a scenario's HighwaySource)
    driven by the ``--planner`` spec ``planner`` (not the expert); write the scene log ``out`` atomically and
    return its scene metas.

    One task per episode on ``backend`` (default: in this process); this process writes each
    episode's scenes as they come back, in episode order (same bytes for any backend). Episodes
    that fail twice are left out, then ``drivebet.parallel.TasksFailed`` names them."""
    parsed = parse_planner_spec(planner, select=True)
    if cfg.route.draw_rate > 0 and not parsed.route:
        raise ConfigError(f"route.draw_rate: {cfg.route.draw_rate} draws commands for a +route planner; "
                          f"--planner {planner} has no +route")
    spec = DriverSpec.of(parsed, data)
    spec.check()
    if not anticipate_s >= 0:
        raise ConfigError(f"--anticipate-s: {anticipate_s} s must be >= 0")
    out = Path(out)
    if out.exists() and not (out.is_dir() and ((out / "scenes.json").is_file() or not any(out.iterdir()))):
        raise DataError(f"{out}: exists and is not a scene-log folder; refusing to replace it")
    source = source_of(source, cfg)
    tasks = [parallel.Task(f"{source.name}-{seed}-{ep:04d}", _dagger_task,
                           (spec, source, seed, ep, cfg, label_every_s, anticipate_s)) for ep in range(episodes)]
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        metas, failures = parallel.write_scene_outcomes(
            parallel.run_tasks(tasks, backend or parallel.Backend(), "dagger", "episode", progress), tmp, "episode")
        if not metas:
            raise DataError(f"{out}: no state to label (episodes shorter than the observation's history plus "
                            f"--label-every-s, or the planner crashed first)")
        write_scenes_index(tmp, metas)
    parallel.raise_failures("episode(s)", failures)
    return metas


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", required=True, metavar="SPEC",
                        help="the planner that drives: " + spec_help(select=True).removesuffix("; repeatable"))
    parser.add_argument("--data", default=None,
                        help="samples folder the run was trained on (only for a run folder without its observation config)")
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--env", default="highway-fast-v0", choices=SUPPORTED_ENVS,
                       help="highway-env id, its stock traffic (default highway-fast-v0)")
    where.add_argument("--scenario", default=None, metavar="NAME",
                       help="a scenario of `eval scenarios` instead (configs/scenarios/NAME.yaml or a YAML path): "
                            "its road, traffic, episode length and scripted hazards, which act in the labelling "
                            "branches too")
    parser.add_argument("--episodes", type=positive_int, default=20, help="episodes driven (default 20)")
    parser.add_argument("--seed", type=seed_arg, default=0,
                        help="run seed; episode i starts from record-highway's traffic of (seed, i) (default 0): "
                             "use seeds the closed-loop evaluation does not")
    parser.add_argument("--out", required=True, metavar="LOGS", help="scene-log folder to write")
    parser.add_argument("--config", default=str(default_config_path("closed_loop.yaml")),
                        help="closed-loop config YAML: env, tracker, planner and the labelling expert "
                             "(default configs/closed_loop.yaml)")
    parser.add_argument("--label-every-s", type=float, default=1.0,
                        help="s of driving between labelled states (default 1.0)")
    parser.add_argument("--anticipate-s", type=float, default=0.0,
                        help="s: in the labelling branches every vehicle, the expert included, also counts a car "
                             "predicted in its lane within this long, as record-highway's anticipate_s: give the "
                             "recordings' value to label by the rule their teacher drove by (default 0: highway-env's "
                             "own rule)")
    parser.add_argument("--keep-lane", action="store_true",
                        help="the labelling expert keeps its lane (no random wishes, no MOBIL lane changes; it still "
                             "leaves a lane that ends): it brakes behind a slow or stopped car instead of passing, "
                             "so the labels are hindsight `keep` answers to states where passing was possible")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="episodes driven in parallel (processes, or local Ray CPUs); output is identical for "
                             "any value (default 1)")
    parallel.add_backend_arguments(parser, "episode")
    add_set_argument(parser, "duration_s=20")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, ClosedLoopConfig, args.overrides)
    source: str | HighwaySource = args.env
    if args.scenario is not None:
        scenario = load_scenario(args.scenario)
        cfg, source = scenario.closed_loop_config(cfg), scenario.source(cfg)
    if args.keep_lane:
        if cfg.route.draw_rate > 0:
            raise ConfigError(f"--keep-lane with route.draw_rate {cfg.route.draw_rate}: the labelling expert wishes "
                              f"the drawn side, a keep-lane one wishes nothing; give one of them")
        cfg = replace(cfg, expert=cfg.expert.keeping_lane())
    metas = run_dagger(args.planner, source, args.episodes, args.seed, args.out, cfg, args.label_every_s, args.data,
                       progress=not args.no_progress, backend=parallel.backend_from_args(args),
                       anticipate_s=args.anticipate_s)
    crashes = sum(m.crashed for m in metas)
    print(f"wrote {len(metas)} labelled states from {args.episodes} episodes ({crashes} expert branches crashed) "
          f"to {args.out}")
    return 0
