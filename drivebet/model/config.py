"""Model hyperparameters: one dataclass per part, every value with its default.

Feature sizes (history steps, ego / object feature counts, objects K, horizon T) are not
here: they come from the samples the model is trained on and are stored in the run's
``config.json`` under ``dims``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from drivebet.config import require

CHANNELS = 3  # target channels per waypoint: x, y, yaw


@dataclass
class EncoderConfig:
    """Observation encoders: ego MLP, object-set encoder, command embedding."""

    hidden: int = 128                                   # hidden width of the ego / per-object MLPs
    objects: Literal["tokens", "pooled"] = "pooled"     # one masked-max-pooled token, or one token per object
    use_command: bool = False                           # add a token for the keep/left/right command
    dropout: float = 0.0

    def __post_init__(self) -> None:
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(0.0 <= self.dropout < 1.0, "dropout", f"must be in [0, 1), got {self.dropout}")


@dataclass
class RVQConfig:
    """Residual VQ-VAE over the whole (T, 3) future chunk."""

    num_quantizers: int = 2          # Nq residual codebooks
    codebook_size: int = 16          # K codes per codebook
    latent_dim: int = 32
    hidden: int = 256                # encoder / decoder MLP width
    layers: int = 2                  # hidden layers in each of encoder and decoder
    ema_decay: float = 0.95          # EMA decay of codebook statistics
    commitment: float = 0.25         # weight of ||z - sg(q)||^2
    dead_code_threshold: float = 0.5  # a code whose EMA batch count falls below this is re-initialised
    # "cv": the chunk is tokenised (and planned) relative to the ego's constant-velocity chunk (x = speed * t, y = 0,
    # yaw = 0, ego frame), so the codes spend themselves on braking, speeding up and lateral moves instead of
    # on the speed the observation already holds; "none": the chunk itself (runs trained before this key)
    residual: str = "none"
    # "lane": the chunk is tokenised (and planned) in the ego's lane frame - origin at the ego's foot point on its
    # lane's centreline, x along the lane (drivebet.normalize.to_lane_frame) - so every keep-lane chunk ends at
    # y = 0 whatever the ego's offset and heading error now; "ego": the ego frame (runs trained before this key)
    frame: str = "ego"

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


@dataclass
class MLPConfig:
    """The regression baseline: the same encoders, flattened, then an MLP to the chunk."""

    token_dim: int = 64              # width of each encoded observation token
    hidden: int = 512
    layers: int = 3
    dropout: float = 0.1
    loss: Literal["l1", "l2"] = "l1"

    def __post_init__(self) -> None:
        require(self.token_dim > 0, "token_dim", f"must be > 0, got {self.token_dim}")
        require(self.hidden > 0, "hidden", f"must be > 0, got {self.hidden}")
        require(self.layers >= 1, "layers", f"must be >= 1, got {self.layers}")
        require(0.0 <= self.dropout < 1.0, "dropout", f"must be in [0, 1), got {self.dropout}")


@dataclass
class DiTFlowConfig:
    """Flow-matching diffusion transformer over the T waypoints (one token each), adaLN-conditioned."""

    trunk: GPTConfig = field(default_factory=GPTConfig)   # layers / heads / width / dropout (bidirectional)
    time_features: int = 64          # sinusoidal features of the flow time t in [0, 1]
    steps: int = 10                  # Euler steps from noise to plan (an inference setting)

    def __post_init__(self) -> None:
        require(self.time_features >= 2 and self.time_features % 2 == 0, "time_features",
                f"must be an even number >= 2, got {self.time_features}")
        require(self.steps >= 1, "steps", f"must be >= 1, got {self.steps}")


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
class ARBeTConfig:
    """Autoregressive planner over directional-step tokens (8 compass steps on a grid, BPE merges)."""

    cell: float = 0.25               # m, grid cell (x and y) the waypoints are snapped to
    merges: int = 1024               # BPE merges learned on the train split (vocabulary = 12 + merges)
    max_tokens: int = 32             # tokens per plan after BOS (longer token strings are cut)
    trunk: GPTConfig = field(default_factory=GPTConfig)   # layers / heads / width / dropout (causal)
    temperature: float = 0.7         # sampling temperature at plan(temperature=1); plan's value multiplies it

    def __post_init__(self) -> None:
        require(self.cell > 0.0, "cell", f"must be > 0, got {self.cell}")
        require(self.merges >= 0, "merges", f"must be >= 0, got {self.merges}")
        require(self.max_tokens >= 1, "max_tokens", f"must be >= 1, got {self.max_tokens}")
        require(self.temperature > 0.0, "temperature", f"must be > 0, got {self.temperature}")
