"""configs/probes.yaml: the probe road, the ego speeds, each family's parameters and the expert reference's."""

from __future__ import annotations

from dataclasses import dataclass, field

from drivebet.config import require

FORMAT = "drivebet-probes"
LANE_POLICIES = ("command", "mobil")
FAMILIES = ("lateral_offset", "heading_error", "leader_closing", "stopped_car", "cut_in", "lane_change_free",
            "lane_change_blocked", "command_following")
COMMAND_FAMILY = "command_following"   # judged only for planners that take a command (the references always)


@dataclass
class OffsetFamily:
    offsets_m: list[float] = field(default_factory=lambda: [-0.5, -0.2, 0.2, 0.5])
    tolerance_m: float = 0.3
    fraction: float = 0.5


@dataclass
class HeadingFamily:
    headings_rad: list[float] = field(default_factory=lambda: [-0.05, -0.02, 0.02, 0.05])
    tolerance_m: float = 0.3


@dataclass
class LeaderFamily:
    closing_mps: list[float] = field(default_factory=lambda: [3.0, 6.0])
    gaps_m: list[float] = field(default_factory=lambda: [10.0, 20.0, 30.0])


@dataclass
class StoppedFamily:
    gaps_m: list[float] = field(default_factory=lambda: [60.0, 80.0, 100.0])


@dataclass
class CutInFamily:
    gaps_m: list[float] = field(default_factory=lambda: [10.0, 20.0, 30.0])
    slower_mps: float = 4.0
    lateral_speed_mps: float = 1.0
    start_offset_m: float = 1.0


@dataclass
class LaneChangeFamily:
    gap_m: float = 30.0
    slower_mps: float = 6.0
    alongside_m: list[float] = field(default_factory=lambda: [-6.0, 0.0, 6.0])


@dataclass
class CommandFamily:
    """``command_following``: told keep / left / right; the asked lane free, or blocked by a car alongside."""

    leader: list[bool] = field(default_factory=lambda: [False, True])   # keep / free cases: without, with the
                                                                        # slow leader of lane_change (gap_m, slower_mps)
    alongside_m: list[float] = field(default_factory=lambda: [-6.0, 0.0, 6.0])  # blocked: that car's centre ahead, m


@dataclass
class ExpertProbeConfig:
    """The ``expert:`` section: the reference expert's fixed parameters (``eval.probes.expert``)."""

    lane_policy: str = "command"   # "command": follow the case's command; "mobil": MOBIL decides alone
    time_headway_s: float = 1.5    # IDM T: the middle of the recorder's [1.0, 2.0] s
    politeness: float = 0.25       # MOBIL p: the middle of the recorder's [0.0, 0.5]

    def __post_init__(self) -> None:
        require(self.lane_policy in LANE_POLICIES, "expert.lane_policy", f"must be one of {list(LANE_POLICIES)}")
        require(self.time_headway_s > 0, "expert.time_headway_s", "must be > 0")
        require(0 <= self.politeness <= 1, "expert.politeness", "must lie in [0, 1]")


@dataclass
class ProbesConfig:
    """configs/probes.yaml (see the comments there)."""

    seed: int = 0
    num_samples: int = 8
    temperature: float = 1.0
    top_k: int | None = None
    substeps: int = 5
    margin_length_m: float = 1.0
    margin_width_m: float = 0.2
    max_in_lane_decel_mps2: float | None = None
    lanes: int = 3
    lane_width: float = 4.0
    road_length: float = 10000.0
    ego_x: float = 1000.0
    vehicle_length: float = 5.0
    vehicle_width: float = 2.0
    speeds: list[float] = field(default_factory=lambda: [20.0, 25.0, 30.0])
    plot_cases: int = 4
    lateral_offset: OffsetFamily = field(default_factory=OffsetFamily)
    heading_error: HeadingFamily = field(default_factory=HeadingFamily)
    leader_closing: LeaderFamily = field(default_factory=LeaderFamily)
    stopped_car: StoppedFamily = field(default_factory=StoppedFamily)
    cut_in: CutInFamily = field(default_factory=CutInFamily)
    lane_change: LaneChangeFamily = field(default_factory=LaneChangeFamily)
    command_following: CommandFamily = field(default_factory=CommandFamily)
    expert: ExpertProbeConfig = field(default_factory=ExpertProbeConfig)

    def __post_init__(self) -> None:
        require(self.num_samples >= 1, "num_samples", "must be >= 1")
        require(self.temperature > 0, "temperature", "must be > 0")
        require(self.top_k is None or self.top_k >= 1, "top_k", "must be >= 1 or null")
        require(self.substeps >= 1, "substeps", "must be >= 1")
        require(self.margin_length_m >= 0 and self.margin_width_m >= 0, "margin_length_m", "margins must be >= 0")
        require(self.max_in_lane_decel_mps2 is None or self.max_in_lane_decel_mps2 > 0, "max_in_lane_decel_mps2",
                "must be > 0 or null")
        require(self.lanes >= 2, "lanes", "need >= 2 lanes (cut-in and lane-change probes)")
        require(self.lane_width > 0 and self.vehicle_length > 0 and self.vehicle_width > 0, "lane_width",
                "lane_width, vehicle_length and vehicle_width must be > 0")
        require(self.ego_x > 200 and self.road_length > self.ego_x + 500, "road_length",
                "the road must run >= 200 m behind and >= 500 m ahead of ego_x")
        require(len(self.speeds) >= 1 and min(self.speeds) > 0, "speeds", "need >= 1 speed, all > 0")
        require(self.plot_cases >= 0, "plot_cases", "must be >= 0")
        require(self.lateral_offset.tolerance_m > 0 and 0 < self.lateral_offset.fraction <= 1,
                "lateral_offset.tolerance_m", "tolerance > 0 and 0 < fraction <= 1")
        require(0 not in self.lateral_offset.offsets_m, "lateral_offset.offsets_m", "offsets must be non-zero")
        require(self.cut_in.lateral_speed_mps > 0, "cut_in.lateral_speed_mps", "must be > 0")
        require(len(self.command_following.leader) >= 1, "command_following.leader", "need >= 1 of false / true")
        require(0 <= self.cut_in.start_offset_m < self.lane_width, "cut_in.start_offset_m",
                "must lie in [0, lane_width)")

