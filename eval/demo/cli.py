"""``drivebet demo``: the command's arguments, and ``run_demo``, the stage table run into one folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from drivebet.cliargs import add_set_argument
from drivebet.config import default_config_path, load_config, to_dict
from drivebet.io import write_json, write_text
from eval.demo.config import DemoConfig
from eval.demo.report import render_report, summary_table
from eval.demo.runner import StageRunner
from eval.demo.stages import demo_stages


def run_demo(cfg: DemoConfig, out: Path, base: Path) -> str:
    """Run (or finish) every stage into ``out`` (configs it names looked up beside ``base`` first); write
    ``out/report.md``; return the summary table."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "demo_config.json", to_dict(cfg))
    stages = demo_stages(cfg, out, base)
    runner = StageRunner(out)
    runner.run_all(stages)
    summary = summary_table(out)
    write_text(out / "report.md", render_report(out, cfg, [s.name for s in stages], runner, summary))
    print(f"[demo] wrote {out / 'report.md'}", flush=True)
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="demo folder; rerun with the same folder to reuse finished stages")
    parser.add_argument("--config", default=None, help="demo config YAML (default: configs/demo.yaml)")
    add_set_argument(parser, "closed_loop.episodes=10")


def run(args: argparse.Namespace) -> int:
    path = Path(args.config) if args.config else default_config_path("demo.yaml")
    cfg = load_config(path, DemoConfig, args.overrides)
    summary = run_demo(cfg, Path(args.out), path.parent)
    print("\n" + summary)
    return 0


