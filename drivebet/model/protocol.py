"""What a model kind's ``nn.Module`` provides, as ``typing.Protocol`` classes; all tensors are normalised.

``PlannerModel`` is what every kind has. The others are optional hooks, each called only for a kind whose
``drivebet.model.registry.MODEL_KINDS`` entry declares it (the flag named in each docstring); a test
checks that every kind's class has exactly the hooks its entry declares.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import torch
from torch import nn

Obs = dict[str, torch.Tensor]
Logs = dict[str, torch.Tensor]


@runtime_checkable
class PlannerModel(Protocol):
    """Every kind: its trained parameters, its observation encoding, its loss and its plans."""

    def policy_parameters(self) -> list[nn.Parameter]:
        """The parameters the policy stage trains."""

    def encode(self, obs: Obs) -> torch.Tensor:
        """Normalised observation -> the (B, D) features the kind's head reads."""

    def policy_loss(self, obs: Obs, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, Logs]:
        """target (B, T, 3), mask (B, T) -> the loss and its logged terms."""

    def plan(self, obs: Obs, num_samples: int, greedy: bool, temperature: float, top_k: int | None,
             generator: torch.Generator | None) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
        """-> chunks (B, S, T, 3), codes (B, S, Nq) or None, probabilities (B, S) or None."""


@runtime_checkable
class Stage1(Protocol):
    """``stage1``: a gradient pre-stage, trained first and then frozen."""

    def stage1_parameters(self) -> list[nn.Parameter]:
        """The parameters stage 1 trains."""

    def stage1_loss(self, target: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, Logs]:
        """target (B, T, 3), mask (B, T) -> stage 1's loss and its logged terms."""

    def stage1_reconstruction(self, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """target (B, T, 3), mask (B, T) -> stage 1's reconstruction (B, T, 3), what validation scores."""

    def freeze_stage1(self) -> None:
        """Put stage 1 in eval mode without gradients (after ``train()``: stage 2 leaves it as it is)."""


@runtime_checkable
class FitsData(Protocol):
    """``fits_data``: a one-shot fit on the whole train split, kept in buffers."""

    def fit_data(self, target: torch.Tensor, mask: torch.Tensor, target_mean: torch.Tensor,
                 target_std: torch.Tensor, seed: int) -> None:
        """Fit on target (N, T, 3), mask (N, T), with the normalisation (T, 3) that maps them to metres."""


@runtime_checkable
class PolicyTargets(Protocol):
    """``policy_targets``: stage 2's loss reads per-sample values of the frozen stage 1."""

    def policy_targets(self, target: torch.Tensor, mask: torch.Tensor) -> dict[str, torch.Tensor]:
        """target (N, T, 3), mask (N, T) -> {name: (N, ...)}, passed back as ``policy_loss(..., targets)``."""


@runtime_checkable
class Exportable(Protocol):
    """``exports``: ``plan`` with its randomness as inputs, in operators an ONNX graph has (``drivebet.export``)."""

    def export_controls(self) -> dict[str, tuple[int, ...]]:
        """The inputs ``traced_plan`` takes besides the observation, each with its trailing shape."""

    def traced_plan(self, obs: Obs, **controls: torch.Tensor) -> dict[str, torch.Tensor]:
        """-> {"chunks": (B, S, T, 3), and the kind's other outputs}."""


@runtime_checkable
class FlowExportable(Protocol):
    """``exports`` for a flow kind (DiTFlow): the observation vector and the velocity field as graphs of their
    own, the ODE loop outside them (``drivebet.export``: any step count at plan time, not unrolled)."""

    steps: int
    horizon: int

    def encode(self, obs: Obs) -> torch.Tensor:
        """Normalised observation -> the (B, D) vector that conditions the velocity field."""

    def velocity(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """x (N, T, 3) at flow time t (N,), cond (N, D) -> dx/dt (N, T, 3); Euler from t = 0 (x0) to 1 plans."""


@runtime_checkable
class PrimaryBias(Protocol):
    """``primary_bias``: ``plan`` takes ``primary_bias`` (B, K), log-odds added to the primary code's logits."""

    def plan(self, obs: Obs, num_samples: int, greedy: bool, temperature: float, top_k: int | None,
             generator: torch.Generator | None, primary_bias: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``PlannerModel.plan`` with the bias."""
