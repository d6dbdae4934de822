"""``drivebet data build``: the command's arguments and its run."""

from __future__ import annotations

import argparse

from data_tools.build.config import BuildConfig
from data_tools.build.pipeline import build_samples
from drivebet import parallel
from drivebet.cliargs import add_set_argument, positive_int
from drivebet.config import default_config_path, load_config
from drivebet.samples import SPLITS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(default_config_path("samples.yaml")),
                        help="build config YAML (default: configs/samples.yaml)")
    parser.add_argument("--logs", nargs="+", required=True, metavar="DIR", help="scene-log folders to read")
    parser.add_argument("--out", required=True, metavar="SAMPLES", help="samples folder to write")
    parser.add_argument("--seed", type=int, default=None, help="split/anchor-cap seed (overrides the config's seed)")
    parser.add_argument("--split", choices=SPLITS, default=None,
                        help="put every scene into this split (e.g. test: a data set only evaluated on; without a "
                             "train split the manifest has no normalisation stats and cannot be trained on)")
    parser.add_argument("--workers", type=positive_int, default=1,
                        help="scenes built in parallel (processes, or local Ray CPUs); output is identical for any "
                             "value (default 1)")
    parallel.add_backend_arguments(parser, "scene")
    add_set_argument(parser, "observation.occlusion=true")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"seed={args.seed}"] if args.seed is not None else [])
    if args.split:
        overrides += [f"splits.{s}={1.0 if s == args.split else 0.0}" for s in SPLITS]
    cfg = load_config(args.config, BuildConfig, overrides)
    manifest = build_samples(args.logs, args.out, cfg, progress=not args.no_progress,
                             backend=parallel.backend_from_args(args))
    for split in SPLITS:
        info = manifest["splits"][split]
        cmds = ", ".join(f"{k} {v}" for k, v in info["commands"].items())
        if "refused" in info:  # refused-wish commands (build.refused_wish_commands), counted among left / right
            cmds += "; refused " + ", ".join(f"{k} {v}" for k, v in info["refused"].items())
        print(f"{split:<5} {info['n']:>8} samples from {len(info['scenes']):>4} scenes ({cmds})")
    print(f"wrote {args.out}")
    return 0
