"""``drivebet eval closed-loop``: drive seeded highway-env episodes and report METRICS.md's figures.

Example: ``drivebet eval closed-loop --driver expert cv mlp vqbet --run runs/mlp runs/vqbet
--data out/samples --env highway-fast-v0 --episodes 50 --seed 0 --select 8 --out out/closed_loop``.
Each ``--run`` folder's model kind (from its config.json) says which driver it serves.
The report folder (metrics.json, report.md, PNG plots, GIFs with ``--video``) is written
under a temporary name and renamed when complete.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from data_tools.highway.env import SUPPORTED_ENVS
from drivebet.checkpoint import load_model
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config, to_dict
from drivebet.errors import ConfigError, DataError
from drivebet.io import atomic_path
from drivebet.model.registry import MODEL_KINDS
from drivebet.parallel import add_backend_arguments, backend_from_args
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import DRIVERS
from eval.closed_loop.evaluate import DriverSpec, evaluate, make_driver
from eval.closed_loop.report import write_report
from eval.closed_loop.video import record_video

SAMPLING_DRIVERS = tuple(k for k, v in MODEL_KINDS.items() if v.samples)  # the MLP repeats one plan: nothing to select


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The subcommand's options (see the module docstring for an example)."""
    parser.add_argument("--driver", nargs="+", choices=DRIVERS, default=["expert", "cv"],
                        help="drivers to compare in one report (default: expert cv)")
    parser.add_argument("--run", nargs="+", default=[],
                        help="trained run folder(s) for mlp/vqbet; each folder's model kind picks its driver")
    parser.add_argument("--data", default=None,
                        help="samples folder the runs were trained on: its manifest gives the observation config "
                             "when the run folder holds none")
    parser.add_argument("--env", default="highway-fast-v0", choices=SUPPORTED_ENVS,
                        help="highway-env id (default highway-fast-v0)")
    parser.add_argument("--episodes", type=positive_int, default=50, help="episodes per driver (default 50)")
    parser.add_argument("--seed", type=seed_arg, default=0,
                        help="run seed; episode i uses record-highway's seeds of (seed, i) (default 0)")
    parser.add_argument("--out", default="out/closed_loop", help="report folder (default out/closed_loop)")
    parser.add_argument("--config", default=str(default_config_path("closed_loop.yaml")),
                        help="closed-loop config YAML (default configs/closed_loop.yaml)")
    add_set_argument(parser, "env.common.vehicles_count=10")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="'spawn' worker processes (or local Ray CPUs); figures are identical for any value "
                             "(default 1)")
    add_backend_arguments(parser, "episode")
    parser.add_argument("--video", action="store_true",
                        help="also write a GIF of episode video.episode per driver with the plan drawn on it")
    parser.add_argument("--select", type=positive_int, default=None, metavar="K",
                        help="add vqbet with sample-and-select: K plans sampled in one pass, the best by "
                             "collision / off-road / progress executed")


def runs_by_kind(runs: list[str]) -> dict[str, str]:
    """Map each run folder to its model kind ("mlp" / "vqbet") read from its config.json."""
    out: dict[str, str] = {}
    for run in runs:
        cpath = Path(run) / "config.json"
        _, header, _, _ = load_model(run)  # a damaged run folder fails here, before any episode is driven
        kind = header.get("model")
        if kind not in MODEL_KINDS:
            raise DataError(f"{cpath}: field 'model' is {kind!r}, expected one of {list(MODEL_KINDS)}")
        if kind in out:
            raise ConfigError(f"--run: two {kind} runs given ({out[kind]}, {run}); one per kind")
        out[kind] = run
    return out


def driver_specs(drivers: list[str], runs: list[str], data: str | None, select: int | None) -> list[DriverSpec]:
    """The DriverSpecs the options ask for, in order (select variants after their plain driver)."""
    by_kind = runs_by_kind(runs)
    specs = []
    for kind in dict.fromkeys(drivers):
        run = by_kind.get(kind)
        if kind in MODEL_KINDS and run is None:
            raise ConfigError(f"--driver {kind}: no --run folder holds a {kind} model")
        if run is None:
            specs.append(DriverSpec(kind))
            continue
        specs.append(DriverSpec(kind, run, data))
        if select and kind in SAMPLING_DRIVERS:
            specs.append(DriverSpec(kind, run, data, select))
    if select and not any(s.select_k for s in specs):
        raise ConfigError(f"--select: needs a sampling driver ({', '.join(SAMPLING_DRIVERS)}) in --driver")
    return specs


def run(args: argparse.Namespace) -> int:
    """Drive every requested driver, then write the report folder atomically; 0 on success."""
    cfg = load_config(args.config, ClosedLoopConfig, args.overrides)
    specs = driver_specs(args.driver, args.run, args.data, args.select)
    result = evaluate(specs, args.env, args.episodes, args.seed, cfg, backend=backend_from_args(args))
    result["config"] = to_dict(cfg)
    result["config_path"] = args.config
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        if args.video:
            result["videos"] = []
            for spec in specs:
                path = tmp / f"video_{spec.label}.gif"
                record_video(make_driver(spec, cfg), args.env, args.seed, cfg, path)
                result["videos"].append(str(out / path.name))
        report = write_report(result, tmp)
        print(report.read_text())
    print(f"wrote {out / 'report.md'}, metrics.json and plots")
    return 0
