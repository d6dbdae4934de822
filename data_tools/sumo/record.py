"""``drivebet data record-sumo``: generate SUMO highway scenes and record them with libsumo.

Each scene is one task (``drivebet.parallel``: local processes, or Ray with ``--backend ray``)
run in a fresh process of its own (libsumo holds one simulation per process, and a SUMO crash
then costs only that scene: retried once, then reported and left out, and the command exits
non-zero after writing the others); a scene still running after ``--scene-timeout`` seconds
(a hung simulation; on Ray counted from submission) is killed, reported and left out. Scene
``i`` of a run with seed ``S`` is ``sumo-S-<i:04d>``; its network, traffic and SUMO seed derive
from ``(S, i)`` alone, so the same seed gives the same bytes whatever ``--workers`` or the
backend is.
The folder is written at a temporary name beside ``--out`` and renamed onto it at the end
(``drivebet.io.atomic_path``), ``scenes.json`` and ``files.json`` last: an interrupted run leaves
nothing that looks finished, and an earlier folder at ``--out`` stays whole until then.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import pandas as pd

from data_tools.sumo.config import SumoConfig
from data_tools.sumo.recorder import SceneSpec, record_scene_task, scene_id, scene_seed
from drivebet import parallel
from drivebet.cliargs import add_set_argument
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.io import atomic_path
from drivebet.scenelog import SceneMeta, write_scenes_index

SCENE_TIMEOUT_S = 600.0  # s; a default scene takes about 4 s, a long dense one a few minutes


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", type=Path, default=default_config_path("sumo.yaml"),
                        help="SUMO generation config (YAML); default configs/sumo.yaml")
    parser.add_argument("--scenes", type=int, default=None, help="number of scenes (default: the config's 'scenes')")
    parser.add_argument("--seed", type=int, default=0, help="run seed; scene i uses a seed derived from (seed, i)")
    parser.add_argument("--out", type=Path, required=True, help="output scene-log folder")
    parser.add_argument("--workers", type=int, default=1,
                        help="scenes simulated in parallel (one process each; or local Ray CPUs)")
    parallel.add_backend_arguments(parser, "scene")
    parser.add_argument("--scene-timeout", type=float, default=SCENE_TIMEOUT_S, metavar="S",
                        help=f"kill (and leave out) a scene still running after S seconds (default {SCENE_TIMEOUT_S:.0f})")
    add_set_argument(parser, "network.lanes=[3,3]")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, SumoConfig, args.overrides)
    n_scenes = cfg.scenes if args.scenes is None else args.scenes
    if n_scenes < 1:
        raise ConfigError(f"--scenes: must be >= 1, got {n_scenes}")
    if args.workers < 1:
        raise ConfigError(f"--workers: must be >= 1, got {args.workers}")
    if args.seed < 0:
        raise ConfigError(f"--seed: must be >= 0, got {args.seed}")
    if args.scene_timeout <= 0:
        raise ConfigError(f"--scene-timeout: must be > 0, got {args.scene_timeout}")
    metas, failures = record_dataset(cfg, n_scenes, args.seed, args.out, scene_timeout_s=args.scene_timeout,
                                     backend=parallel.backend_from_args(args))
    states = sum(int(m.extra["states"]) for m in metas)
    print(f"recorded {len(metas)}/{n_scenes} SUMO scenes ({states} vehicle states) to {args.out}")
    parallel.raise_failures("scene(s)", [parallel.Outcome(-1, sid, error=reason) for sid, reason in failures])
    return 0


def record_dataset(cfg: SumoConfig, n_scenes: int, seed: int, out: str | Path, workers: int = 1,
                   progress: bool = True, scene_timeout_s: float = 0.0,
                   task: Callable[[SceneSpec], tuple[SceneMeta, pd.DataFrame]] = record_scene_task,
                   backend: parallel.Backend | None = None) -> tuple[list[SceneMeta], list[tuple[str, str]]]:
    """Record scenes ``0 .. n_scenes-1`` of run ``seed`` into ``out`` (replaced atomically), ``workers``
    processes at a time.

    One task per scene on ``backend`` (default: local), each in a fresh process (libsumo holds one
    simulation per process; on Ray a worker that ends after one task); this process writes each
    scene's agent table as it comes back, in scene order, and ``scenes.json`` last. Returns (metas
    of the recorded scenes, [(scene_id, reason)] of scenes that failed). A scene that fails twice
    (SUMO error or crash) or runs longer than ``scene_timeout_s`` (> 0; killed) is left out; if
    every scene fails, DataError. ``task`` is the per-scene body (spec -> meta, agent table).
    """
    backend = backend or parallel.Backend("local", workers)
    out = Path(out)
    if out.exists() and not (out.is_dir() and ((out / "scenes.json").is_file() or not any(out.iterdir()))):
        raise DataError(f"{out}: exists and is not a scene-log folder; refusing to replace it")
    specs = [SceneSpec(scene_id(seed, i), scene_seed(seed, i), cfg, run_seed=seed, index=i) for i in range(n_scenes)]
    tasks = [parallel.Task(spec.scene_id, task, (spec,)) for spec in specs]
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        metas, failed = parallel.write_scene_outcomes(
            parallel.run_tasks(tasks, backend, "sumo scenes", "scene", progress, fresh_process=True,
                               timeout_s=scene_timeout_s), tmp, "SUMO scene")
        write_scenes_index(tmp, metas)
    return metas, [(f.name, f.error) for f in failed]
