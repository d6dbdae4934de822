"""The run configuration: which model, its parts, and how to train it (``configs/vqbet.yaml``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.config import require
from drivebet.model.config import (
    ARBeTConfig,
    BeTConfig,
    DiTFlowConfig,
    EncoderConfig,
    GPTConfig,
    HeadConfig,
    MLPConfig,
    RVQConfig,
)
from drivebet.model.registry import MODEL_KINDS


def _is_count(v: object) -> bool:
    """A repeat count: an integer >= 1 (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 1


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping. Stage 1 (RVQ-VAE) runs ``rvq_steps``, stage 2 ``steps``."""

    seed: int = 0
    threads: int | Literal["auto"] = 1   # intra-op threads; auto (opt-in, load-following): drivebet.cpu
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"  # stage 2 autocast; auto: bf16 where the CPU has
                                     # bf16 hardware (else fp32); on CUDA bf16 where supported, else fp16 + grad scaler
    device: Literal["auto", "cpu", "cuda"] = "auto"      # auto: cuda when torch sees a GPU, else cpu
    batch_size: int = 256
    rvq_steps: int = 2000            # stage 1; ignored by the MLP baseline
    rvq_lr: float = 1e-3
    steps: int = 6000                # stage 2: encoders + GPT + heads (or the MLP)
    lr: float = 5e-4
    min_lr_ratio: float = 0.05       # cosine decays to lr * min_lr_ratio
    warmup_steps: int = 100          # linear warmup, per stage
    weight_decay: float = 0.01
    betas: tuple[float, float] = (0.9, 0.95)
    grad_clip: float = 1.0           # max global grad norm; 0 disables clipping
    checkpoint_every: int = 250      # steps between atomic training checkpoints
    val_every: int = 0               # steps between validations; 0 = once per epoch
    val_limit: int = 4096            # validate on at most this many val samples (first ones)
    progress: bool = True            # tqdm bar
    repeat: dict[str, int] = field(default_factory=dict)  # scene source -> times each of its train samples is
                                     # drawn per epoch, e.g. {dagger: 20} (sources: highway-env, sumo, dagger, highd)
    # samples whose observation shows an in-lane leader closing in (``neighbours`` slot ego_ahead: gap / closing
    # speed < closing_ttc_s, closing > 0.5 m/s) are drawn repeat_closing times per epoch (car following under a
    # closing leader is under 1 % of highway driving, and the planner must brake there); needs samples built
    # with ``observation.neighbours``
    repeat_closing: int = 1
    closing_ttc_s: float = 6.0
    init: str | None = None          # warm start from this run folder: its weights, its normalisation stats and
                                     # its one-shot fits (RVQ codebooks, bins, merges); stage 1 is skipped

    def __post_init__(self) -> None:
        require(self.threads == "auto" or self.threads >= 1, "threads", f"must be >= 1 or auto, got {self.threads}")
        require(self.batch_size >= 1, "batch_size", f"must be >= 1, got {self.batch_size}")
        require(self.rvq_steps >= 0, "rvq_steps", f"must be >= 0, got {self.rvq_steps}")
        require(self.steps >= 1, "steps", f"must be >= 1, got {self.steps}")
        require(self.lr > 0.0, "lr", f"must be > 0, got {self.lr}")
        require(self.rvq_lr > 0.0, "rvq_lr", f"must be > 0, got {self.rvq_lr}")
        require(0.0 <= self.min_lr_ratio <= 1.0, "min_lr_ratio", f"must be in [0, 1], got {self.min_lr_ratio}")
        require(self.warmup_steps >= 0, "warmup_steps", f"must be >= 0, got {self.warmup_steps}")
        require(self.weight_decay >= 0.0, "weight_decay", f"must be >= 0, got {self.weight_decay}")
        require(all(0.0 <= b < 1.0 for b in self.betas), "betas", f"must be in [0, 1), got {list(self.betas)}")
        require(self.grad_clip >= 0.0, "grad_clip", f"must be >= 0, got {self.grad_clip}")
        require(self.checkpoint_every >= 1, "checkpoint_every", f"must be >= 1, got {self.checkpoint_every}")
        require(self.val_every >= 0, "val_every", f"must be >= 0, got {self.val_every}")
        require(self.val_limit >= 1, "val_limit", f"must be >= 1, got {self.val_limit}")
        require(_is_count(self.repeat_closing), "repeat_closing", f"must be an integer >= 1, got {self.repeat_closing}")
        require(self.closing_ttc_s > 0, "closing_ttc_s", f"must be > 0 s, got {self.closing_ttc_s}")
        bad = {k: v for k, v in self.repeat.items() if not _is_count(v)}
        require(not bad, "repeat", f"each source's repeat count must be an integer >= 1, got {bad}")


@dataclass
class RunConfig:
    """Everything ``drivebet train`` needs; stored as ``RUN/config.json`` under ``run``."""

    model: str = "vqbet"             # a kind of drivebet.model.registry.MODEL_KINDS
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    rvq: RVQConfig = field(default_factory=RVQConfig)
    gpt: GPTConfig = field(default_factory=GPTConfig)
    heads: HeadConfig = field(default_factory=HeadConfig)
    mlp: MLPConfig = field(default_factory=MLPConfig)
    ditflow: DiTFlowConfig = field(default_factory=DiTFlowConfig)
    bet: BeTConfig = field(default_factory=BeTConfig)
    arbet: ARBeTConfig = field(default_factory=ARBeTConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        require(self.model in MODEL_KINDS, "model", f"{self.model!r} is not one of {list(MODEL_KINDS)}")
