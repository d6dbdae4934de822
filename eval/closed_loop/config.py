"""Configuration of the closed-loop harness (``configs/closed_loop.yaml``).

Every value a user tunes is a key with a default here, validated on load: simulation and
replanning rates, the environment overrides, the tracker gains, the fallback, the
sample-and-select scorer, the route commands and the episode metrics' thresholds (METRICS.md "Closed loop").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from data_tools.highway.env import SIM_HZ, SUPPORTED_ENVS, check_env_config
from data_tools.highway.expert import ExpertConfig
from drivebet.config import require
from eval.closed_loop.route import RouteConfig


@dataclass
class EnvConfig:
    """highway-env config overrides: ``common`` for every env, ``per_env[env_id]`` on top of it.

    The simulation/policy frequencies are fixed at 10 Hz by ``make_env``; unknown keys of an
    env are rejected when that env is made.
    """

    common: dict[str, Any] = field(default_factory=dict)
    per_env: dict[str, dict[str, Any]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for env_id, over in self.per_env.items():
            require(env_id in SUPPORTED_ENVS, f"env.per_env.{env_id}",
                    f"unknown env (known: {', '.join(SUPPORTED_ENVS)})")
            require(isinstance(over, dict), f"env.per_env.{env_id}", "expected a mapping")
            check_env_config(env_id, self.for_env(env_id), f"env.per_env.{env_id}")

    def for_env(self, env_id: str) -> dict[str, Any]:
        """The merged overrides for one env id."""
        return {**self.common, **self.per_env.get(env_id, {})}


@dataclass
class TrackerConfig:
    """Pure pursuit on the plan's path plus a P controller on speed."""

    lookahead_min: float = 6.0      # m, smallest pure-pursuit lookahead
    lookahead_time: float = 0.45    # s, lookahead grows with speed: max(min, time * v)
    speed_gain: float = 2.0         # 1/s, acceleration per m/s of speed error
    speed_preview: float = 0.5      # s, the speed target is read this far ahead (1/speed_gain: no ramp lag)
    max_accel: float = 2.2          # m/s^2, under nuPlan's comfort bound of 2.40
    max_decel: float = 6.0          # m/s^2, a positive number
    max_steering: float = 0.5       # rad, front wheel angle
    max_jerk: float = 4.0           # m/s^3, the acceleration command changes at most this fast (0: unlimited)
    max_lat_accel: float = 0.0      # m/s^2, the path curvature steered at most max_lat_accel / v^2 (0: unlimited)
    emergency_decel: float = 4.05   # m/s^2, braking harder than this is not jerk-limited (0: always limited)

    def __post_init__(self) -> None:
        require(self.max_jerk >= 0, "tracker.max_jerk", "must be >= 0")
        require(self.max_lat_accel >= 0, "tracker.max_lat_accel", "must be >= 0")
        require(self.emergency_decel >= 0, "tracker.emergency_decel", "must be >= 0")
        require(self.lookahead_min > 0, "tracker.lookahead_min", "must be > 0")
        require(self.lookahead_time >= 0, "tracker.lookahead_time", "must be >= 0")
        require(self.speed_gain > 0, "tracker.speed_gain", "must be > 0")
        require(self.max_accel > 0 and self.max_decel > 0, "tracker.max_accel", "limits must be > 0")
        require(0 < self.max_steering < 1.5, "tracker.max_steering", "must be in (0, 1.5) rad")


@dataclass
class FallbackConfig:
    """Braking in lane when a plan is unusable (NaN/inf, or no valid waypoint)."""

    decel: float = 4.0              # m/s^2 target deceleration of the braking plan

    def __post_init__(self) -> None:
        require(self.decel > 0, "fallback.decel", "must be > 0")


@dataclass
class PlannerConfig:
    """How learned planners (mlp / vqbet) are queried when not selecting."""

    greedy: bool = True
    temperature: float = 1.0
    top_k: int | None = None
    hysteresis: float = 0.0         # log-odds bonus for the primary code chosen at the last replan (VQ-BeT)
    ensemble: float = 0.0           # weight of the previous plan where it overlaps the new one (0: off)
    execute_s: float = 0.0          # s of each plan executed before planning again (<= the replan interval: every replan)
    commit_s: float = 0.0           # s a lane change planned under free is held, told that side (0: off; route.py)

    def __post_init__(self) -> None:
        require(self.temperature > 0, "planner.temperature", "must be > 0")
        require(self.hysteresis >= 0, "planner.hysteresis", "must be >= 0")
        require(0.0 <= self.ensemble < 1.0, "planner.ensemble", "must be in [0, 1)")
        require(self.commit_s >= 0, "planner.commit_s", "must be >= 0 s")
        require(0.0 <= self.execute_s <= 6.0, "planner.execute_s", "must be in [0, 6] s (the plan's horizon)")
        require(self.top_k is None or self.top_k >= 1, "planner.top_k", "must be >= 1 or null")


@dataclass
class SelectConfig:
    """Sample-and-select (``--planner NAME+selectK=RUN``): K sampled plans, scored, the best executed."""

    temperature: float = 1.0
    top_k: int | None = None
    agent_range: float = 150.0      # m, only agents this close are rolled out (both predictions)
    progress_tolerance: float = 0.5  # m: plans within this much of the best progress tie on progress
    substeps: int = 5               # collision/off-road checks per waypoint interval (5: every 0.1 s)
    margin_length: float = 2.0      # m added to the ego's length in the check (1 m ahead, 1 m behind)
    margin_width: float = 0.4       # m added to the ego's width (0.2 m each side)
    headway_s: float = 1.0          # s: time gap to keep to a car ahead along the plan (0: not checked)
    consistency_weight: float = 5.0  # m of progress worth 1 m of lateral deviation from the previous plan
    lane_change_cost: float = 0.0    # m of progress a plan ending one lane away from the ego's lane gives up
    brake_decel: float = 4.0        # m/s^2: each sampled path is also scored driven braking at this rate (0: off)

    def __post_init__(self) -> None:
        require(self.temperature > 0, "select.temperature", "must be > 0")
        require(self.top_k is None or self.top_k >= 1, "select.top_k", "must be >= 1 or null")
        require(self.agent_range > 0, "select.agent_range", "must be > 0")
        require(self.progress_tolerance >= 0, "select.progress_tolerance", "must be >= 0")
        require(self.substeps >= 1, "select.substeps", "must be >= 1")
        require(self.margin_length >= 0, "select.margin_length", "must be >= 0")
        require(self.margin_width >= 0, "select.margin_width", "must be >= 0")
        require(self.headway_s >= 0, "select.headway_s", "must be >= 0")
        require(self.consistency_weight >= 0, "select.consistency_weight", "must be >= 0")
        require(self.lane_change_cost >= 0, "select.lane_change_cost", "must be >= 0")
        require(self.brake_decel >= 0, "select.brake_decel", "must be >= 0")


@dataclass
class MetricsConfig:
    """Episode metric thresholds (METRICS.md "Closed loop"; nuPlan comfort bounds)."""

    min_lon_accel: float = -4.05    # m/s^2
    max_lon_accel: float = 2.40     # m/s^2
    max_abs_lat_accel: float = 4.89  # m/s^2
    max_abs_yaw_rate: float = 0.95  # rad/s
    max_abs_lon_jerk: float = 4.13  # m/s^3
    derivative_window: int = 15     # samples (10 Hz) of the Savitzky-Golay derivative filter, as nuPlan
    derivative_order: int = 2
    comfort_edges: str = "skip"     # first / last half-window: "skip" (not judged) or "fit" (nuPlan's edge polynomial)
    ttc_threshold: float = 0.95     # s
    min_progress_ratio: float = 0.2  # of the expert's progress on the same seed
    weight_progress: float = 5.0
    weight_ttc: float = 5.0
    weight_comfort: float = 2.0
    lane_change_hold_s: float = 1.0  # s a new lane must be held to count as a lane change
    at_fault_lane_keep_mps: float = 0.3  # m/s: an ego moving across its lane slower than this keeps its lane
    at_fault_window_s: float = 1.0  # s before a rear-end collision in which braking below min_lon_accel is the ego's fault
    wilson_z: float = 1.959963984540054  # 95% two-sided

    def __post_init__(self) -> None:
        require(self.min_lon_accel < 0 < self.max_lon_accel, "metrics.min_lon_accel", "bounds must straddle 0")
        require(self.derivative_window >= 3 and self.derivative_window % 2 == 1, "metrics.derivative_window",
                "must be an odd number >= 3")
        require(0 <= self.derivative_order < self.derivative_window, "metrics.derivative_order",
                "must be >= 0 and < derivative_window")
        require(self.comfort_edges in ("skip", "fit"), "metrics.comfort_edges", "must be 'skip' or 'fit'")
        require(self.derivative_order >= 2, "metrics.derivative_order", "jerk needs order >= 2")
        require(self.ttc_threshold > 0, "metrics.ttc_threshold", "must be > 0")
        require(self.lane_change_hold_s >= 0, "metrics.lane_change_hold_s", "must be >= 0")
        require(self.at_fault_window_s >= 0, "metrics.at_fault_window_s", "must be >= 0")
        require(self.at_fault_lane_keep_mps >= 0, "metrics.at_fault_lane_keep_mps", "must be >= 0")


@dataclass
class VideoConfig:
    """``--video``: a GIF of one episode per driver with the current plan drawn on it."""

    episode: int = 0                # index of the episode recorded
    fps: int = 10
    every: int = 1                  # keep one frame in this many simulation steps
    screen_width: int = 900         # px
    screen_height: int = 200        # px

    def __post_init__(self) -> None:
        require(self.episode >= 0, "video.episode", "must be >= 0")
        require(self.fps >= 1 and self.every >= 1, "video.fps", "fps and every must be >= 1")


@dataclass
class ClosedLoopConfig:
    """The whole closed-loop run: rates, env, expert, tracker, fallback, planner, select, route, metrics, video.

    The simulation runs at ``data_tools.highway.env.SIM_HZ`` (10 Hz, the rate the data was
    recorded at), so the closed-loop dynamics are the recorded ones.
    """

    replan_hz: int = 2              # planner calls per second; divides SIM_HZ (10 Hz, fixed by make_env)
    duration_s: float | None = None  # episode length; None: the env's own "duration" (else default_duration_s)
    default_duration_s: float = 40.0  # for envs without a "duration" key (merge-v0 ends past the ramp)
    torch_threads: int = 1          # per process, so results do not depend on --workers
    steady_past: bool = False       # ego history before a world's past (highway-env: all of it): driven back steadily
    env: EnvConfig = field(default_factory=EnvConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    fallback: FallbackConfig = field(default_factory=FallbackConfig)
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    select: SelectConfig = field(default_factory=SelectConfig)
    route: RouteConfig = field(default_factory=RouteConfig)    # NAME+route planners' navigation commands
    metrics: MetricsConfig = field(default_factory=MetricsConfig)
    video: VideoConfig = field(default_factory=VideoConfig)

    def __post_init__(self) -> None:
        require(self.replan_hz >= 1 and SIM_HZ % self.replan_hz == 0, "replan_hz",
                f"must be >= 1 and divide the simulation rate ({SIM_HZ} Hz)")
        require(self.duration_s is None or self.duration_s > 0, "duration_s", "must be > 0 or null")
        require(self.default_duration_s > 0, "default_duration_s", "must be > 0")
        require(self.torch_threads >= 1, "torch_threads", "must be >= 1")

    @property
    def steps_per_replan(self) -> int:
        """Simulation steps between two planner calls."""
        return SIM_HZ // self.replan_hz
