"""Run every (driver, episode) of a closed-loop evaluation: in-process, in 'spawn' workers or on Ray.

Drivers are described by ``DriverSpec`` (a ``--planner`` spec and its samples folder) and built in
the process that drives them, so a worker loads a planner once and reuses it. Every
episode is a deterministic function of (driver, env, run seed, episode index), so the
figures do not depend on the number of workers; wall-clock timings are kept apart from
them (``timing``).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from drivebet.config import from_dict, to_dict
from drivebet.errors import ConfigError, DataError
from drivebet.io import read_json_object
from drivebet.observation import ObservationConfig, observation_features
from drivebet.parallel import Backend, Task, raise_failures, run_tasks
from drivebet.planner import planner_commands
from drivebet.samples import read_manifest, stored_observation
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ConstantVelocityDriver, ExpertDriver, PlannerDriver, TrackedExpertDriver
from eval.closed_loop.harness import run_episode, source_of
from eval.closed_loop.metrics import aggregate, episode_metrics
from eval.closed_loop.route import LaneCommitment, free_command
from eval.closed_loop.world import WorldSource
from eval.planner_spec import RUNTIMES, PlannerSpec

TIMING_KEYS = ("plan_s", "sim_s", "wall_s")  # wall-clock, kept out of the (reproducible) episode figures


@dataclass(frozen=True)
class DriverSpec:
    """What to drive: a ``--planner`` spec's ``kind`` (expert, cv or a model kind), ``run`` folder,
    ``select_k`` (sample-and-select with K plans; 0 = off), ``steps`` (integration steps; None = the
    run's own), ``route`` (the route's commands handed over: ``eval.closed_loop.route``), ``commit_s`` (this
    planner's ``planner.commit_s``; None: the config's) and ``name`` (the
    label's base, default the kind), ``seed`` (a seed group's run: its train.seed), plus the samples folder ``data`` that
    holds the run's observation config when the run folder lacks it, and the ``runtime`` running the
    network (``Planner.load``'s backend). ``DriverSpec.of`` makes one from a parsed ``PlannerSpec``."""

    kind: str
    run: str | None = None
    data: str | None = None
    select_k: int = 0
    name: str = ""
    steps: int | None = None
    runtime: str = "torch"
    route: bool = False
    seed: int | None = None
    commit_s: float | None = None

    def __post_init__(self) -> None:
        if self.runtime not in RUNTIMES:
            raise ConfigError(f"--runtime: {self.runtime!r} is not one of {list(RUNTIMES)}")
        self.planner.label  # noqa: B018  (building the PlannerSpec checks kind, run, steps, select_k and route)

    @classmethod
    def of(cls, planner: PlannerSpec, data: str | None = None, runtime: str = "torch") -> DriverSpec:
        """The driver of a parsed ``--planner`` spec; ``data`` and ``runtime`` only matter to a run's (a
        reference's spec stays ``DriverSpec(kind)``, the one ``evaluate`` adds as the score's reference)."""
        if planner.is_reference:
            return cls(planner.kind, name="" if planner.name == planner.kind else planner.name)
        return cls(planner.kind, planner.run, data, planner.select_k, planner.name, planner.steps, runtime,
                   planner.route, planner.seed, planner.commit_s)

    @property
    def planner(self) -> PlannerSpec:
        """The planner spec this driver drives."""
        return PlannerSpec(self.name or self.kind, self.kind, self.run, self.steps, self.select_k,
                           route=self.route, seed=self.seed, commit_s=self.commit_s)

    @property
    def label(self) -> str:
        """The driver's name in reports: ``NAME[@STEPS][+selectK][+route][+commitS][#SEED]`` (NAME default the
        kind)."""
        return self.planner.label

    def check(self) -> None:
        """Load a learned planner and its observation config once, so that a damaged run folder (or one
        without its observation config, or a run reading no command given ``route``) fails here, naming the
        file or the planner, before any episode is driven."""
        if self.run is not None:
            planner = self.planner.build(runtime=self.runtime)
            if self.route:
                free_command(planner, self.label)
            commands = planner_commands(planner)
            if self.commit_s and not LaneCommitment.fits(commands):
                raise ConfigError(f"--planner {self.label}: +commit holds a planner's own lane changes by telling it "
                                  f"left / right after a plan under free; run {self.run} reads {list(commands)}")
            observation_config(self.run, self.data)


def observation_config(run: str | Path, data: str | Path | None) -> tuple[ObservationConfig, str]:
    """The ObservationConfig the run was trained with, and where it was read.

    ``RUN/config.json`` is read first (key ``observation``, which ``drivebet train`` copies
    from the samples manifest); for a run folder without it, it comes from the samples
    manifest (``config.observation``) of ``data``. The run's feature names must match the builder's.
    """
    cpath = Path(run) / "config.json"
    if not cpath.is_file():
        raise DataError(f"{cpath}: missing (not a drivebet run folder)")
    header = read_json_object(cpath)
    if "observation" in header:
        cfg, source = from_dict(ObservationConfig, stored_observation(header["observation"]), "observation."), str(cpath)
    elif data is not None:
        manifest = read_manifest(data)
        obs = manifest["config"].get("observation")
        if obs is None:
            raise DataError(f"{Path(data) / 'manifest.json'}: field 'config.observation' is missing")
        cfg, source = from_dict(ObservationConfig, obs, "observation."), str(Path(data) / "manifest.json")
    else:
        raise ConfigError(f"{cpath} holds no observation config: pass --data SAMPLES, the samples folder the "
                          f"run was trained on, so observations are built exactly as in training")
    want = header.get("features", {})
    have = {k: [f["name"] for f in v] for k, v in observation_features(cfg).items()}
    for key in ("ego_history", "ego_state", "objects"):
        if key in want and want[key] != have[key]:
            raise DataError(f"{cpath}: features '{key}' {want[key]} differ from the observation builder's "
                            f"{have[key]} (config from {source})")
    return cfg, source


def make_driver(spec: DriverSpec, cfg: ClosedLoopConfig):
    """Build the driver a spec names (loads a learned kind's planner, with the spec's steps and runtime)."""
    if spec.kind == "expert":
        return ExpertDriver(cfg.expert, ObservationConfig())
    if spec.kind == "expert-tracked":
        return TrackedExpertDriver(cfg.expert, ObservationConfig())
    if spec.kind == "cv":
        return ConstantVelocityDriver(ObservationConfig())
    import torch

    torch.set_num_threads(cfg.torch_threads)
    planner = spec.planner.build(runtime=spec.runtime)
    if planner.name != spec.kind:
        raise ConfigError(f"--planner {spec.label}: run {spec.run} holds a {planner.name!r} model, not {spec.kind!r}")
    obs_cfg, _ = observation_config(spec.run, spec.data)
    planner_cfg = cfg.planner if spec.commit_s is None else dataclasses.replace(cfg.planner, commit_s=spec.commit_s)
    return PlannerDriver(planner, obs_cfg, planner_cfg, cfg.select, spec.select_k,
                         cfg.route if spec.route else None, spec.label)


# per process: drivers built so far, by spec and the config they were built with (a second evaluation
# in the same process with other planner / select settings must not reuse the first one's drivers)
_DRIVERS: dict[tuple[DriverSpec, str], Any] = {}


def cached_driver(spec: DriverSpec, cfg: ClosedLoopConfig):
    """The driver of ``spec`` under ``cfg``, built once per process (``make_driver``)."""
    key = (spec, json.dumps(to_dict(cfg), sort_keys=True, default=str))
    if key not in _DRIVERS:
        _DRIVERS[key] = make_driver(spec, cfg)
    return _DRIVERS[key]


def run_job(spec: DriverSpec, source: str | WorldSource, seed: int, episode: int,
            cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Drive one episode of ``source`` (a WorldSource or a highway-env id) and return its metrics
    (one task of ``evaluate``)."""
    return episode_metrics(run_episode(cached_driver(spec, cfg), source, seed, episode, cfg), cfg.metrics)


def episode_results(tasks: list[Task], backend: Backend, desc: str, progress: bool = True
                    ) -> dict[Any, dict[int, dict[str, Any]]]:
    """Run episode tasks (args: driver, source, run seed, episode, config) on ``backend``; their values by
    driver, then episode. An episode that fails twice fails the lot (``drivebet.parallel.TasksFailed`` names
    every such episode, after the others ran)."""
    results: dict[Any, dict[int, dict[str, Any]]] = {task.args[0]: {} for task in tasks}
    failures = []
    for done, task in zip(run_tasks(tasks, backend, desc, "episode", progress), tasks, strict=True):
        if done.failed:
            failures.append(done)
        else:
            results[task.args[0]][task.args[3]] = done.value
    raise_failures("episode(s)", failures)
    return results


def episode_timing(eps: list[dict[str, Any]]) -> dict[str, float]:
    """One driver's wall-clock totals, moved out of its episodes' metrics (``TIMING_KEYS``, popped), with
    steps, replans, simulation steps per second, the planner's share of the time and ms per replan."""
    timing = {k: sum(m.pop(k) for m in eps) for k in TIMING_KEYS}
    timing["steps"] = sum(m["steps"] for m in eps)
    timing["replans"] = sum(m["replans"] for m in eps)
    timing["steps_per_s"] = timing["steps"] / max(timing["wall_s"], 1e-9)
    timing["planner_share"] = timing["plan_s"] / max(timing["wall_s"], 1e-9)
    timing["ms_per_replan"] = 1000.0 * timing["plan_s"] / max(timing["replans"], 1)
    return timing


def evaluate(specs: list[DriverSpec], source: str | WorldSource, episodes: int, seed: int, cfg: ClosedLoopConfig,
             workers: int = 1, progress: bool = True, reference: bool = True,
             backend: Backend | None = None) -> dict[str, Any]:
    """Drive ``episodes`` seeded episodes of ``source`` (a WorldSource, or a highway-env id for its stock
    traffic) per driver; return per-driver episodes, aggregates and timing.

    One task per (driver, episode) on ``backend`` (default: ``workers`` local processes). An
    episode that fails twice fails the evaluation (``drivebet.parallel.TasksFailed`` names every
    such episode, after the others ran): a report over fewer episodes would not compare drivers
    on the same seeds.

    With ``reference`` the expert is always driven, because the score's progress ratio is
    measured against the expert on the same seeds; without it (benchmarks) no score is given
    unless the expert is among ``specs``.
    """
    specs = list(dict.fromkeys(specs))
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ConfigError(f"--planner: two drivers would share a label in {labels}")
    expert = next((s for s in specs if s.kind == "expert"), DriverSpec("expert"))
    drive = specs if expert in specs or not reference else [expert, *specs]
    source = source_of(source, cfg)
    name = source.name
    tasks = [Task(f"{spec.label}/{ep}", run_job, (spec, source, seed, ep, cfg)) for spec in drive for ep in range(episodes)]
    results = episode_results(tasks, backend or Backend("local", workers), f"closed-loop {name}", progress)
    expert_progress = {ep: m["progress_m"] for ep, m in results[expert].items()} if expert in results else None
    drivers: dict[str, Any] = {}
    for spec in drive:
        eps = [results[spec][ep] for ep in range(episodes)]
        timing = episode_timing(eps)
        drivers[spec.label] = {
            "spec": {"kind": spec.kind, "run": spec.run, "data": spec.data, "select_k": spec.select_k},
            "requested": spec in specs,
            "aggregate": aggregate(eps, expert_progress, cfg.metrics),
            "episodes": eps,
            "timing": timing,
        }
    # ``order``: the drivers in report order (JSON objects are written with sorted keys)
    return {"env_id": name, "episodes": episodes, "seed": seed,
            "reference": expert.label if expert in results else None, "order": list(drivers), "drivers": drivers}
