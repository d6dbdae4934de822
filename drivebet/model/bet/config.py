"""BeT's run config: the shared sections plus ``gpt`` (the MiniGPT trunk) and ``bet``."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.config import require
from drivebet.model.config import GPTConfig
from drivebet.train_config import RunConfig


@dataclass
class BeTConfig:
    """BeT: k-means bins over the normalised training chunks, a bin head (focal) and per-bin offsets (L1)."""

    bins: int = 64                   # k-means clusters, fitted once before training
    kmeans_iters: int = 50           # Lloyd iterations after k-means++ seeding
    kmeans_samples: int = 50000      # chunks drawn (seeded) from the train split for the fit
    hidden: int = 256
    focal_gamma: float = 2.0
    offset_weight: float = 5.0       # L1 of (bin centre + its offset) vs target, normalised units

    def __post_init__(self) -> None:
        require(self.bins >= 2, "bins", f"must be >= 2, got {self.bins}")
        require(self.kmeans_iters >= 1, "kmeans_iters", f"must be >= 1, got {self.kmeans_iters}")
        require(self.kmeans_samples >= self.bins, "kmeans_samples",
                f"must be >= bins ({self.bins}), got {self.kmeans_samples}")
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(self.focal_gamma >= 0.0, "focal_gamma", f"must be >= 0, got {self.focal_gamma}")
        require(self.offset_weight >= 0.0, "offset_weight", f"must be >= 0, got {self.offset_weight}")


@dataclass
class BeTRunConfig(RunConfig):
    """A BeT run."""

    model: Literal["bet"] = "bet"
    gpt: GPTConfig = field(default_factory=GPTConfig)
    bet: BeTConfig = field(default_factory=BeTConfig)
