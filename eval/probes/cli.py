"""``drivebet eval probes``: the command's arguments and its run (example in ``eval.probes``)."""

from __future__ import annotations

import argparse

from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from eval.planner_spec import add_runtime_argument, spec_help
from eval.probes.config import ProbesConfig
from eval.probes.planners import load_probe_planners, run_probes
from eval.probes.report import render_report, write_probe_report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", action="append", default=[], metavar="SPEC",
                        help=spec_help(expert=True) + " (the cv and expert references join unless given or "
                             "left out with --no-cv / --no-expert)")
    parser.add_argument("--out", required=True, help="report folder to write (metrics.json, report.md, plots/)")
    parser.add_argument("--data", default=None,
                        help="samples folder the runs were trained on (only for runs whose config.json holds no "
                             "observation config)")
    parser.add_argument("--config", default=str(default_config_path("probes.yaml")),
                        help="probe config YAML (default: configs/probes.yaml)")
    parser.add_argument("--samples", type=positive_int, default=None, help="K sampled plans per case (num_samples)")
    parser.add_argument("--seed", type=seed_arg, default=None, help="sampling seed (overrides seed)")
    parser.add_argument("--no-cv", action="store_true", help="leave out the constant-velocity reference")
    parser.add_argument("--no-expert", action="store_true",
                        help="leave out the IDM/MOBIL expert reference (each case re-enacted in highway-env)")
    add_set_argument(parser, "speeds=[25.0]")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_runtime_argument(parser)


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides)
    overrides += [f"num_samples={args.samples}"] if args.samples is not None else []
    overrides += [f"seed={args.seed}"] if args.seed is not None else []
    cfg = load_config(args.config, ProbesConfig, overrides)
    if not args.planner and args.no_cv and args.no_expert:
        raise ConfigError("nothing to probe: give --planner SPEC (or drop --no-cv / --no-expert)")
    planners = load_probe_planners(args.planner, args.data, not args.no_cv, None if args.no_expert else cfg.expert,
                                   args.runtime)
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the batches are small; restored for whatever runs next in this process
    try:
        metrics, drawings = run_probes(planners, cfg, progress=not args.no_progress)
    finally:
        torch.set_num_threads(threads)
    out = write_probe_report(args.out, metrics, drawings, cfg.plot_cases)
    print(render_report(metrics, []).split("\n## Plots")[0])
    print(f"wrote {out}/metrics.json, report.md, plots/")
    return 0
