"""The expert ego: IDM longitudinal control, MOBIL lane changes and safe discretionary changes.

A planner trained by imitation can only be multimodal if the data is: from similar states
the expert must sometimes go left, sometimes right, sometimes stay. So on top of MOBIL's
incentive-driven changes (with a small keep-right bias), the expert "wants" a change to a
random adjacent lane at a Poisson rate; a wish is executed only once MOBIL's safety
criterion holds (nobody, the expert included, has to brake harder than ``safe_braking``
and both bumper gaps exceed ``min_gap``), and is dropped after ``wish_patience_s``.
Desired speed, politeness, IDM time headway and the wish rate are drawn per episode.
Each decision also says which change it wanted and refused as unsafe (``refused_wish``, the scene
log's column of that name): the side of an active wish whose lane is unsafe, else of the best MOBIL
incentive (gain >= ``min_acc_gain``) into an unsafe lane, when no change starts.

Lane changes themselves are highway-env's smooth ones: the steering controller of
``ControlledVehicle`` moves the car to the target lane's centre over a few seconds.
Lane indices follow highway-env: ``(from, to, i)`` with ``i = 0`` the leftmost lane, so
``i - 1`` is a change to the left.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace

import gymnasium as gym
import numpy as np
from highway_env.road.road import LaneIndex
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from drivebet.config import require
from drivebet.scenelog import REFUSED_LEFT, REFUSED_NONE, REFUSED_RIGHT

LEFT, RIGHT = -1, 1
REFUSED_CODE = {LEFT: REFUSED_LEFT, RIGHT: REFUSED_RIGHT}  # side -> scene-log ``refused_wish`` value


@dataclass
class ExpertConfig:
    """Ranges the per-episode expert parameters are drawn from (uniform), and fixed thresholds."""

    desired_speed: tuple[float, float] = (22.0, 30.0)  # m/s (IDM clips it to the lane's speed limit)
    politeness: tuple[float, float] = (0.0, 0.5)  # MOBIL p
    time_headway: tuple[float, float] = (1.0, 2.0)  # s, IDM T
    discretionary_rate: tuple[float, float] = (0.05, 0.15)  # 1/s, rate of wishing a random lane change
    wish_patience_s: float = 3.0  # s an unexecuted wish stays active
    min_acc_gain: float = 0.2  # m/s^2, MOBIL incentive threshold
    keep_right_bias: float = 0.1  # m/s^2 added to a move right's MOBIL gain, taken from a move left's
    safe_braking: float = 2.0  # m/s^2, the most braking a change may impose on anyone
    min_gap: float = 2.0  # m, bumper-to-bumper gap required to the new leader and follower
    min_interval_s: float = 3.0  # s after a lane change before the next decision
    min_speed: float = 5.0  # m/s, no lane changes below this speed

    def __post_init__(self) -> None:
        for name in ("desired_speed", "politeness", "time_headway", "discretionary_rate"):
            lo, hi = getattr(self, name)
            require(0 <= lo <= hi, name, f"expected 0 <= low <= high, got {[lo, hi]}")
        require(self.desired_speed[0] > 0, "desired_speed", "must be > 0")
        require(self.politeness[1] <= 1, "politeness", "must lie in [0, 1]")
        for name in ("wish_patience_s", "min_acc_gain", "safe_braking", "min_gap", "min_interval_s", "min_speed"):
            require(getattr(self, name) >= 0, name, "must be >= 0")

    def keeping_lane(self) -> ExpertConfig:
        """The same expert without discretionary lane changes: no random wishes and no MOBIL incentive large
        enough (so no refused wish either); it follows, brakes and stops in its lane, and still leaves a lane
        that ends (``_merge_before_lane_end``). ``data dagger --keep-lane``'s labeller: "told keep" answers."""
        return replace(self, discretionary_rate=(0.0, 0.0), min_acc_gain=float("inf"))

    @property
    def keeps_lane(self) -> bool:
        """Whether this expert never changes lanes of its own accord (``keeping_lane``'s: no MOBIL incentive is
        large enough)."""
        return self.min_acc_gain == float("inf")


@dataclass
class ExpertParams:
    """One episode's expert: desired speed (m/s), MOBIL politeness, IDM time headway (s), wish rate (1/s)."""

    desired_speed: float
    politeness: float
    time_headway: float
    discretionary_rate: float

    def to_json(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def sample_params(rng: np.random.Generator, cfg: ExpertConfig) -> ExpertParams:
    """Draw one episode's expert parameters uniformly from the config ranges."""
    return ExpertParams(*(float(rng.uniform(*getattr(cfg, name)))
                          for name in ("desired_speed", "politeness", "time_headway", "discretionary_rate")))


def lane_change_side(before: LaneIndex | None, after: LaneIndex | None) -> int:
    """LEFT (-1), RIGHT (+1) or 0: which way a vehicle moved between two lane indices of one road.

    Moving onto the next road segment (different ``from``/``to``) is not a lane change.
    """
    if before is None or after is None or tuple(before[:2]) != tuple(after[:2]) or before[2] == after[2]:
        return 0
    return LEFT if after[2] < before[2] else RIGHT


class ExpertVehicle(IDMVehicle):
    """IDM/MOBIL vehicle with per-episode parameters and stochastic, safety-checked discretionary changes.

    ``stats`` counts completed changes (``left``/``right``), started ones by reason
    (``mobil``/``discretionary``), ``aborted`` ones (target lane became unsafe mid-change)
    and discretionary ``wishes`` (executed or not). ``refused_wish`` is this step's refused change
    (module docstring; scene-log code: 0 none, 1 left, 2 right): 0 while changing lanes, while the
    timers hold decisions back, and on every step a change starts.

    Where its lane ends ahead (its leader is a static obstacle of ``road.objects`` within
    ``LANE_END_LOOKAHEAD`` m) it also keeps IDM distance to the leader of the lane beside it, as a
    driver who must merge does: it slows to that lane's speed behind a car there, so a gap that MOBIL's
    safety rule accepts comes by, instead of racing past the traffic and stopping at the end; and there it
    may change lanes below ``min_speed`` (down to highway-env's 1 m/s).
    """

    LANE_END_LOOKAHEAD = 200.0  # m (a model constant, as highway-env's IDM and MOBIL ones)

    def __init__(self, road, position, heading: float, speed: float, params: ExpertParams,
                 cfg: ExpertConfig, rng: np.random.Generator, dt: float):
        super().__init__(road, position, heading=heading, speed=speed, target_speed=params.desired_speed)
        self.params = params
        self.cfg = cfg
        self.rng = rng
        self.dt = dt
        # Instance attributes shadow IDMVehicle's class-level model constants.
        self.POLITENESS = params.politeness
        self.TIME_WANTED = params.time_headway
        self.clock = 0.0  # s since install
        self.since_change = cfg.min_interval_s  # free to change from the start
        self.wish: tuple[int, float] | None = None  # (side, expiry time on self.clock)
        self.decided_at = -1.0  # self.clock of the last decision
        self.refused_wish = REFUSED_NONE  # this step's refused lane change (class docstring)
        self.stats = {"left": 0, "right": 0, "mobil": 0, "discretionary": 0, "aborted": 0, "wishes": 0}

    def act(self, action: dict | str | None = None) -> None:
        """Decide steering and acceleration for this step (IDM + lane policy); ``action`` is ignored.

        ``env.step`` forwards its action to the ego and then ``road.act()`` calls every
        vehicle again in the same step; deciding once keeps the wish rate a rate per second.
        """
        if self.decided_at == self.clock:
            return
        self.decided_at = self.clock
        self.refused_wish = REFUSED_NONE
        super().act()
        self._merge_before_lane_end()

    def lane_ends_ahead(self) -> bool:
        """True when the leader in the expert's lane is a static obstacle within ``LANE_END_LOOKAHEAD`` m."""
        leader, _ = self.road.neighbour_vehicles(self)
        return (leader is not None and not isinstance(leader, Vehicle)
                and self.lane_distance_to(leader) <= self.LANE_END_LOOKAHEAD)

    def _merge_before_lane_end(self) -> None:
        """Where the lane ends ahead (class docstring): acceleration at most IDM's behind the side lane's leader."""
        if self.lane_index != self.target_lane_index or not self.lane_ends_ahead():
            return                                   # changing lanes: IDMVehicle already follows the target lane
        for lane in self.reachable_side_lanes():
            side_leader, _ = self.road.neighbour_vehicles(self, lane)
            if side_leader is not None:
                accel = min(self.action["acceleration"], self.acceleration(self, front_vehicle=side_leader))
                self.action["acceleration"] = float(np.clip(accel, -self.ACC_MAX, self.ACC_MAX))

    def step(self, dt: float) -> None:
        """Move (highway-env dynamics), then book-keep completed lane changes and timers."""
        before = self.lane_index
        super().step(dt)
        side = lane_change_side(before, self.lane_index)
        if side:
            self.stats["left" if side == LEFT else "right"] += 1
            self.since_change = 0.0
        elif self.lane_index == self.target_lane_index:
            self.since_change += dt
        self.clock += dt

    def change_lane_policy(self) -> None:
        """Choose ``target_lane_index`` (called by IDMVehicle.act once per simulation step)."""
        if self.lane_index != self.target_lane_index:
            # Still in the old lane and the gap closed: steer back rather than force in.
            same_road = self.lane_index[:2] == self.target_lane_index[:2]
            if same_road and not self.is_safe(self.target_lane_index):
                self.target_lane_index = self.lane_index
                self.stats["aborted"] += 1
            return
        # below min_speed only a lane that ends ahead is left (MOBIL's safety rule still decides when)
        if self.since_change < self.cfg.min_interval_s or (self.speed < self.cfg.min_speed and not (
                self.speed >= 1.0 and self.lane_ends_ahead())):
            return
        lanes = self.reachable_side_lanes()
        if not lanes:
            return
        if self.wish is not None and self.clock > self.wish[1]:
            self.wish = None
        if self.wish is None and self.rng.random() < 1.0 - np.exp(-self.params.discretionary_rate * self.dt):
            side = lanes[int(self.rng.integers(len(lanes)))][2] - self.lane_index[2]
            self.wish = (int(side), self.clock + self.cfg.wish_patience_s)
            self.stats["wishes"] += 1
        refused = 0
        safe = {ln: self.is_safe(ln) for ln in lanes}
        if self.wish is not None:
            wished = [ln for ln in lanes if ln[2] - self.lane_index[2] == self.wish[0]]
            if wished and safe[wished[0]]:
                self._start_change(wished[0], "discretionary")
                return
            refused = self.wish[0] if wished else 0
        gains = [(self.mobil_gain(ln), ln) for ln in lanes if safe[ln]]
        if gains:
            gain, lane = max(gains, key=lambda g: g[0])
            if gain >= self.cfg.min_acc_gain:
                self._start_change(lane, "mobil")
                return
        if not refused:  # the best incentive into an unsafe lane (mobil_gain reads the road, draws nothing)
            wanted = [(self.mobil_gain(ln), ln) for ln in lanes if not safe[ln]]
            gain, lane = max(wanted, key=lambda g: g[0], default=(-np.inf, None))
            refused = lane[2] - self.lane_index[2] if gain >= self.cfg.min_acc_gain else 0
        self.refused_wish = REFUSED_CODE.get(int(np.sign(refused)), REFUSED_NONE)

    def _start_change(self, lane: LaneIndex, reason: str) -> None:
        self.target_lane_index = lane
        self.wish = None
        self.stats[reason] += 1

    def reachable_side_lanes(self) -> list[LaneIndex]:
        """Adjacent lanes of the current road that may be entered here (not forbidden, within reach)."""
        net = self.road.network
        return [ln for ln in net.side_lanes(self.lane_index) if net.get_lane(ln).is_reachable_from(self.position)]

    def is_safe(self, lane: LaneIndex) -> bool:
        """MOBIL safety of moving into ``lane`` now.

        Both bumper gaps (to the new leader and the new follower) must exceed ``min_gap`` m,
        and neither the new follower nor the expert itself may need to brake harder than
        ``safe_braking`` m/s^2 (IDM accelerations with the new leader/follower).
        """
        leader, follower = self.road.neighbour_vehicles(self, lane)
        target = self.road.network.get_lane(lane)
        braking = -self.cfg.safe_braking
        if leader is not None:
            gap = self.lane_distance_to(leader, target) - (self.LENGTH + leader.LENGTH) / 2
            if gap < self.cfg.min_gap or self.acceleration(self, front_vehicle=leader) < braking:
                return False
        if follower is not None:
            gap = follower.lane_distance_to(self, target) - (self.LENGTH + follower.LENGTH) / 2
            if gap < self.cfg.min_gap or self.acceleration(follower, front_vehicle=self) < braking:
                return False
        return True

    def mobil_gain(self, lane: LaneIndex) -> float:
        """MOBIL incentive (m/s^2) of moving into ``lane``: own gain + politeness x followers' gain + bias.

        IDM accelerations before/after for the expert, its old follower and its new follower;
        a move right gets ``+keep_right_bias``, a move left ``-keep_right_bias``.
        """
        old_leader, old_follower = self.road.neighbour_vehicles(self)
        new_leader, new_follower = self.road.neighbour_vehicles(self, lane)
        own = self.acceleration(self, front_vehicle=new_leader) - self.acceleration(self, front_vehicle=old_leader)
        new_f = self.acceleration(new_follower, front_vehicle=self) - self.acceleration(new_follower, front_vehicle=new_leader)
        old_f = self.acceleration(old_follower, front_vehicle=old_leader) - self.acceleration(old_follower, front_vehicle=self)
        side = RIGHT if lane[2] > self.lane_index[2] else LEFT
        return float(own + self.POLITENESS * (new_f + old_f) + side * self.cfg.keep_right_bias)


def install_expert(env: gym.Env, rng: np.random.Generator, cfg: ExpertConfig) -> ExpertVehicle:
    """Replace ``env.unwrapped.vehicle`` in place by an ExpertVehicle at the same pose and speed.

    The expert takes the old ego's slot in ``road.vehicles`` (so agent order is unchanged)
    and becomes the env's controlled vehicle; it ignores ``env.step``'s action and drives
    itself. Its parameters are drawn from ``rng``, which it keeps for its own wishes.
    """
    base = env.unwrapped
    old: Vehicle = base.vehicle
    params = sample_params(rng, cfg)
    ego = ExpertVehicle(base.road, old.position.copy(), float(old.heading), float(old.speed), params, cfg, rng,
                        dt=1.0 / base.config["simulation_frequency"])
    ego.route = getattr(old, "route", None)
    vehicles = base.road.vehicles
    vehicles[next(i for i, v in enumerate(vehicles) if v is old)] = ego
    base.vehicle = ego
    return ego
