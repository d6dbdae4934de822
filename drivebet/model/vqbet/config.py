"""VQ-BeT's run config: the shared sections plus ``rvq`` (the RVQ-VAE), ``gpt`` (the MiniGPT) and ``heads``
(code and offset heads); the defaults are ``configs/vqbet.yaml``'s."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.model.config import GPTConfig, HeadConfig, RVQConfig
from drivebet.train_config import RunConfig


@dataclass
class VQBeTRunConfig(RunConfig):
    """A VQ-BeT run: tokens of the RVQ-VAE over the chunk, predicted by the MiniGPT's code and offset heads."""

    model: Literal["vqbet"] = "vqbet"
    rvq: RVQConfig = field(default_factory=RVQConfig)
    gpt: GPTConfig = field(default_factory=GPTConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)

    @property
    def plan_residual(self) -> str:
        return self.rvq.residual

    @property
    def plan_frame(self) -> str:
        return self.rvq.frame
