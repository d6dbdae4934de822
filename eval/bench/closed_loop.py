"""``drivebet bench closed-loop``: closed-loop simulation steps/s and the planner's share of the time.

Drives a few seeded episodes in this process (one worker) for each ``--planner`` spec
(``vqbet+select8=RUN`` for sample-and-select over 8 plans), and prints per driver: simulation
steps per wall-clock second (logging and metrics' per-step work included), the share of the
time spent deciding (observation building, the planner's forward pass, proposal scoring) and
the milliseconds per replanning call.
"""

from __future__ import annotations

import argparse

from data_tools.highway.env import SUPPORTED_ENVS
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import default_config_path, load_config
from eval.closed_loop.cli import driver_specs
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import evaluate
from eval.planner_spec import spec_help


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The benchmark's options."""
    parser.add_argument("--planner", action="append", metavar="SPEC",
                        help="a driver to time (default cv): " + spec_help(expert=True, select=True))
    parser.add_argument("--data", default=None,
                        help="samples folder giving the observation config when the run folder holds none")
    parser.add_argument("--env", default="highway-fast-v0", choices=SUPPORTED_ENVS, help="highway-env id")
    parser.add_argument("--episodes", type=positive_int, default=3, help="episodes per driver (default 3)")
    parser.add_argument("--seed", type=seed_arg, default=0, help="run seed (default 0)")
    parser.add_argument("--config", default=str(default_config_path("closed_loop.yaml")),
                        help="closed-loop config YAML (default configs/closed_loop.yaml)")
    add_set_argument(parser, "tracker.max_jerk=0")


def run(args: argparse.Namespace) -> int:
    """Time every driver and print one line of figures per driver."""
    cfg = load_config(args.config, ClosedLoopConfig, args.overrides)
    specs = driver_specs(args.planner or ["cv"], args.data)
    result = evaluate(specs, args.env, args.episodes, args.seed, cfg, workers=1, reference=False)
    print(f"closed loop {args.env}, {args.episodes} episodes per driver, simulation 10 Hz, "
          f"replanning {cfg.replan_hz} Hz, torch threads {cfg.torch_threads}")
    print(f"{'driver':<18} {'steps':>7} {'steps/s':>9} {'planner share':>14} {'ms/replan':>10} {'collisions':>11}")
    for label, d in result["drivers"].items():
        t, a = d["timing"], d["aggregate"]
        print(f"{label:<18} {t['steps']:>7} {t['steps_per_s']:>9.0f} {100 * t['planner_share']:>13.1f}% "
              f"{t['ms_per_replan']:>10.2f} {a['collisions']:>5}/{a['episodes']}")
    return 0
