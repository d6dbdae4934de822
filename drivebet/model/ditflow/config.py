"""DiTFlow's run config: the shared sections plus ``ditflow``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.config import require
from drivebet.model.config import GPTConfig
from drivebet.train_config import RunConfig


@dataclass
class DiTFlowConfig:
    """Flow-matching diffusion transformer over the T waypoints (one token each), adaLN-conditioned."""

    trunk: GPTConfig = field(default_factory=GPTConfig)   # layers / heads / width / dropout (bidirectional)
    time_features: int = 64          # sinusoidal features of the flow time t in [0, 1]
    steps: int = 10                  # Euler steps from noise to plan (an inference setting)

    def __post_init__(self) -> None:
        require(self.time_features >= 2 and self.time_features % 2 == 0, "time_features",
                f"must be an even number >= 2, got {self.time_features}")
        require(self.steps >= 1, "steps", f"must be >= 1, got {self.steps}")


@dataclass
class DiTFlowRunConfig(RunConfig):
    """A DiTFlow run."""

    model: Literal["ditflow"] = "ditflow"
    ditflow: DiTFlowConfig = field(default_factory=DiTFlowConfig)
