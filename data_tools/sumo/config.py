"""Configuration of SUMO scene generation: network ranges, traffic mix, recording.

Every ``(lo, hi)`` pair is a range sampled uniformly per scene (per vehicle type for the
vehicle ranges); give ``lo == hi`` for a fixed value. Probabilities (``on_ramp``,
``off_ramp``, ``curved``) decide per scene whether the feature is present. Loaded from
``configs/sumo.yaml`` with ``drivebet.config.load_config(path, SumoConfig)``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from drivebet.config import require

MIN_LANES, MAX_LANES = 2, 5
CF_MODELS = ("Krauss", "IDM", "EIDM")


def _check_range(rng: tuple[float, float], key: str, low: float | None = None, high: float | None = None,
                 strict_low: bool = False) -> None:
    lo, hi = rng
    require(lo <= hi, key, f"range [{lo}, {hi}] has lo > hi")
    if low is not None:
        ok = lo > low if strict_low else lo >= low
        require(ok, key, f"lower end {lo} must be {'>' if strict_low else '>='} {low}")
    if high is not None:
        require(hi <= high, key, f"upper end {hi} must be <= {high}")


def _check_prob(p: float, key: str) -> None:
    require(0.0 <= p <= 1.0, key, f"probability {p} must lie in [0, 1]")


@dataclass
class NetworkConfig:
    """Ranges of the generated highway: one carriageway, optional on-ramp merge and off-ramp diverge."""

    lanes: tuple[int, int] = (2, 5)                 # main-road lanes (2..5)
    length: tuple[float, float] = (1500.0, 2500.0)  # m, main road
    lane_width: tuple[float, float] = (3.3, 3.75)   # m
    speed_limit: tuple[float, float] = (27.8, 36.1)  # m/s, main road (100..130 km/h)
    curved: float = 0.6                             # probability of a curved main road
    curvature: tuple[float, float] = (0.0004, 0.0015)  # 1/m, peak curvature of a curved road
    bend_length: tuple[float, float] = (600.0, 1200.0)  # m, one left-right bend period
    on_ramp: float = 0.5                            # probability of an on-ramp merge
    off_ramp: float = 0.5                           # probability of an off-ramp diverge
    on_ramp_at: float = 0.3                         # merge point, fraction of the main-road length
    off_ramp_at: float = 0.8                        # diverge point, fraction of the main-road length
    ramp_length: float = 200.0                      # m, ramp edge
    ramp_offset: float = 25.0                       # m, lateral distance of the ramp's far end
    ramp_speed: float = 22.0                        # m/s
    accel_length: float = 250.0                     # m, acceleration lane after the merge
    decel_length: float = 200.0                     # m, deceleration lane before the diverge

    def __post_init__(self) -> None:
        _check_range(self.lanes, "network.lanes", MIN_LANES, MAX_LANES)
        _check_range(self.length, "network.length", 0.0, strict_low=True)
        _check_range(self.lane_width, "network.lane_width", 2.0, 6.0)
        _check_range(self.speed_limit, "network.speed_limit", 0.0, 70.0, strict_low=True)
        _check_range(self.curvature, "network.curvature", 0.0, 0.01)
        _check_range(self.bend_length, "network.bend_length", 50.0)
        for key in ("curved", "on_ramp", "off_ramp"):
            _check_prob(getattr(self, key), f"network.{key}")
        for key in ("ramp_length", "ramp_offset", "ramp_speed", "accel_length", "decel_length"):
            require(getattr(self, key) > 0, f"network.{key}", f"must be > 0, got {getattr(self, key)}")
        require(0.0 < self.on_ramp_at < self.off_ramp_at < 1.0, "network.on_ramp_at",
                f"need 0 < on_ramp_at ({self.on_ramp_at}) < off_ramp_at ({self.off_ramp_at}) < 1")
        # Ramp layout scales with the length, so the shortest length decides feasibility.
        shortest = self.length[0]
        merge = max(self.on_ramp_at * shortest, self.ramp_length)
        require(merge + self.accel_length + 50.0 <= self.off_ramp_at * shortest - self.decel_length,
                "network.length", f"{shortest} m is too short for the acceleration lane, the deceleration "
                "lane and 50 m between them")
        require(self.off_ramp_at * shortest + 50.0 <= shortest, "network.length",
                f"{shortest} m leaves under 50 m of main road after the off-ramp")


@dataclass
class VehicleClassConfig:
    """Ranges of one vehicle class's vType attributes (SUMO names in comments)."""

    vclass: str = "passenger"
    length: tuple[float, float] = (4.2, 5.1)         # m
    width: tuple[float, float] = (1.7, 2.0)          # m
    max_speed: tuple[float, float] = (45.0, 55.0)    # m/s, maxSpeed
    accel: tuple[float, float] = (2.0, 3.5)          # m/s^2
    decel: tuple[float, float] = (4.0, 5.0)          # m/s^2
    tau: tuple[float, float] = (0.9, 1.6)            # s, desired time headway
    sigma: tuple[float, float] = (0.1, 0.5)          # driver imperfection (Krauss, EIDM)
    min_gap: tuple[float, float] = (1.5, 3.0)        # m, minGap
    speed_factor: tuple[float, float] = (0.9, 1.2)   # mean of the per-vehicle speedFactor
    speed_dev: float = 0.08                          # std of the per-vehicle speedFactor
    lc_strategic: tuple[float, float] = (1.0, 3.0)   # lcStrategic
    lc_cooperative: tuple[float, float] = (0.3, 1.0)  # lcCooperative
    lc_speed_gain: tuple[float, float] = (0.5, 3.0)  # lcSpeedGain
    lc_keep_right: tuple[float, float] = (0.3, 2.0)  # lcKeepRight
    lc_assertive: tuple[float, float] = (1.0, 2.0)   # lcAssertive
    lc_impatience: tuple[float, float] = (0.0, 0.5)  # lcImpatience

    def validate(self, key: str) -> None:
        """Raise ConfigError naming ``key.field`` for an impossible range."""
        require(self.vclass in ("passenger", "truck"), f"{key}.vclass", f"{self.vclass!r} is not passenger/truck")
        for name in ("length", "width", "max_speed", "accel", "decel", "tau", "speed_factor"):
            _check_range(getattr(self, name), f"{key}.{name}", 0.0, strict_low=True)
        _check_range(self.sigma, f"{key}.sigma", 0.0, 1.0)
        _check_range(self.min_gap, f"{key}.min_gap", 0.0)
        for name in ("lc_strategic", "lc_cooperative", "lc_speed_gain", "lc_keep_right", "lc_assertive",
                     "lc_impatience"):
            _check_range(getattr(self, name), f"{key}.{name}", 0.0)
        require(self.speed_dev >= 0.0, f"{key}.speed_dev", f"must be >= 0, got {self.speed_dev}")


@dataclass
class TruckClassConfig(VehicleClassConfig):
    """Truck defaults; same fields as ``VehicleClassConfig``."""

    vclass: str = "truck"
    length: tuple[float, float] = (10.0, 18.0)
    width: tuple[float, float] = (2.4, 2.6)
    max_speed: tuple[float, float] = (22.2, 25.0)
    accel: tuple[float, float] = (0.8, 1.4)
    decel: tuple[float, float] = (3.0, 4.0)
    tau: tuple[float, float] = (1.2, 2.0)
    sigma: tuple[float, float] = (0.1, 0.4)
    min_gap: tuple[float, float] = (2.5, 3.5)
    speed_factor: tuple[float, float] = (0.95, 1.05)
    speed_dev: float = 0.03
    lc_speed_gain: tuple[float, float] = (0.2, 1.0)
    lc_keep_right: tuple[float, float] = (1.0, 3.0)


@dataclass
class TrafficConfig:
    """Demand and the vType mix."""

    density: tuple[float, float] = (8.0, 24.0)      # veh/km/lane, main road
    flow_per_lane: tuple[float, float] | None = None  # veh/h/lane; when set it replaces ``density``
    capacity_per_lane: float = 1900.0                # veh/h/lane, cap of the density-derived flow
    ramp_flow: tuple[float, float] = (200.0, 700.0)  # veh/h on the on-ramp
    exit_share: tuple[float, float] = (0.05, 0.2)    # share of main-road vehicles taking the off-ramp
    truck_share: tuple[float, float] = (0.05, 0.2)
    car_types: int = 12                              # vTypes sampled per scene for cars
    truck_types: int = 4                             # ... and for trucks
    car_following: dict[str, float] = field(default_factory=lambda: {"Krauss": 0.4, "IDM": 0.3, "EIDM": 0.3})
    car: VehicleClassConfig = field(default_factory=VehicleClassConfig)
    truck: TruckClassConfig = field(default_factory=TruckClassConfig)

    def __post_init__(self) -> None:
        _check_range(self.density, "traffic.density", 0.0, 120.0, strict_low=True)
        if self.flow_per_lane is not None:
            _check_range(self.flow_per_lane, "traffic.flow_per_lane", 0.0, 3000.0, strict_low=True)
        require(self.capacity_per_lane > 0, "traffic.capacity_per_lane", f"must be > 0, got {self.capacity_per_lane}")
        _check_range(self.ramp_flow, "traffic.ramp_flow", 0.0, 2000.0)
        _check_range(self.exit_share, "traffic.exit_share", 0.0, 1.0)
        _check_range(self.truck_share, "traffic.truck_share", 0.0, 1.0)
        require(self.car_types >= 1, "traffic.car_types", f"must be >= 1, got {self.car_types}")
        require(self.truck_types >= 1, "traffic.truck_types", f"must be >= 1, got {self.truck_types}")
        unknown = sorted(set(self.car_following) - set(CF_MODELS))
        require(not unknown, "traffic.car_following", f"unknown model {unknown[:1]} (known: {', '.join(CF_MODELS)})")
        weights = list(self.car_following.values())
        require(all(w >= 0 for w in weights) and sum(weights) > 0, "traffic.car_following",
                "weights must be >= 0 and not all zero")
        self.car.validate("traffic.car")
        self.truck.validate("traffic.truck")


@dataclass
class RecordingConfig:
    """How a scene is simulated and recorded."""

    dt: float = 0.1                  # s, SUMO step length = scene-log step
    warmup_s: float = 30.0           # s simulated before recording starts
    duration_s: float = 120.0        # s recorded
    min_track_s: float = 8.0         # s a vehicle must be recorded to be an ego candidate (history + future)
    lanechange_duration: float = 3.5  # s, SUMO --lanechange.duration: lane changes move laterally over this
    time_to_teleport: float = 120.0  # s, SUMO --time-to-teleport (a jammed vehicle is teleported; its track dropped)
    initial_fill: bool = True        # insert vehicles along the whole road at t = 0 (shortens the warm-up)

    def __post_init__(self) -> None:
        require(0.0 < self.dt <= 1.0, "recording.dt", f"must lie in (0, 1] s, got {self.dt}")
        require(self.warmup_s >= 0.0, "recording.warmup_s", f"must be >= 0, got {self.warmup_s}")
        require(self.duration_s >= self.dt, "recording.duration_s", f"must be >= dt, got {self.duration_s}")
        require(self.min_track_s >= 0.0, "recording.min_track_s", f"must be >= 0, got {self.min_track_s}")
        require(self.lanechange_duration >= self.dt, "recording.lanechange_duration",
                f"must be >= dt ({self.dt} s) so lane changes are smooth, got {self.lanechange_duration}")
        require(self.time_to_teleport > 0.0, "recording.time_to_teleport", f"must be > 0, got {self.time_to_teleport}")


@dataclass
class SumoConfig:
    """The whole ``drivebet data record-sumo`` configuration."""

    scenes: int = 8
    network: NetworkConfig = field(default_factory=NetworkConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)

    def __post_init__(self) -> None:
        require(self.scenes >= 1, "scenes", f"must be >= 1, got {self.scenes}")
