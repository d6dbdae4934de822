"""``drivebet eval closed-loop``: drive seeded highway-env episodes and report METRICS.md's figures.

Example: ``drivebet eval closed-loop --planner expert --planner cv --planner mlp=runs/mlp
--planner runs/vqbet --planner vqbet+select8=runs/vqbet --data out/samples --env highway-fast-v0
--episodes 50 --seed 0 --out out/closed_loop``. Each run folder's model kind is read from its
config.json. The report folder (metrics.json, report.md, PNG plots, GIFs with ``--video``) is
written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from data_tools.highway.env import SUPPORTED_ENVS
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config, to_dict
from drivebet.io import atomic_path
from drivebet.parallel import add_backend_arguments, backend_from_args
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec, evaluate
from eval.closed_loop.report import write_report
from eval.closed_loop.video import record_videos
from eval.planner_spec import add_runtime_argument, parse_planner_specs, spec_help


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The subcommand's options (see the module docstring for an example)."""
    parser.add_argument("--planner", action="append", metavar="SPEC",
                        help="a driver (default: expert and cv): " + spec_help(expert=True, select=True))
    parser.add_argument("--data", default=None,
                        help="samples folder the runs were trained on: its manifest gives the observation config "
                             "when the run folder holds none")
    parser.add_argument("--env", default="highway-fast-v0", choices=SUPPORTED_ENVS,
                        help="highway-env id (default highway-fast-v0)")
    parser.add_argument("--episodes", type=positive_int, default=50, help="episodes per driver (default 50)")
    parser.add_argument("--seed", type=seed_arg, default=0,
                        help="run seed; episode i uses record-highway's seeds of (seed, i) (default 0)")
    parser.add_argument("--out", default="out/closed_loop", help="report folder (default out/closed_loop)")
    add_driving_arguments(parser, "closed-loop config YAML (default configs/closed_loop.yaml)",
                          "env.common.vehicles_count=10")
    parser.add_argument("--video", action="store_true",
                        help="also write a GIF of episode video.episode per driver with the plan drawn on it")


def add_driving_arguments(parser: argparse.ArgumentParser, config_help: str, set_example: str) -> None:
    """The options every command that drives episodes shares: ``--config`` (the closed-loop YAML), ``--set``,
    ``--workers``, ``--backend``/``--address`` and ``--runtime``."""
    parser.add_argument("--config", default=str(default_config_path("closed_loop.yaml")), help=config_help)
    add_set_argument(parser, set_example)
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="'spawn' worker processes (or local Ray CPUs); figures are identical for any value "
                             "(default 1)")
    add_backend_arguments(parser, "episode")
    add_runtime_argument(parser)


def driver_specs(planners: list[str] | None, data: str | None, runtime: str = "torch") -> list[DriverSpec]:
    """The DriverSpecs of ``--planner`` values (default expert and cv), in order; every learned planner is
    loaded once here, so a damaged run folder fails before any episode is driven."""
    specs = [DriverSpec.of(p, data, runtime)
             for p in parse_planner_specs(planners or ["expert", "cv"], expert=True, select=True)]
    for spec in specs:
        spec.check()
    return specs


def run(args: argparse.Namespace) -> int:
    """Drive every requested driver, then write the report folder atomically; 0 on success."""
    cfg = load_config(args.config, ClosedLoopConfig, args.overrides)
    specs = driver_specs(args.planner, args.data, args.runtime)
    result = evaluate(specs, args.env, args.episodes, args.seed, cfg, backend=backend_from_args(args))
    result["config"] = to_dict(cfg)
    result["config_path"] = args.config
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        if args.video:
            result["videos"] = [str(out / n) for n in record_videos(specs, args.env, args.seed, cfg, tmp)]
        report = write_report(result, tmp)
        print(report.read_text())
    print(f"wrote {out / 'report.md'}, metrics.json and plots")
    return 0
