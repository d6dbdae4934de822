"""The model kinds: ONE table from a run config's ``model:`` value to the kind's package and what it declares.

A kind is a package ``drivebet/model/<kind>/`` with ``config.py`` (its ``RunConfig`` subclass: the shared
``encoder`` and ``train`` sections plus its own, defaults equal to ``configs/<kind>.yaml``) and
``model.py`` (its ``nn.Module``, built as ``Class(cfg, dims)``). The module provides
``drivebet.model.protocol.PlannerModel``; the optional hooks it has are declared here, and the
trainer, the exporter and the planner call a hook only where its kind declares it:

- ``stage1``: a gradient stage 1 of ``train.rvq_steps`` steps before the policy (``Stage1``: VQ-BeT's RVQ-VAE);
- ``fits_data``: a one-shot fit on the whole train split before training (``FitsData``: BeT's k-means bins,
  ARBeT's BPE merges), kept in the module's buffers so that ``Planner.load`` needs nothing else;
- ``policy_targets``: stage 2 reads fixed per-sample values of the frozen stage 1, computed once per train
  sample when stage 2 starts (``PolicyTargets``);
- ``exports``: ``export_controls`` / ``traced_plan`` (``Exportable``: ``drivebet export``); where a kind has
  none, ``no_export`` says why;
- ``flow_export`` (with ``exports``): instead, ``encode`` / ``velocity`` as graphs of their own and the ODE loop
  outside them (``FlowExportable``: DiTFlow);
- ``primary_bias``: ``plan`` takes log-odds added to the primary code's logits (``PrimaryBias``);
- ``tokenizer``: plans are token strings whose round trip ``eval compare`` reports;
- ``reference``: the kind benchmarks quote other kinds' latency and speed against.

This module imports no torch: the config layer validates ``model:`` against ``MODEL_KINDS``.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from drivebet.model.protocol import PlannerModel
    from drivebet.train_config import RunConfig

DEFAULT_KIND = "vqbet"   # the kind of a run config without a ``model:`` key


@dataclass(frozen=True)
class ModelKind:
    """Where a kind lives (package ``drivebet.model.<name>``, its module class and run-config class) and the
    optional hooks it declares (module docstring)."""

    cls: str
    config: str
    summary: str
    stage1: bool = False
    fits_data: bool = False
    policy_targets: bool = False
    exports: bool = True
    no_export: str = ""
    flow_export: bool = False
    primary_bias: bool = False
    tokenizer: bool = False
    reference: bool = False
    samples: bool = True            # its K plans can differ (False: a regressor repeats one plan)


MODEL_KINDS: dict[str, ModelKind] = {
    "vqbet": ModelKind("VQBeT", "VQBeTRunConfig", "RVQ-VAE codes + MiniGPT code/offset heads",
                       stage1=True, policy_targets=True, primary_bias=True, reference=True),
    "mlp": ModelKind("MLPPlanner", "MLPRunConfig", "MLP regression baseline", samples=False),
    "ditflow": ModelKind("DiTFlow", "DiTFlowRunConfig", "flow-matching diffusion transformer, Euler integration",
                         flow_export=True),
    "bet": ModelKind("BeT", "BeTRunConfig", "k-means bins + MiniGPT bin/offset heads", fits_data=True),
    "arbet": ModelKind("ARBeT", "ARBeTRunConfig", "autoregressive transformer over directional-step BPE tokens",
                       fits_data=True, tokenizer=True, exports=False,
                       no_export="its plan is a data-dependent loop: one transformer pass per token with a growing "
                                 "key/value cache until every string holds T waypoint marks, then the BPE tokenizer "
                                 "(numpy) decodes the tokens to waypoints; a one-token step graph with the cache as "
                                 "inputs and outputs and that loop outside it are not written"),
}


def is_reference_kind(name: str) -> bool:
    """Whether ``name`` is the kind benchmarks quote the others against (``reference``); False for a name that is
    no model kind (a reference planner such as ``cv``)."""
    kind = MODEL_KINDS.get(name)
    return kind is not None and kind.reference


def run_config_class(kind: str) -> type[RunConfig]:
    """The ``RunConfig`` subclass of ``kind`` (``drivebet.model.<kind>.config``)."""
    return getattr(importlib.import_module(f"drivebet.model.{kind}.config"), MODEL_KINDS[kind].config)


def build_model(cfg: RunConfig, dims: dict[str, int]) -> PlannerModel:
    """The network ``cfg.model`` names, sized for the feature ``dims`` of its samples."""
    cls = getattr(importlib.import_module(f"drivebet.model.{cfg.model}.model"), MODEL_KINDS[cfg.model].cls)
    return cls(cfg, dims)


def stage1_steps(cfg: RunConfig) -> int:
    """Gradient steps of the pre-stage ``cfg.model`` trains before the policy (0 when it has none)."""
    return cfg.train.rvq_steps if MODEL_KINDS[cfg.model].stage1 else 0
