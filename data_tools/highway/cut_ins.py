"""Traffic that cuts in close (``CutInConfig``): a share of the other vehicles with aggressive MOBIL parameters
(``make_cutting_in``), their scripted close cut-ins and slowdowns (``CutInEvents``), and every vehicle's IDM and
MOBIL seeing a car that is moving into its lane before it crosses (``anticipate_cut_ins``)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import Any

import numpy as np

from data_tools.highway.env import SIM_DT
from data_tools.highway.fast_road import lane_coordinates
from drivebet.config import require


@dataclass
class CutInConfig:
    """Traffic that cuts in close: a share of the other vehicles change lanes with highway-env's MOBIL
    allowed to impose hard braking on their new follower (its default allows 2 m/s^2, so the recorded
    followers, expert or traffic, never brake for a close cut-in). Those vehicles are never ego
    candidates: their lane changes are not driving to learn from, their followers' reactions are."""

    fraction: float = 0.0               # share of the other vehicles, drawn per episode; 0 = off (same bytes)
    max_braking_imposed: float = 6.0    # m/s^2 their new follower may be made to brake (highway-env ACC_MAX)
    min_acc_gain: float = 0.0           # m/s^2 MOBIL incentive threshold (highway-env 0.2)
    politeness: float = 0.0             # MOBIL p (highway-env 0)
    # Scripted events by those vehicles (``CutInEvents``), per minute of an episode; 0 = none (same bytes).
    # MOBIL, even allowed 6 m/s^2, almost never cuts in closer than ~30 m (its IDM prediction of the
    # follower's braking for a 10-20 m cut-in is tens of m/s^2), so close cut-ins must be scripted.
    forced_per_min: float = 0.0         # forced lane changes in front of a non-cutting-in follower
    forced_gap_m: tuple[float, float] = (8.0, 30.0)      # bumper gap to that follower when the change starts
    forced_slower_mps: tuple[float, float] = (0.0, 6.0)  # the cutter's new target speed below the follower's
    # s, the cutter's lateral time constant for that change, drawn per event (highway-env's TAU_LATERAL: 0.6 s,
    # a 2 s lane change at up to ~5 m/s across; 3 s: ~1 m/s across 1 m into its move, as the cut_in probe and
    # slower human lane changes); equal ends: no draw (the same bytes as before this key)
    forced_lateral_tau_s: tuple[float, float] = (0.6, 0.6)
    # m/s, only followers already closing on the cutter by this much (follower minus cutter speed) are cut in on: a
    # slower car cutting in close, as the cut_in probe's (4 m/s); None: any (the same bytes as before this key)
    forced_closing_mps: tuple[float, float] | None = None
    brake_per_min: float = 0.0          # sudden slowdowns in front of a non-cutting-in follower
    brake_gap_m: tuple[float, float] = (5.0, 40.0)       # bumper gap to that follower
    brake_drop_mps: tuple[float, float] = (4.0, 10.0)    # drop of the target speed (IDM then brakes hard)

    def __post_init__(self) -> None:
        require(0.0 <= self.fraction <= 1.0, "cut_in.fraction", "must lie in [0, 1]")
        require(self.max_braking_imposed > 0, "cut_in.max_braking_imposed", "must be > 0 m/s^2")
        require(self.politeness >= 0, "cut_in.politeness", "must be >= 0")
        for name in ("forced_per_min", "brake_per_min"):
            rate = getattr(self, name)
            require(rate >= 0, f"cut_in.{name}", "must be >= 0")
            require(rate == 0 or self.fraction > 0, f"cut_in.{name}",
                    "needs cut_in.fraction > 0: the events are driven by the cutting-in vehicles")
        for name in ("forced_gap_m", "forced_slower_mps", "brake_gap_m", "brake_drop_mps", "forced_lateral_tau_s"):
            lo, hi = getattr(self, name)
            require(0 <= lo <= hi, f"cut_in.{name}", f"expected 0 <= low <= high, got {[lo, hi]}")
        require(self.forced_lateral_tau_s[0] > 0, "cut_in.forced_lateral_tau_s", "must be > 0 s")
        require(self.forced_closing_mps is None or self.forced_closing_mps[0] <= self.forced_closing_mps[1],
                "cut_in.forced_closing_mps", f"expected low <= high or null, got {self.forced_closing_mps}")

    @property
    def events(self) -> bool:
        return self.forced_per_min > 0 or self.brake_per_min > 0

    @property
    def enabled(self) -> bool:
        return self.fraction > 0.0


def make_cutting_in(vehicles: list, cfg: CutInConfig, rng: np.random.Generator) -> list:
    """Draw each of ``vehicles`` with probability ``cfg.fraction`` and give the drawn ones the aggressive
    MOBIL parameters (instance attributes shadowing IDMVehicle's class constants); returns them."""
    drawn = [v for v, u in zip(vehicles, rng.random(len(vehicles)), strict=True) if u < cfg.fraction]
    for v in drawn:
        v.LANE_CHANGE_MAX_BRAKING_IMPOSED = cfg.max_braking_imposed
        v.LANE_CHANGE_MIN_ACC_GAIN = cfg.min_acc_gain
        v.POLITENESS = cfg.politeness
    return drawn


MIN_EVENT_TARGET_SPEED = 5.0  # m/s: no event sets a target speed below this (a standstill is no highway)


class CutInEvents:
    """Scripted close cut-ins and sudden slowdowns by the cutting-in vehicles (``CutInConfig`` rates).

    Before each simulation step each kind fires with probability rate x dt / 60. A forced cut-in
    picks, uniformly among every (cutting-in vehicle keeping its lane, side lane, follower there that
    is not a cutting-in vehicle, bumper gap in ``forced_gap_m``), one and sets that vehicle's target
    lane to the follower's and its target speed ``forced_slower_mps`` below the follower's speed:
    highway-env's lane-change controller then steers it across (about 1 m/s laterally) and its IDM
    slows it, while the follower reacts as it would to any car entering its lane. A slowdown picks a
    cutting-in vehicle with such a follower behind it in its own lane (gap ``brake_gap_m``) and lowers
    its target speed by ``brake_drop_mps`` (its IDM brakes at up to 6 m/s^2). ``log`` lists every event.
    """

    def __init__(self, cfg: CutInConfig, cutting_in: list, rng: np.random.Generator):
        self.cfg, self.pool, self.rng = cfg, cutting_in, rng
        self.log: list[dict[str, Any]] = []

    @staticmethod
    def _gap(front: Any, rear: Any) -> float:
        """Bumper gap, m, along ``rear``'s lane from ``rear`` to ``front``."""
        return float(rear.lane_distance_to(front) - 0.5 * (front.LENGTH + rear.LENGTH))

    def _options(self, road: Any, side: bool, gaps: tuple[float, float],
                 closing: tuple[float, float] | None = None) -> list[tuple[Any, Any, Any, float]]:
        """(vehicle, lane index, follower, bumper gap) an event may use now (``closing``: only followers faster
        than the vehicle by that much, m/s)."""
        pool = {id(v) for v in self.pool}
        out = []
        for v in self.pool:
            if v.crashed or v.lane_index != v.target_lane_index:
                continue
            lanes = road.network.side_lanes(v.lane_index) if side else [v.lane_index]
            for lane in lanes:
                _, follower = road.neighbour_vehicles(v, lane)
                if follower is None or id(follower) in pool or follower.crashed:
                    continue
                if closing is not None and not closing[0] <= follower.speed - v.speed <= closing[1]:
                    continue
                gap = self._gap(v, follower)
                if gaps[0] <= gap <= gaps[1]:
                    out.append((v, lane, follower, gap))
        return out

    def step(self, road: Any, frame: int, agent_of: dict[int, int]) -> None:
        """Maybe fire each kind of event before the simulation step that produces ``frame``."""
        c = self.cfg
        for kind, rate in (("cut_in", c.forced_per_min), ("slowdown", c.brake_per_min)):
            if rate <= 0:
                continue
            u, pick, amount = self.rng.random(3)
            if u >= rate * SIM_DT / 60.0:
                continue
            cut = kind == "cut_in"
            options = self._options(road, cut, c.forced_gap_m if cut else c.brake_gap_m,
                                    c.forced_closing_mps if cut else None)
            if not options:
                continue
            v, lane, follower, gap = options[min(int(pick * len(options)), len(options) - 1)]
            lo, hi = c.forced_slower_mps if cut else c.brake_drop_mps
            delta = lo + amount * (hi - lo)
            extra = {}
            if cut:
                v.target_lane_index = lane
                v.target_speed = max(float(follower.speed) - delta, MIN_EVENT_TARGET_SPEED)
                t_lo, t_hi = c.forced_lateral_tau_s
                if t_hi > t_lo:  # this car's lateral gain from now on (an instance attribute over the class's)
                    tau = t_lo + self.rng.random() * (t_hi - t_lo)
                    v.KP_LATERAL = 1.0 / tau
                    extra["lateral_tau_s"] = round(tau, 3)
            else:
                v.target_speed = max(float(v.target_speed) - delta, MIN_EVENT_TARGET_SPEED)
            self.log.append({"frame": frame, "kind": kind, "agent": agent_of[id(v)], "follower": agent_of[id(follower)],
                             "gap_m": round(gap, 3), "target_speed": round(float(v.target_speed), 3), **extra})


def anticipate_cut_ins(road: Any, horizon_s: float) -> None:
    """Make ``road.neighbour_vehicles`` (every IDM's leader and MOBIL's gaps) also count a vehicle predicted to be in
    the lane asked about ``horizon_s`` s from now (``anticipate_s``)."""
    road.neighbour_vehicles = partial(_neighbours_anticipating, road, horizon_s)


def _neighbours_anticipating(road: Any, horizon_s: float, vehicle: Any, lane_index: Any = None) -> tuple[Any, Any]:
    """(leader, follower) of ``vehicle`` in ``lane_index`` (default its own): highway-env's answer, or a vehicle
    whose offset from that lane's centre, moved on ``horizon_s`` s at its speed across the lane, lies within the
    lane's half width, if that one is nearer along the lane."""
    front, rear = type(road).neighbour_vehicles(road, vehicle, lane_index)
    lane_index = lane_index or vehicle.lane_index
    if not lane_index:
        return front, rear
    lane = road.network.get_lane(lane_index)
    s = lane_coordinates(road, lane, [vehicle])[0][1]
    s_front = np.inf if front is None else lane_coordinates(road, lane, [front])[0][1]
    s_rear = -np.inf if rear is None else lane_coordinates(road, lane, [rear])[0][1]
    for v, (_, s_v, lat_v, _) in zip(road.vehicles, lane_coordinates(road, lane, road.vehicles), strict=True):
        if v is vehicle or v is front or v is rear or not (s_rear < s_v < s_front):
            continue
        half = 0.5 * lane.width_at(s_v)
        if abs(lat_v) > 3.0 * half:
            continue
        across = v.speed * np.sin(v.heading - lane.heading_at(s_v))
        if abs(lat_v + horizon_s * across) > half:
            continue
        if s_v >= s:
            front, s_front = v, s_v
        else:
            rear, s_rear = v, s_v
    return front, rear
