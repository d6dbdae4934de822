"""The run configuration: which model kind, its sections, and how to train it (``configs/<kind>.yaml``).

``RunConfig`` holds what every kind shares; each kind's subclass (``drivebet/model/<kind>/config.py``) adds
its own sections, so a run's ``config.json`` carries its kind's sections only. ``RUN_VERSION`` is the
format of that ``run`` entry; ``run_config`` reads any version (``migrate_run``).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from drivebet.config import from_dict, require
from drivebet.errors import ConfigError
from drivebet.model.config import EncoderConfig
from drivebet.model.registry import DEFAULT_KIND, MODEL_KINDS, run_config_class

# 1: every kind's sections, whatever the run's kind; dataclass defaults of some keys were the values of runs
#    written before the key existed. 2: the run's kind's sections only; defaults are configs/<kind>.yaml's.
#    3: the command vocabulary may hold "free" (encoder.command_free) and training drops commands to it
#    (train.command_dropout).
RUN_VERSION = 3
# dotted key -> the value a version-1 config that lacks the key means (today's default differs)
LEGACY_V1 = {"rvq.num_quantizers": 2, "rvq.residual": "none", "rvq.frame": "ego"}
# ... and a version-1 or -2 config: the 3 hindsight commands only (an nn.Embedding(3, D) where use_command was on)
LEGACY_V2 = {"encoder.command_free": False, "train.command_dropout": 0.0}


def _is_count(v: object) -> bool:
    """A repeat count: an integer >= 1 (not a bool)."""
    return isinstance(v, int) and not isinstance(v, bool) and v >= 1


@dataclass
class TrainConfig:
    """Optimisation and bookkeeping. Stage 1 (a kind's pre-stage) runs ``rvq_steps``, stage 2 ``steps``."""

    seed: int = 0
    threads: int | Literal["auto"] = 1   # intra-op threads; auto (opt-in, load-following): drivebet.cpu
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"  # stage 2 autocast; auto: bf16 where the CPU has
                                     # bf16 hardware (else fp32); on CUDA bf16 where supported, else fp16 + grad scaler
    device: Literal["auto", "cpu", "cuda"] = "auto"      # auto: cuda when torch sees a GPU, else cpu
    batch_size: int = 256
    rvq_steps: int = 2000            # stage 1 (kinds declaring one: VQ-BeT's RVQ-VAE); ignored by the others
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
    # repeat_closing only for the closing-leader samples the expert braked in: command keep and a target that keeps
    # the lane (``kept_lane``); the hindsight lane changes away from a closing leader stay drawn once, so the repeats
    # teach "told keep behind a closing leader: brake" without also teaching "change lanes" under keep
    closing_kept: bool = False
    # samples told left / right whose target keeps the ego's lane (refused-wish commands: the asked lane is blocked)
    # are drawn repeat_refused times per epoch: they are ~2 % of the samples and ~20 % of the told ones, and a
    # planner that sees few of them changes into a blocked lane when told to; needs samples with lanes_ahead
    repeat_refused: int = 1
    # with encoder.use_command: each stage-2 refused-wish sample trains under "keep" instead of its told side with
    # this probability (before command_dropout, which may still make it free): its keep target answers both, and
    # refused-wish labelling takes exactly the stay-behind-a-slow-leader states away from "keep"
    refused_keep: float = 0.0
    # with encoder.use_command: each stage-2 keep sample whose target keeps the lane while a car stays alongside in
    # the lane beside (``neighbours``: within 2 m bumper to bumper, closing < 1 m/s either way) trains told towards
    # that lane with this probability (before command_dropout): the expert never changed into it, and hindsight
    # commands tell left / right only where the change happened, so a planner told towards a blocked lane has
    # seen almost only changes (drivebet.train.sampling.blocked_tells); needs samples with neighbours and lanes_ahead
    blocked_told: float = 0.0
    repeat_blocked: int = 1          # those blocked keep samples drawn this many times per epoch
    # encoder.use_command with command_free: each stage-2 sample's hindsight command (from the ego's future lane) is
    # replaced by "free" with this probability, a pure function of (seed, step) as the batches: one model that
    # plans freely under free and follows keep / left / right when given them
    command_dropout: float = 0.5
    # stage 1 (VQ-BeT's RVQ-VAE) draws each train sample whose target's last waypoint lies more than braking_m behind
    # constant velocity (the ego's speed times that waypoint's time) rvq_repeat_braking times per epoch: braking
    # chunks are a few per cent of highway driving, and codebooks fitted on the plain draw reconstruct them metres
    # too far (docs/results/2026-12-25-braking-codebook-and-commit.md); the policy's draw is unchanged, and a warm
    # start (train.init), which keeps its run's codebooks and skips stage 1 as it skips rvq_steps, does not use it
    rvq_repeat_braking: int = 1
    braking_m: float = 20.0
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
        require(_is_count(self.repeat_refused), "repeat_refused", f"must be an integer >= 1, got {self.repeat_refused}")
        require(0.0 <= self.refused_keep <= 1.0, "refused_keep", f"must be in [0, 1], got {self.refused_keep}")
        require(0.0 <= self.blocked_told <= 1.0, "blocked_told", f"must be in [0, 1], got {self.blocked_told}")
        require(_is_count(self.repeat_blocked), "repeat_blocked", f"must be an integer >= 1, got {self.repeat_blocked}")
        require(0.0 <= self.command_dropout <= 1.0, "command_dropout", f"must be in [0, 1], got {self.command_dropout}")
        require(not self.closing_kept or self.repeat_closing > 1, "closing_kept",
                "repeats only closing-leader samples: set train.repeat_closing > 1 with it")
        require(self.closing_ttc_s > 0, "closing_ttc_s", f"must be > 0 s, got {self.closing_ttc_s}")
        require(_is_count(self.rvq_repeat_braking), "rvq_repeat_braking",
                f"must be an integer >= 1, got {self.rvq_repeat_braking}")
        require(self.braking_m > 0, "braking_m", f"must be > 0 m, got {self.braking_m}")
        bad = {k: v for k, v in self.repeat.items() if not _is_count(v)}
        require(not bad, "repeat", f"each source's repeat count must be an integer >= 1, got {bad}")


@dataclass
class RunConfig:
    """Everything ``drivebet train`` needs; stored as ``RUN/config.json`` under ``run``.

    The sections every kind has; ``MODEL_KINDS[model].config`` is the subclass with the kind's own.
    ``from_dict`` / ``load_config`` build that subclass (``config_class``), so ``RunConfig`` is what callers
    name and the kind's subclass is what they get."""

    model: str                       # a kind of drivebet.model.registry.MODEL_KINDS
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def __post_init__(self) -> None:
        require(self.model in MODEL_KINDS, "model", f"{self.model!r} is not one of {list(MODEL_KINDS)}")
        require(type(self) is run_config_class(self.model), "model",
                f"{self.model!r} is configured by {MODEL_KINDS[self.model].config}, not {type(self).__name__}")
        require(self.encoder.use_command or self.train.refused_keep == 0, "train.refused_keep",
                f"is {self.train.refused_keep}, but encoder.use_command is false: the model reads no command")
        require(self.encoder.use_command or self.train.blocked_told == 0, "train.blocked_told",
                f"is {self.train.blocked_told}, but encoder.use_command is false: the model reads no command")
        require(self.train.rvq_repeat_braking == 1 or MODEL_KINDS[self.model].stage1, "train.rvq_repeat_braking",
                f"is {self.train.rvq_repeat_braking}, but {self.model!r} has no stage 1 (no codebook to fit)")
        require(not (self.encoder.use_command and not self.encoder.command_free and self.train.command_dropout > 0),
                "train.command_dropout", f"is {self.train.command_dropout}, but encoder.command_free is false: there "
                "is no free command to drop to (set train.command_dropout=0 or encoder.command_free=true)")

    @classmethod
    def config_class(cls, data: dict[str, Any]) -> type[RunConfig]:
        """The subclass of the kind ``data["model"]`` names (``DEFAULT_KIND`` when it names none)."""
        kind = data.get("model", DEFAULT_KIND)
        require(isinstance(kind, str) and kind in MODEL_KINDS, "model", f"{kind!r} is not one of {list(MODEL_KINDS)}")
        return run_config_class(kind)

    @property
    def plan_residual(self) -> str:
        """What the target is tokenised relative to: "none" (the chunk itself) or "cv" (``drivebet.normalize``)."""
        return "none"

    @property
    def plan_frame(self) -> str:
        """The frame the model sees its target in: "ego" or "lane" (``drivebet.normalize``)."""
        return "ego"


def migrate_run(run: dict[str, Any], version: int) -> dict[str, Any]:
    """A stored ``run`` entry of format ``version`` as a version-``RUN_VERSION`` one (a copy).

    Version 1: a key the config lacks gets its ``LEGACY_V1`` value, and the sections of other kinds go.
    Versions 1 and 2: a key the config lacks gets its ``LEGACY_V2`` value. A current entry comes back equal."""
    run = copy.deepcopy(run)
    kind = run.get("model", DEFAULT_KIND)
    if version >= RUN_VERSION or kind not in MODEL_KINDS:
        return run                       # run_config names an unknown kind
    sections = {f.name for f in dataclasses.fields(run_config_class(kind))}
    legacy = {**(LEGACY_V1 if version < 2 else {}), **LEGACY_V2}
    for key, value in legacy.items():
        section, leaf = key.split(".")
        if section in sections:
            run.setdefault(section, {}).setdefault(leaf, value)
    return {k: v for k, v in run.items() if k in sections} if version < 2 else run


def run_config(run: dict[str, Any], version: int, prefix: str = "run.") -> RunConfig:
    """The ``RunConfig`` of a stored ``run`` entry of format ``version`` (``migrate_run``); a ConfigError
    naming the key (after ``prefix``) that is unknown or invalid, or a version newer than this code reads."""
    if not isinstance(version, int) or version > RUN_VERSION:
        raise ConfigError(f"version: {version!r} is newer than this drivebet reads (up to {RUN_VERSION})")
    return from_dict(RunConfig, migrate_run(run, version), prefix)
