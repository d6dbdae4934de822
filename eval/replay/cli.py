"""``drivebet eval replay``: drive planners through log-replay episodes of any scene log; one report.

Example: ``drivebet eval replay --logs out/sumo_logs --planner cv --planner vqbet=runs/vqbet --mode reactive
--horizon-s 15 --episodes 20 --seed 0 --out out/replay``. Rows: every ``--planner``, then the
references ``log-tracked`` (the logged future through the tracker) and ``log`` (the logged driver,
the score's progress reference). The report folder (metrics.json, report.md, PNG plots, with ``--video``
top-down GIFs of episode 0 and of each driver's first collisions: ``eval.replay.video``) is written
under a temporary name and renamed when complete; bad input (a scene not in the logs, a planner
whose observation the logs cannot feed, an unknown mode) stops before anything is written.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from drivebet.cliargs import positive_int, seed_arg
from drivebet.config import default_config_path, load_config, to_dict
from drivebet.errors import ConfigError
from drivebet.io import atomic_path
from drivebet.parallel import backend_from_args
from drivebet.samples import read_manifest
from drivebet.scenelog import read_scenes_index
from eval.closed_loop.cli import add_driving_arguments
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec
from eval.closed_loop.report import write_report
from eval.planner_spec import parse_planner_specs, spec_help
from eval.replay.episodes import MODES, ReplayConfig, check_mode, replay_episodes
from eval.replay.evaluate import check_feeds, evaluate_replay, history_s, observation_configs
from eval.replay.video import DEFAULT_CRASHES, video_request, write_replay_videos
from eval.replay.world import ReplaySource


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The subcommand's options (see the module docstring for an example)."""
    parser.add_argument("--logs", nargs="+", required=True, help="scene-log folder(s) (record-highway, record-sumo, "
                                                                 "import-highd, dagger output)")
    parser.add_argument("--scenes", nargs="+", default=None, metavar="ID", help="only these scene ids (default: all)")
    parser.add_argument("--split", default=None, metavar="NAME",
                        help="only the scenes of this split (train / val / test) of the samples folder --data: "
                             "replay the scenes a run was never trained on")
    parser.add_argument("--planner", action="append", default=[], metavar="SPEC", help=spec_help(select=True))
    parser.add_argument("--data", default=None,
                        help="samples folder the runs were trained on, for runs without an observation config")
    parser.add_argument("--mode", default="non-reactive",
                        help=f"what the other agents do: {' | '.join(MODES)} (default non-reactive)")
    parser.add_argument("--horizon-s", type=float, default=None,
                        help="s driven from each anchor (default: the replay config's, 15)")
    parser.add_argument("--episodes", type=positive_int, default=None,
                        help="N (scene, ego, anchor) episodes spread evenly over the selection, first and last "
                             "included (default: all)")
    parser.add_argument("--seed", type=seed_arg, default=0, help="run seed: seeds the planners' sampling (default 0)")
    parser.add_argument("--out", default="out/replay", help="report folder (default out/replay)")
    parser.add_argument("--replay-config", default=str(default_config_path("replay.yaml")),
                        help="replay config YAML: anchors, egos, IDM (default configs/replay.yaml)")
    add_driving_arguments(parser, "closed-loop config YAML: tracker, planner, metrics (default "
                          "configs/closed_loop.yaml)", "tracker.lookahead_min=4.0")
    parser.add_argument("--video", action="store_true",
                        help="also write top-down GIFs (road, agents, ego, its logged track, the plan) of the "
                             "--video-episodes and of each driver's first --video-crashes collision episodes")
    parser.add_argument("--video-episodes", nargs="*", type=int, default=None, metavar="I",
                        help="with --video: episodes (0 = the first of the replayed selection) drawn for every "
                             "driver (default 0; given without a value: only collision episodes)")
    parser.add_argument("--video-crashes", type=int, default=None, metavar="N",
                        help=f"with --video: also each driver's first N episodes with a collision "
                             f"(default {DEFAULT_CRASHES})")


def driver_specs(planners: list[str], data: str | None, runtime: str) -> list[DriverSpec]:
    """The DriverSpecs of ``--planner`` values (``eval.planner_spec``: no expert here, a log has none)."""
    return [DriverSpec.of(p, data, runtime) for p in parse_planner_specs(planners, select=True)]


def split_scenes(logs: list[str], scenes: list[str] | None, split: str | None, data: str | None) -> list[str] | None:
    """The scene ids to replay: ``--scenes``, or those of ``--split`` in the samples manifest of ``--data``
    that ``logs`` hold (both given: the ids in both)."""
    if split is None:
        return scenes
    if data is None:
        raise ConfigError(f"--split {split}: needs --data SAMPLES (the samples folder whose split it names)")
    splits = read_manifest(data)["splits"]
    if split not in splits:
        raise ConfigError(f"--split {split}: {Path(data) / 'manifest.json'} has splits {sorted(splits)}")
    held = {m.scene_id for log in logs for m in read_scenes_index(log)}
    ids = [i for i in splits[split]["scenes"] if i in held and (scenes is None or i in scenes)]
    if not ids:
        raise ConfigError(f"--split {split}: none of its scenes in {Path(data) / 'manifest.json'} is in "
                          f"{', '.join(logs)}" + ("" if scenes is None else " among --scenes"))
    return ids


def spread(episodes: list, n: int | None) -> list:
    """``n`` of ``episodes`` spread evenly over the list, first and last included (all when ``n`` is None), so
    that a few episodes still sample every log and scene of the selection; ConfigError when it holds fewer."""
    if n is None:
        return episodes
    if n > len(episodes):
        raise ConfigError(f"--episodes: {n} asked, the selection holds {len(episodes)}")
    return [episodes[i] for i in np.round(np.linspace(0, len(episodes) - 1, n)).astype(int)]


def run(args: argparse.Namespace) -> int:
    """Check the input, drive every planner and reference through the replay episodes, then write the
    report folder atomically; 0 on success."""
    mode = check_mode(args.mode)
    cfg = load_config(args.config, ClosedLoopConfig, args.overrides)
    rcfg = load_config(args.replay_config, ReplayConfig)
    specs = driver_specs(args.planner, args.data, args.runtime)
    obs = observation_configs(specs)
    rcfg = dataclasses.replace(rcfg, history_s=max(rcfg.history_s, history_s(obs)),
                               **({} if args.horizon_s is None else {"horizon_s": args.horizon_s}))
    logs = [str(p) for p in args.logs]
    episodes = replay_episodes(logs, split_scenes(logs, args.scenes, args.split, args.data), rcfg)
    episodes = spread(episodes, args.episodes)
    n = len(episodes)
    check_feeds(obs, episodes)
    video = video_request(args.video, args.video_episodes, args.video_crashes, n)
    for spec in specs:
        spec.check()           # a damaged run folder fails here, before any episode is driven
    source = ReplaySource(tuple(episodes), mode, rcfg, name=f"replay {mode}: {', '.join(args.logs)}")
    result = evaluate_replay(specs, source, n, args.seed, cfg, backend=backend_from_args(args))
    result["config"] = to_dict(cfg)
    result["replay_config"] = to_dict(rcfg)
    result["config_path"] = args.config
    result["description"] = (
        f"{n} log-replay episodes per driver ({mode}: "
        + ("the other agents replay their logged boxes exactly" if mode == "non-reactive" else
           "the other agents follow their logged paths with IDM that sees the ego")
        + f"); each starts at a logged vehicle's state at an anchor of {', '.join(args.logs)} and lasts up to "
        f"{rcfg.horizon_s:g} s; simulation at 10 Hz, replanning at {cfg.replan_hz} Hz; run seed {args.seed}. "
        "The score's progress ratio is against the logged driver (`log`) on the same episode; `log-tracked` "
        "hands the logged future to the same tracker.")
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        if args.video:
            result["videos"] = [str(out / name) for name in
                                write_replay_videos(specs, source, args.seed, cfg, result, tmp, *video)]
        report = write_report(result, tmp)
        print(report.read_text())
    print(f"wrote {out / 'report.md'}, metrics.json and plots" + (f", {len(result['videos'])} GIFs" if args.video else ""))
    return 0
