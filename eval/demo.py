"""``drivebet demo``: the whole pipeline in one command, resumable stage by stage.

record highway-env + SUMO -> build samples -> train VQ-BeT and the MLP baseline ->
open-loop report (VQ-BeT, MLP, CV) -> closed-loop episodes in highway-env (expert, CV,
MLP, VQ-BeT, VQ-BeT + sample-and-select) -> DIR/report.md.

Every stage is the same CLI subcommand a user would run (called in-process), writing to
its own folder under DIR. A stage whose output is complete is skipped on a rerun;
training resumes from its last checkpoint.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import DrivebetError
from drivebet.io import write_json, write_text


@dataclass
class SourceStage:
    config: str = ""
    count: int = 4  # highway-env episodes or SUMO scenes
    workers: int = 2


@dataclass
class TrainStage:
    config: str = "vqbet.yaml"
    overrides: list[str] = field(default_factory=list)


@dataclass
class ClosedLoopStage:
    config: str = "closed_loop.yaml"
    env: str = "highway-fast-v0"
    episodes: int = 20
    select: int = 8
    workers: int = 2
    video: bool = True


@dataclass
class DemoConfig:
    seed: int = 0
    highway: SourceStage = field(default_factory=lambda: SourceStage("highway.yaml", 24))
    sumo: SourceStage = field(default_factory=lambda: SourceStage("sumo.yaml", 6))
    samples: str = "samples.yaml"
    vqbet: TrainStage = field(default_factory=TrainStage)
    mlp: TrainStage = field(default_factory=lambda: TrainStage("mlp.yaml"))
    open_loop_config: str = "eval.yaml"
    open_loop_samples: int = 6
    closed_loop: ClosedLoopStage = field(default_factory=ClosedLoopStage)

    def __post_init__(self):
        require(self.highway.count >= 1, "highway.count", "need at least one episode")
        require(self.sumo.count >= 0, "sumo.count", "must be >= 0")
        require(self.open_loop_samples >= 1, "open_loop_samples", "must be >= 1")
        require(self.closed_loop.episodes >= 1, "closed_loop.episodes", "must be >= 1")


def _resolve(cfg_path: str, base: Path) -> str:
    """A config named in the demo config: relative to the demo config's folder, else configs/."""
    p = Path(cfg_path)
    if p.is_absolute():
        return str(p)
    return str(base / p) if (base / p).is_file() else str(default_config_path(cfg_path))


def _cli(argv: list[str]) -> None:
    from drivebet.cli import main

    print(f"\n$ drivebet {' '.join(argv)}", flush=True)
    rc = main(argv)
    if rc != 0:
        raise DrivebetError(f"stage 'drivebet {' '.join(argv[:2])}' failed with exit code {rc}")
