"""``drivebet eval scenarios``: every planner on every scenario of a suite, one report.

Example: ``drivebet eval scenarios --suite hard --planner mlp=runs/mlp --planner runs/vqbet
--planner vqbet+select8=runs/vqbet --data out/samples --episodes 100 --seed 7000 --out out/suite``.
The expert, the tracked expert and constant velocity are always driven too (the score's reference,
the like-for-like one and the keep rule's).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from drivebet.cliargs import positive_int, seed_arg
from drivebet.config import load_config, to_dict
from drivebet.io import atomic_path
from drivebet.parallel import backend_from_args
from eval.closed_loop.cli import add_driving_arguments, driver_specs
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec
from eval.closed_loop.video import record_videos
from eval.planner_spec import spec_help
from eval.scenarios.config import Scenario, load_suite
from eval.scenarios.report import write_report
from eval.scenarios.suite import run_suite, with_references


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The subcommand's options (see the module docstring for an example)."""
    parser.add_argument("--suite", default="hard",
                        help="suite name (configs/suites/NAME.yaml) or a suite YAML path (default hard)")
    parser.add_argument("--scenario", action="append", metavar="NAME",
                        help="run only these scenarios of the suite (repeatable)")
    parser.add_argument("--planner", action="append", metavar="SPEC", default=[],
                        help="a planner besides the expert and cv: " + spec_help(expert=True, select=True))
    parser.add_argument("--data", default=None,
                        help="samples folder the runs were trained on (observation config for runs without one)")
    parser.add_argument("--episodes", type=positive_int, default=100, help="episodes per scenario (default 100)")
    parser.add_argument("--seed", type=seed_arg, default=7000,
                        help="run seed; episode i starts from record-highway's seeds of (seed, i) (default 7000)")
    parser.add_argument("--out", default="out/scenarios", help="report folder (default out/scenarios)")
    add_driving_arguments(parser, "closed-loop config YAML (tracker, planner, metrics; its env section does not "
                          "apply)", "planner.greedy=false")
    parser.add_argument("--no-tracked-expert", action="store_true",
                        help="leave out expert-tracked (the expert's own plans through the tracker), which costs "
                             "3.4-4x the expert's time per episode")
    parser.add_argument("--video", action="store_true",
                        help="also write a GIF of episode video.episode per scenario and driver, the plan drawn on it")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bars")


def run(args: argparse.Namespace) -> int:
    """Run the suite, then write the report folder atomically; 0 on success."""
    cfg = load_config(args.config, ClosedLoopConfig, args.overrides)
    suite, scenarios = load_suite(args.suite, args.scenario)
    specs = with_references(driver_specs(args.planner, args.data, args.runtime) if args.planner else [],
                            not args.no_tracked_expert)
    result = run_suite(suite, scenarios, specs, args.episodes, args.seed, cfg, backend_from_args(args),
                       progress=not args.no_progress)
    result["config"] = to_dict(cfg)
    result["config_path"] = args.config
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        if args.video:
            result["videos"] = write_videos(scenarios, specs, args.seed, cfg, tmp)
        report = write_report(result, tmp)
        print(report.read_text())
    print(f"wrote {out / 'report.md'}, metrics.json and suite.png")
    return 0


def write_videos(scenarios: list[Scenario], specs: list[DriverSpec], seed: int, cfg: ClosedLoopConfig,
                 folder: Path) -> list[str]:
    """One GIF per (scenario, driver) of episode ``cfg.video.episode``; their file names."""
    return [name for scenario in scenarios
            for name in record_videos(specs, scenario.source(cfg), seed, scenario.closed_loop_config(cfg), folder,
                                      f"video_{scenario.name}")]
