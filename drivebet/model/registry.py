"""The model kinds: a run config's ``model:`` value -> the module and class that build its network.

Every kind is an ``nn.Module`` built as ``Class(cfg: RunConfig, dims)`` that provides
``policy_parameters()``, ``policy_loss(obs, target, mask) -> (loss, logs)`` and
``plan(obs, num_samples, greedy, temperature, top_k, generator) -> (chunks, codes | None,
probs | None)`` on normalised tensors. Two optional pre-stages run before ``policy_loss``:

- a gradient stage 1 of ``train.rvq_steps`` steps (``stage1_parameters()`` and
  ``rvq_loss(target, mask)``): VQ-BeT's RVQ-VAE, for kinds with ``stage1=True``;
- a one-shot fit on the whole train split (``fit_data(target, mask, target_mean, target_std, seed)``): BeT's k-means
  bins, ARBeT's BPE merges. What it fits lives in the module's buffers, so it is saved with
  the weights and ``Planner.load`` needs nothing else.

A kind whose stage-2 loss reads fixed per-sample values of its frozen stage 1 (VQ-BeT: the
target's RVQ codes and their decoded chunk) provides ``policy_targets(target, mask) -> dict of
(N, ...) tensors`` and takes them as ``policy_loss(obs, target, mask, targets)``: the trainer then
computes them once per train sample when stage 2 starts instead of at every step.

This module imports no torch: the config layer validates ``model:`` against ``MODEL_KINDS``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from torch import nn

    from drivebet.train_config import RunConfig


@dataclass(frozen=True)
class ModelKind:
    """Where a kind's class lives, and which pre-stages it has."""

    module: str
    cls: str
    stage1: bool = False            # trains a gradient stage 1 of train.rvq_steps steps
    samples: bool = True            # its K plans can differ (False: a regressor repeats one plan)
    summary: str = ""


MODEL_KINDS: dict[str, ModelKind] = {
    "vqbet": ModelKind("drivebet.model.vqbet", "VQBeT", stage1=True,
                       summary="RVQ-VAE codes + MiniGPT code/offset heads"),
    "mlp": ModelKind("drivebet.model.mlp", "MLPPlanner", samples=False, summary="MLP regression baseline"),
    "ditflow": ModelKind("drivebet.model.ditflow", "DiTFlow",
                         summary="flow-matching diffusion transformer, Euler integration"),
    "bet": ModelKind("drivebet.model.bet", "BeT", summary="k-means bins + MiniGPT bin/offset heads"),
    "arbet": ModelKind("drivebet.model.arbet", "ARBeT",
                       summary="autoregressive transformer over directional-step BPE tokens"),
}


def build_model(cfg: RunConfig, dims: dict[str, int]) -> nn.Module:
    """The network ``cfg.model`` names, sized for the feature ``dims`` of its samples."""
    kind = MODEL_KINDS[cfg.model]
    cls = getattr(importlib.import_module(kind.module), kind.cls)
    return cls(cfg, dims)


def stage1_steps(cfg: RunConfig) -> int:
    """Gradient steps of the pre-stage ``cfg.model`` trains before the policy (0 when it has none)."""
    return cfg.train.rvq_steps if MODEL_KINDS[cfg.model].stage1 else 0


def fit_data(model: Any, target: Any, mask: Any, target_mean: Any, target_std: Any, seed: int) -> None:
    """Run the model's one-shot fit, if it has one, on the normalised train targets (N, T, 3) with
    their mask (N, T) and the normalisation (T, 3) that maps them back to metres."""
    fit = getattr(model, "fit_data", None)
    if fit is not None:
        fit(target, mask, target_mean, target_std, seed)
