"""Tiny samples and runs of the known scene for the probe and command tests."""

from __future__ import annotations

from pathlib import Path

from drivebet.cli import main
from drivebet.config import default_config_path


def known_samples(known_log: Path, out: Path) -> Path:
    """Samples of the known scene log, half its scenes train, half val; -> ``out``."""
    assert main(["data", "build", "--config", str(default_config_path("tiny/samples.yaml")), "--set",
                 "splits={train: 0.5, val: 0.5, test: 0.0}", "--logs", str(known_log), "--out", str(out),
                 "--no-progress"]) == 0
    return out


def tiny_vqbet(data: Path, out: Path, steps: int = 30, *sets: str) -> Path:
    """A tiny VQ-BeT (configs/tiny/vqbet.yaml, ``steps`` per stage, ``sets`` overrides) on ``data``; -> ``out``."""
    argv = ["train", "--config", str(default_config_path("tiny/vqbet.yaml")), "--data", str(data), "--out", str(out),
            "--set", f"train.steps={steps}", "--set", f"train.rvq_steps={steps}"]
    assert main([*argv, *(x for s in sets for x in ("--set", s))]) == 0
    return out
