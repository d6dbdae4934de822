"""The build configuration (configs/samples.yaml): ``BuildConfig`` and its per-split scene fractions."""

from __future__ import annotations

from dataclasses import dataclass, field

from drivebet.config import require
from drivebet.observation import ObservationConfig


@dataclass
class SplitConfig:
    """Fractions of scenes per split."""

    train: float = 0.8
    val: float = 0.1
    test: float = 0.1

    def __post_init__(self) -> None:
        require(min(self.train, self.val, self.test) >= 0, "splits", "fractions must be >= 0")
        require(abs(self.train + self.val + self.test - 1.0) < 1e-6, "splits", "fractions must sum to 1")


@dataclass
class BuildConfig:
    """Everything ``drivebet data build`` uses (configs/samples.yaml)."""

    observation: ObservationConfig = field(default_factory=ObservationConfig)
    anchor_interval_s: float = 0.5    # time between anchors of one ego, s
    min_future_s: float = 6.0         # an anchor needs valid waypoints up to this horizon, s
    min_history_s: float = 0.0        # an anchor needs the ego to exist this long before it, s
    max_gt_agents: int = 32           # A: agents whose future boxes are stored for evaluation
    gt_range: float = 150.0           # m, only agents this close at the anchor are stored
    max_anchors_per_ego: int = 0      # 0 = all; else a seeded random subset per ego
    max_anchors_per_scene: int = 0    # 0 = all; else a seeded random subset per scene
    exclude_crash: bool = True        # no ego anchors whose future holds the recorded ego's crash
    # true: an anchor whose ego changes no lane over its command window but refuses a lane-change wish (scene log
    # column ``refused_wish``) at the anchor or up to ``refused_wish_window_s`` after it takes that side's command
    # (its target stays the keep future): "told left, but the lane is blocked, so keep". false: hindsight commands
    # only, the samples of before byte for byte (the manifest then stores neither key)
    refused_wish_commands: bool = False
    refused_wish_window_s: float = 1.0  # s after the anchor in which a refused wish counts
    splits: SplitConfig = field(default_factory=SplitConfig)
    # "": every scene split by ``splits`` / ``seed``. A samples folder (or its manifest.json): the scenes it holds
    # keep its split, the others are split among themselves, so adding recordings to a build leaves its old
    # test scenes in test (the manifest stores this key only when set)
    keep_splits: str = ""
    seed: int = 0
    batch_size: int = 1024            # anchors per batch: small batches keep temporaries in cache

    def __post_init__(self) -> None:
        o = self.observation
        stride = self.anchor_interval_s / o.dt
        require(self.anchor_interval_s > 0 and abs(stride - round(stride)) < 1e-6, "anchor_interval_s",
                f"must be a positive multiple of observation.dt={o.dt}")
        require(0 < self.min_future_s <= o.future_s, "min_future_s", f"must be in (0, observation.future_s={o.future_s}]")
        kmin = self.min_future_s * o.future_hz
        require(abs(kmin - round(kmin)) < 1e-6, "min_future_s", "must be a multiple of 1/observation.future_hz")
        require(0 <= self.min_history_s <= o.history_s, "min_history_s", "must be in [0, observation.history_s]")
        require(self.max_gt_agents >= 1, "max_gt_agents", "must be >= 1")
        require(self.gt_range > 0, "gt_range", "must be > 0")
        require(self.max_anchors_per_ego >= 0 and self.max_anchors_per_scene >= 0, "max_anchors_per_ego",
                "caps must be >= 0 (0 = no cap)")
        require(self.batch_size >= 1, "batch_size", "must be >= 1")
        window = self.refused_wish_window_s / o.dt
        require(self.refused_wish_window_s >= 0 and abs(window - round(window)) < 1e-6, "refused_wish_window_s",
                f"must be a multiple of observation.dt={o.dt} that is >= 0")

    @property
    def anchor_stride(self) -> int:
        return round(self.anchor_interval_s / self.observation.dt)

    @property
    def refused_wish_frames(self) -> int:
        """Frames after the anchor in which a refused wish counts (``refused_wish_window_s``)."""
        return round(self.refused_wish_window_s / self.observation.dt)

