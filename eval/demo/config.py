"""configs/demo.yaml: what each demo stage records, trains and evaluates."""

from __future__ import annotations

from dataclasses import dataclass, field

from drivebet.config import require


@dataclass
class SourceStage:
    config: str = ""
    count: int = 4  # highway-env episodes or SUMO scenes
    workers: int = 2
    overrides: list[str] = field(default_factory=list)  # the recorder's --set KEY=VALUE


@dataclass
class FastTrafficStage(SourceStage):
    """More highway-env episodes with faster traffic (``traffic_speed``): ego speeds the default traffic never
    reaches. Their own run seed, so scene ids and traffic differ from the main recording's."""

    seed: int = 4000


@dataclass
class TrainStage:
    config: str = "vqbet.yaml"
    overrides: list[str] = field(default_factory=list)
    # DRIVEBET_KERNELS for this training (drivebet/model/kernels: "1" all C kernels, "0" torch ops only, or a
    # list such as "attention,pool"); the process's own DRIVEBET_KERNELS, where set, wins. Only the training
    # stage sees it: planning and evaluation run the torch ops as before
    kernels: str = "0"


@dataclass
class DaggerStage:
    episodes: int = 20       # episodes the trained VQ-BeT drives; 0 leaves the DAgger round out
    seed: int = 2000         # neither the recording's nor the closed-loop evaluation's traffic
    label_every_s: float = 1.0
    anticipate_s: float = 1.5  # the labelling branches anticipate cut-ins as the recordings' teacher (highway.overrides)
    repeat: int = 20         # each DAgger sample is drawn this many times per epoch (train.repeat)
    workers: int = 2         # episodes driven in parallel
    # closed-loop config overrides of the labelling expert (``data dagger --set``): no random lane-change wishes,
    # so a label is what the expert does for a reason the observation shows
    label_overrides: list[str] = field(default_factory=lambda: ["expert.discretionary_rate=[0.0, 0.0]"])
    overrides: list[str] = field(default_factory=lambda: ["train.steps=1500", "train.lr=0.0002"])


@dataclass
class OpenLoopStage:
    config: str = "eval.yaml"
    samples: int = 6  # K sampled plans per test sample (minADE_K, ...)


@dataclass
class ProbesStage:
    config: str = "probes.yaml"


@dataclass
class ClosedLoopStage:
    config: str = "closed_loop.yaml"
    env: str = "highway-fast-v0"
    seed: int = 1000  # not the recording seed: closed-loop episodes must not replay training scenes
    episodes: int = 20
    select: int = 8  # K for VQ-BeT with sample-and-select; 0 leaves it out
    workers: int = 2
    video: bool = True
    overrides: list[str] = field(default_factory=list)


@dataclass
class ScenariosStage:
    """A slice of a scenario suite (``eval scenarios``): the learned planners beside the expert, the tracked
    expert and constant velocity on scripted hazards; seeds neither the recordings nor the closed loop use."""

    suite: str = "hard"
    scenarios: list[str] = field(default_factory=lambda: ["cut-in", "hard-brake", "stopped-car"])  # []: none
    episodes: int = 10
    seed: int = 7000
    workers: int = 2


@dataclass
class ReplayStage:
    """One log replay (``eval replay``) of the test split's scenes of the demo's recordings: ``episodes`` of their
    (scene, ego, anchor) episodes spread evenly over them (``eval replay --episodes``)."""

    episodes: int = 40      # spread evenly over every test scene's episodes (0: no replay stage)
    mode: str = "reactive"
    horizon_s: float = 15.0
    workers: int = 2


@dataclass
class DemoConfig:
    seed: int = 0
    highway: SourceStage = field(default_factory=lambda: SourceStage("highway.yaml", 24))
    highway_fast: FastTrafficStage = field(default_factory=lambda: FastTrafficStage("highway.yaml", 0))
    # episodes with scripted close cut-ins and slowdowns (``cut_in.*`` overrides): training data only (data build
    # keeps them out of val/test); their own run seed as well
    highway_events: FastTrafficStage = field(default_factory=lambda: FastTrafficStage("highway.yaml", 0, seed=5000))
    sumo: SourceStage = field(default_factory=lambda: SourceStage("sumo.yaml", 6))
    samples: str = "samples.yaml"
    vqbet: TrainStage = field(default_factory=TrainStage)
    mlp: TrainStage = field(default_factory=lambda: TrainStage("mlp.yaml"))
    side_by_side: bool = True  # train the MLP in a second process while VQ-BeT trains (one thread each: train.threads)
    dagger: DaggerStage = field(default_factory=DaggerStage)
    open_loop: OpenLoopStage = field(default_factory=OpenLoopStage)
    probes: ProbesStage = field(default_factory=ProbesStage)
    closed_loop: ClosedLoopStage = field(default_factory=ClosedLoopStage)
    scenarios: ScenariosStage = field(default_factory=ScenariosStage)
    replay: ReplayStage = field(default_factory=ReplayStage)

    def __post_init__(self):
        require(self.highway.count >= 1, "highway.count", "need at least one episode")
        require(self.sumo.count >= 0, "sumo.count", "must be >= 0")
        require(self.highway_fast.count >= 0, "highway_fast.count", "must be >= 0 (0: no fast-traffic episodes)")
        require(self.highway_fast.seed != self.seed, "highway_fast.seed",
                "must differ from the demo seed (its episodes would repeat the main recording's scene ids)")
        require(self.highway_events.count >= 0, "highway_events.count", "must be >= 0 (0: no scripted cut-ins)")
        require(self.highway_events.seed not in (self.seed, self.highway_fast.seed), "highway_events.seed",
                "must differ from the demo seed and highway_fast.seed (its scene ids would repeat theirs)")
        require(self.highway.count + self.sumo.count >= 3, "highway.count",
                "need >= 3 scenes in all (highway + sumo) so train, val and test each get one")
        require(self.open_loop.samples >= 1, "open_loop.samples", "must be >= 1")
        require(self.closed_loop.episodes >= 1, "closed_loop.episodes", "must be >= 1")
        require(self.closed_loop.select >= 0, "closed_loop.select", "must be >= 0")
        for name in ("vqbet", "mlp"):
            require(bool(getattr(self, name).kernels.strip()), f"{name}.kernels",
                    'must be "0", "1" or a list of kernel names')
        require(self.dagger.episodes >= 0, "dagger.episodes", "must be >= 0")
        require(self.dagger.repeat >= 1, "dagger.repeat", "must be >= 1")
        require(self.dagger.label_every_s > 0, "dagger.label_every_s", "must be > 0")
        require(self.scenarios.episodes >= 1, "scenarios.episodes", "must be >= 1")
        require(self.replay.episodes >= 0, "replay.episodes", "must be >= 0 (0: no replay stage)")
        require(self.replay.mode in ("reactive", "non-reactive"), "replay.mode", "expected reactive or non-reactive")
