"""Hyperparameters of the shared model parts (encoders, RVQ-VAE, GPT trunk, code heads): one dataclass per
part, every value with its default, the defaults those of ``configs/vqbet.yaml``. A kind's own section
lives with the kind (``drivebet/model/<kind>/config.py``).

Feature sizes (history steps, ego / object feature counts, objects K, horizon T) are not
here: they come from the samples the model is trained on and are stored in the run's
``config.json`` under ``dims``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from drivebet.config import require

CHANNELS = 3  # target channels per waypoint: x, y, yaw
# The command a model may be given (encoder.use_command): the samples' hindsight labels 0 keep, 1 left, 2 right
# (``drivebet.samples.COMMANDS``, from the ego's future lane) and the model-side 3 free: no command, the planner
# decides (encoder.command_free; training drops the hindsight label to it with probability train.command_dropout)
COMMAND_NAMES = ("keep", "left", "right", "free")
FREE_COMMAND = COMMAND_NAMES.index("free")


@dataclass
class EncoderConfig:
    """Observation encoders: ego MLP, object-set encoder, command embedding."""

    hidden: int = 128                                   # hidden width of the ego / per-object MLPs
    objects: Literal["tokens", "pooled"] = "pooled"     # one masked-max-pooled token, or one token per object
    use_command: bool = False                           # add a token for the keep/left/right(/free) command
    command_free: bool = True                           # the command vocabulary holds free (id 3) besides keep /
                                                        # left / right; false: the 3 hindsight commands only
    dropout: float = 0.0

    @property
    def commands(self) -> tuple[str, ...]:
        """The commands the model reads (``COMMAND_NAMES``' first ones, by id): none without ``use_command``."""
        return COMMAND_NAMES[:4 if self.command_free else 3] if self.use_command else ()

    def __post_init__(self) -> None:
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(0.0 <= self.dropout < 1.0, "dropout", f"must be in [0, 1), got {self.dropout}")


@dataclass
class RVQConfig:
    """Residual VQ-VAE over the whole (T, 3) future chunk."""

    num_quantizers: int = 3          # Nq residual codebooks
    codebook_size: int = 16          # K codes per codebook
    latent_dim: int = 32
    hidden: int = 256                # encoder / decoder MLP width
    layers: int = 2                  # hidden layers in each of encoder and decoder
    ema_decay: float = 0.95          # EMA decay of codebook statistics
    commitment: float = 0.25         # weight of ||z - sg(q)||^2
    dead_code_threshold: float = 0.5  # a code whose EMA batch count falls below this is re-initialised
    # "cv": the chunk is tokenised (and planned) relative to the ego's constant-velocity chunk (x = speed * t, y = 0,
    # yaw = 0, ego frame), so the codes spend themselves on braking, speeding up and lateral moves instead of
    # on the speed the observation already holds; "none": the chunk itself
    residual: str = "cv"
    # "lane": the chunk is tokenised (and planned) in the ego's lane frame - origin at the ego's foot point on its
    # lane's centreline, x along the lane (drivebet.normalize.to_lane_frame) - so every keep-lane chunk ends at
    # y = 0 whatever the ego's offset and heading error now; "ego": the ego frame
    frame: str = "lane"

    def __post_init__(self) -> None:
        require(self.num_quantizers >= 1, "num_quantizers", f"must be >= 1, got {self.num_quantizers}")
        require(self.residual in ("none", "cv"), "residual", f"must be 'none' or 'cv', got {self.residual!r}")
        require(self.frame in ("ego", "lane"), "frame", f"must be 'ego' or 'lane', got {self.frame!r}")
        require(self.codebook_size >= 2, "codebook_size", f"must be >= 2, got {self.codebook_size}")
        require(self.latent_dim > 0, "latent_dim", f"must be > 0, got {self.latent_dim}")
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(self.layers >= 1, "layers", f"must be >= 1, got {self.layers}")
        require(0.0 < self.ema_decay < 1.0, "ema_decay", f"must be in (0, 1), got {self.ema_decay}")
        require(self.commitment >= 0.0, "commitment", f"must be >= 0, got {self.commitment}")
        require(self.dead_code_threshold >= 0.0, "dead_code_threshold",
                f"must be >= 0, got {self.dead_code_threshold}")


@dataclass
class GPTConfig:
    """Causal MiniGPT over [observation tokens..., action query]."""

    n_layer: int = 6
    n_head: int = 6
    n_embd: int = 120
    dropout: float = 0.1

    def __post_init__(self) -> None:
        require(self.n_layer >= 1, "n_layer", f"must be >= 1, got {self.n_layer}")
        require(self.n_head >= 1, "n_head", f"must be >= 1, got {self.n_head}")
        require(self.n_embd % self.n_head == 0, "n_embd",
                f"{self.n_embd} is not divisible by n_head={self.n_head}")
        require(0.0 <= self.dropout < 1.0, "dropout", f"must be in [0, 1), got {self.dropout}")


@dataclass
class HeadConfig:
    """Code heads (focal loss) and the offset head (L1) on the query token."""

    hidden: int = 256
    focal_gamma: float = 2.0
    primary_weight: float = 1.0
    secondary_weight: float = 0.5    # weight of every code layer after the first
    offset_weight: float = 5.0       # L1 of (decoded chunk + offset) vs target, in normalised units
    sequential: bool = True          # later code heads see the embedding of the earlier codes
    offset: bool = True              # false: no offset head (the decoded codes are the plan; ablation)

    def __post_init__(self) -> None:
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(self.focal_gamma >= 0.0, "focal_gamma", f"must be >= 0, got {self.focal_gamma}")
        for key in ("primary_weight", "secondary_weight", "offset_weight"):
            require(getattr(self, key) >= 0.0, key, f"must be >= 0, got {getattr(self, key)}")
