"""ARBeT's run config: the shared sections plus ``arbet``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.config import require
from drivebet.model.config import GPTConfig
from drivebet.train_config import RunConfig


@dataclass
class ARBeTConfig:
    """Autoregressive planner over directional-step tokens (8 compass steps on a grid, BPE merges)."""

    cell: float = 0.25               # m, grid cell (x and y) the waypoints are snapped to
    merges: int = 1024               # BPE merges learned on the train split (vocabulary = 12 + merges)
    max_tokens: int = 32             # tokens per plan after BOS (longer token strings are cut)
    trunk: GPTConfig = field(default_factory=GPTConfig)   # layers / heads / width / dropout (causal)
    temperature: float = 0.7         # sampling temperature at plan(temperature=1); plan's value multiplies it

    def __post_init__(self) -> None:
        require(self.cell > 0.0, "cell", f"must be > 0, got {self.cell}")
        require(self.merges >= 0, "merges", f"must be >= 0, got {self.merges}")
        require(self.max_tokens >= 1, "max_tokens", f"must be >= 1, got {self.max_tokens}")
        require(self.temperature > 0.0, "temperature", f"must be > 0, got {self.temperature}")


@dataclass
class ARBeTRunConfig(RunConfig):
    """An ARBeT run."""

    model: Literal["arbet"] = "arbet"
    arbet: ARBeTConfig = field(default_factory=ARBeTConfig)
