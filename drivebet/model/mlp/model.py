"""The regression baseline (AD-MLP analogue): the VQ-BeT encoders, flattened, an MLP to the chunk."""

from __future__ import annotations

import torch
from torch import nn

from drivebet.model.config import CHANNELS
from drivebet.model.encoders import ObservationEncoder, mlp
from drivebet.model.mlp.config import MLPRunConfig
from drivebet.model.rvq import masked_mean


class MLPPlanner(nn.Module):
    """One deterministic chunk per observation, trained with masked L1 or L2."""

    def __init__(self, cfg: MLPRunConfig, dims: dict[str, int]):
        super().__init__()
        self.cfg = cfg.mlp
        self.horizon = dims["horizon"]
        self.encoder = ObservationEncoder(dims, cfg.mlp.token_dim, cfg.encoder)
        width = self.encoder.num_tokens * cfg.mlp.token_dim
        self.net = mlp([width] + [cfg.mlp.hidden] * cfg.mlp.layers + [self.horizon * CHANNELS], cfg.mlp.dropout)

    def policy_parameters(self) -> list[nn.Parameter]:
        """Every parameter (there is no stage 1)."""
        return list(self.parameters())

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation -> the encoded tokens, flattened, (B, L * D); absent objects contribute 0."""
        tokens, present = self.encoder(obs)                                    # (B, L, D), (B, L)
        return (tokens * present[..., None]).flatten(1)

    def predict(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation -> normalised chunk (B, T, 3)."""
        return self.net(self.encode(obs)).view(-1, self.horizon, CHANNELS)

    def policy_loss(self, obs: dict[str, torch.Tensor], target: torch.Tensor,
                    mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Masked L1 or L2 between the predicted and the target chunk (normalised units)."""
        err = self.predict(obs) - target
        loss = masked_mean(err.abs() if self.cfg.loss == "l1" else err.pow(2), mask)
        return loss, {f"{self.cfg.loss}_loss": loss}

    def plan(self, obs: dict[str, torch.Tensor], num_samples: int, greedy: bool, temperature: float,
             top_k: int | None, generator: torch.Generator | None) -> tuple[torch.Tensor, None, None]:
        """-> the one prediction repeated S times (B, S, T, 3); a regressor has no codes to sample."""
        chunk = self.predict(obs)
        return chunk[:, None].expand(-1, num_samples, -1, -1), None, None

    def export_controls(self) -> dict[str, tuple[int, ...]]:
        """No inputs besides the observation: a regressor has nothing to draw."""
        return {}

    def traced_plan(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """-> chunks (B, 1, T, 3) normalised: the one prediction (the caller repeats it S times)."""
        return {"chunks": self.predict(obs)[:, None]}
