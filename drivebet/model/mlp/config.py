"""The MLP baseline's run config: the shared sections plus ``mlp``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.config import require
from drivebet.train_config import RunConfig


@dataclass
class MLPConfig:
    """The regression baseline: the same encoders, flattened, then an MLP to the chunk."""

    token_dim: int = 64              # width of each encoded observation token
    hidden: int = 512
    layers: int = 3
    dropout: float = 0.1
    loss: Literal["l1", "l2"] = "l1"

    def __post_init__(self) -> None:
        require(self.token_dim > 0, "token_dim", f"must be > 0, got {self.token_dim}")
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(self.layers >= 1, "layers", f"must be >= 1, got {self.layers}")
        require(0.0 <= self.dropout < 1.0, "dropout", f"must be in [0, 1), got {self.dropout}")


@dataclass
class MLPRunConfig(RunConfig):
    """An MLP regression run."""

    model: Literal["mlp"] = "mlp"
    mlp: MLPConfig = field(default_factory=MLPConfig)
