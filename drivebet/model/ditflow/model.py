"""DiTFlow: a flow-matching diffusion transformer over the T waypoints of the normalised chunk.

Training: x1 the target chunk (T, 3), x0 ~ N(0, I), t ~ U(0, 1), x_t = (1 - t) x0 + t x1; the
network predicts the velocity x1 - x0 from (x_t, t, observation), masked MSE over valid
waypoints. One token per waypoint, bidirectional attention; the observation vector and the
time embedding are summed into the adaLN conditioning of every block (no cross-attention).

Planning: Euler integration of dx/dt = v(x, t) from t = 0 to 1 in ``steps`` equal steps
(``ditflow.steps`` of the run config; the attribute ``steps`` may be changed on a loaded model).
K plans are K noise draws, integrated in one batch. Sampled x0 is N(0, temperature^2 I);
``greedy`` starts from x0 = 0, the prior's mode: deterministic, and for a state with two
symmetric manoeuvres it can land between them (sample for multimodal plans). ``top_k`` has
no meaning here and is ignored. Export (``FlowExportable``): ``encode`` and ``velocity`` are graphs of their
own and the Euler loop of ``integrate`` runs beside them in numpy (``drivebet.onnx_planner``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn

from drivebet.model.adaln import AdaLNTransformer, ObservationVector
from drivebet.model.config import CHANNELS
from drivebet.model.rvq import masked_mean

if TYPE_CHECKING:
    from drivebet.model.ditflow.config import DiTFlowRunConfig


def time_features(t: torch.Tensor, n: int) -> torch.Tensor:
    """t (B,) in [0, 1] -> (B, n) sinusoids [sin(1000 t f_i), cos(1000 t f_i)], f_i geometric from 1 to 1e-4."""
    freqs = torch.exp(-math.log(1e4) * torch.arange(n // 2, dtype=torch.float32, device=t.device) / (n // 2))   # (n/2,)
    angle = 1000.0 * t[:, None] * freqs[None]
    return torch.cat([angle.sin(), angle.cos()], dim=-1)


class DiTFlow(nn.Module):
    """Velocity network v(x_t, t | obs) and its Euler sampler."""

    def __init__(self, cfg: DiTFlowRunConfig, dims: dict[str, int]):
        super().__init__()
        c = cfg.ditflow
        d = c.trunk.n_embd
        self.horizon, self.time_dim = dims["horizon"], c.time_features
        self.steps = c.steps
        self.obs = ObservationVector(dims, d, cfg.encoder)
        self.time = nn.Sequential(nn.Linear(c.time_features, d), nn.SiLU(), nn.Linear(d, d))
        self.embed = nn.Linear(CHANNELS, d)
        self.pos = nn.Parameter(torch.zeros(1, self.horizon, d))
        nn.init.normal_(self.pos, std=0.02)
        self.net = AdaLNTransformer(c.trunk, CHANNELS)

    def policy_parameters(self) -> list[nn.Parameter]:
        """Every parameter (no pre-stage)."""
        return list(self.parameters())

    def encode(self, obs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Normalised observation -> the (B, D) vector that conditions every block."""
        return self.obs(obs)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (N, T, 3) at flow time t (N,), observation vector cond (N, D) -> velocity (N, T, 3)."""
        c = cond + self.time(time_features(t, self.time_dim))                  # (N, D)
        return self.net(self.embed(x) + self.pos, c, causal=False)

    def policy_loss(self, obs: dict[str, torch.Tensor], target: torch.Tensor,
                    mask: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Masked MSE between the predicted and the true velocity x1 - x0 (normalised units)."""
        b = target.shape[0]
        x1 = target * mask[..., None]                                          # invalid waypoints: 0, not scored
        x0 = torch.randn_like(x1)
        t = torch.rand(b, device=target.device)
        xt = (1.0 - t[:, None, None]) * x0 + t[:, None, None] * x1
        loss = masked_mean((self.velocity(xt, t, self.encode(obs)) - (x1 - x0)).pow(2), mask)
        return loss, {"flow_loss": loss}

    def plan(self, obs: dict[str, torch.Tensor], num_samples: int, greedy: bool, temperature: float,
             top_k: int | None, generator: torch.Generator | None) -> tuple[torch.Tensor, None, None]:
        """-> normalised chunks (B, S, T, 3) after ``self.steps`` Euler steps; S noise draws in one batch."""
        cond = self.encode(obs)                                                # (B, D)
        b = cond.shape[0]
        cond = cond.repeat_interleave(num_samples, dim=0)                      # (B*S, D)
        shape = (b * num_samples, self.horizon, CHANNELS)
        if greedy:
            x = torch.zeros(shape, device=cond.device)
        else:
            x = torch.randn(shape, generator=generator, device=cond.device) * temperature
        return self.integrate(x, cond).view(b, num_samples, self.horizon, CHANNELS), None, None

    def integrate(self, x: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Euler integration from t = 0 to 1 in ``self.steps`` steps: x0 (N, T, 3), cond (N, D) -> x1 (N, T, 3)."""
        dt = 1.0 / self.steps
        for i in range(self.steps):
            x = x + dt * self.velocity(x, torch.full_like(x[:, 0, 0], i * dt), cond)
        return x
