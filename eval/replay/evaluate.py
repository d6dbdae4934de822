"""Drive planners through log-replay episodes and summarise them as a closed-loop report does.

One task per (driver, episode) on the ``drivebet.parallel`` backend, exactly as
``eval.closed_loop.evaluate.evaluate`` runs highway-env episodes; the rows are the requested
planners, then two references:

- ``log-tracked``: the logged future handed to the same tracker (the tracker's own cost);
- ``log``: the logged driver itself, replayed exactly. Its progress on each episode is the
  reference of every row's progress ratio (and so of the score), as nuPlan measures progress
  against the expert's log.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from data_tools.highway.env import SIM_DT
from drivebet.errors import ConfigError, DataError
from drivebet.observation import ObservationConfig
from drivebet.parallel import Backend, Task
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import (
    DriverSpec,
    cached_driver,
    episode_results,
    episode_timing,
    observation_config,
)
from eval.closed_loop.harness import run_episode
from eval.closed_loop.metrics import aggregate, episode_metrics
from eval.replay.drivers import LOG, LOG_TRACKED, LogDriver, LoggedPlanDriver
from eval.replay.episodes import EpisodeKey, load_scene
from eval.replay.world import ReplaySource

REFERENCES = {LOG_TRACKED: LoggedPlanDriver, LOG: LogDriver}


def observation_configs(specs: list[DriverSpec]) -> dict[str, ObservationConfig]:
    """The observation config of every learned planner among ``specs``, by label."""
    return {s.label: observation_config(s.run, s.data)[0] for s in specs if s.run is not None}


def check_feeds(obs: dict[str, ObservationConfig], episodes: list[EpisodeKey]) -> None:
    """DataError where the logs cannot feed a planner's observation: its dt is not the log's 10 Hz step,
    or it needs lane geometry (``lanes_ahead`` / ``neighbours``) and the log's road has no lane under
    the ego at an anchor."""
    for label, cfg in obs.items():
        if abs(cfg.dt - SIM_DT) > 1e-9:
            raise DataError(f"--planner {label}: its observation.dt is {cfg.dt} s, the scene logs step at {SIM_DT} s")
    lanes = [label for label, cfg in obs.items() if cfg.lanes_ahead or cfg.neighbours]
    if not lanes:
        return
    for key in episodes:
        scene = load_scene(key.log, key.scene_id)
        col = int(scene.dense.columns_of([key.ego])[0])
        xy = scene.dense.state[key.frame, col, None, :2]
        if not scene.geometry.on_road(xy)[0]:
            raise DataError(f"{key.log}: scene {key.scene_id}: no lane of its road under ego {key.ego} at frame "
                            f"{key.frame}, and --planner {lanes[0]}'s observation needs lane geometry "
                            f"(lanes_ahead / neighbours)")


def history_s(obs: dict[str, ObservationConfig]) -> float:
    """s of logged ego track an anchor needs: the longest history among the planners' observations."""
    return max([ObservationConfig().history_s, *(cfg.history_s for cfg in obs.values())])


def replay_driver(key: DriverSpec | str, cfg: ClosedLoopConfig):
    """The driver of a row: a planner (``DriverSpec``, built once per process) or a reference (``log``,
    ``log-tracked``)."""
    return REFERENCES[key]() if isinstance(key, str) else cached_driver(key, cfg)


def replay_closed_loop_config(cfg: ClosedLoopConfig) -> ClosedLoopConfig:
    """``cfg`` as a replay drives it: the episode length is the source's horizon, not ``duration_s``."""
    return dataclasses.replace(cfg, duration_s=None)


def run_replay_job(key: DriverSpec | str, source: ReplaySource, seed: int, episode: int,
                   cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Drive one replay episode with a planner (``DriverSpec``) or a reference (``log``, ``log-tracked``)."""
    return episode_metrics(run_episode(replay_driver(key, cfg), source, seed, episode, cfg), cfg.metrics)


def evaluate_replay(specs: list[DriverSpec], source: ReplaySource, episodes: int, seed: int, cfg: ClosedLoopConfig,
                    backend: Backend | None = None, progress: bool = True) -> dict[str, Any]:
    """Drive the first ``episodes`` episodes of ``source`` with every planner and both references; return
    per-driver episodes, aggregates (the score against the ``log`` row's progress) and timing.

    The episode length is the source's horizon (``cfg.duration_s`` is not used); an episode that fails
    twice fails the evaluation.
    """
    if episodes > len(source.episodes):
        raise ConfigError(f"--episodes: {episodes} asked, the selection holds {len(source.episodes)} replay "
                          f"episode(s)")
    labels = [s.label for s in specs]
    for label in labels:
        if labels.count(label) > 1 or label in REFERENCES:
            raise ConfigError(f"--planner: label {label!r} is given twice or names a reference row "
                              f"({', '.join(REFERENCES)})")
    cfg = replay_closed_loop_config(cfg)
    rows: list[DriverSpec | str] = [*specs, *REFERENCES]
    label_of = {row: row if isinstance(row, str) else row.label for row in rows}
    tasks = [Task(f"{label_of[row]}/{ep}", run_replay_job, (row, source, seed, ep, cfg))
             for row in rows for ep in range(episodes)]
    results = episode_results(tasks, backend or Backend("local", 1), f"replay {source.mode}", progress)
    reference = {ep: m["progress_m"] for ep, m in results[LOG].items()}
    drivers: dict[str, Any] = {}
    for row in rows:
        eps = [results[row][ep] for ep in range(episodes)]
        spec = ({"kind": row, "run": None} if isinstance(row, str)
                else {"kind": row.kind, "run": row.run, "data": row.data, "select_k": row.select_k})
        drivers[label_of[row]] = {"spec": spec, "requested": not isinstance(row, str),
                                  "aggregate": aggregate(eps, reference, cfg.metrics), "episodes": eps,
                                  "timing": episode_timing(eps)}
    keys = [dataclasses.asdict(k) for k in source.episodes[:episodes]]
    return {"env_id": source.name, "mode": source.mode, "episodes": episodes, "seed": seed, "reference": LOG,
            "episode_keys": keys, "order": list(drivers), "drivers": drivers}
