"""Scripted hazards inside normal highway-env traffic: the events of the scenario suite.

Each hazard is a ``eval.closed_loop.world.Event``: ``start(world, rng)`` runs once the ego is
installed (it may place or restyle vehicles), ``before_move(world)`` after every vehicle chose its
controls and before they move (it may override a vehicle's controls). All the randomness of one
episode's hazard comes from ``rng`` (seeded from (episode seed, event index)), so an episode repeats
exactly. ``log`` says what the hazard did; ``log["fired"]`` is True once the hazard happened.

Geometry is in highway-env's own frame (lanes, ``local_coordinates``: s along the lane, lateral
offset to the right of travel); the world frame of the rest of the harness is its mirror image.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from data_tools.highway.env import SIM_DT
from drivebet.config import require
from eval.closed_loop.world import HighwayWorld


def _uniform(rng: np.random.Generator, span: tuple[float, float]) -> float:
    lo, hi = span
    return float(lo + (hi - lo) * rng.random())


def _check_span(span: tuple[float, float], key: str, lo: float = 0.0) -> None:
    require(lo <= span[0] <= span[1], key, f"expected {lo} <= low <= high, got {list(span)}")


def _s(vehicle: Any, lane: Any) -> float:
    """m along ``lane`` of the vehicle's centre."""
    return float(lane.local_coordinates(vehicle.position)[0])


def _clear(world: HighwayWorld, lane_index: Any, s_lo: float, s_hi: float) -> int:
    """Remove the non-ego vehicles in ``lane_index`` whose centre lies ``s_lo``..``s_hi`` m along it; the count."""
    lane = world.env.road.network.get_lane(lane_index)
    road = world.env.road
    gone = [v for v in world.others() if v.lane_index == lane_index and s_lo <= _s(v, lane) <= s_hi]
    for v in gone:
        road.vehicles.remove(v)
    return len(gone)


def _place(world: HighwayWorld, lane_index: Any, s: float, speed: float, target_speed: float | None = None,
           cls: type = IDMVehicle) -> Any:
    """Put a vehicle of ``cls`` at the centre of ``lane_index``, ``s`` m along it, at ``speed`` m/s."""
    road = world.env.road
    lane = road.network.get_lane(lane_index)
    if cls is Vehicle:
        v = Vehicle(road, lane.position(s, 0.0), lane.heading_at(s), speed)
    else:
        v = cls(road, lane.position(s, 0.0), lane.heading_at(s), speed, target_lane_index=lane_index,
                target_speed=speed if target_speed is None else target_speed, enable_lane_change=False)
    road.vehicles.append(v)
    return v


class HazardEvent:
    """Base of one episode's hazard: ``cfg`` its config, ``log`` what it did (``kind``, ``fired`` and its
    draws); ``before_move`` does nothing unless the hazard acts during the episode."""

    kind = ""

    def __init__(self, cfg: Any) -> None:
        self.cfg = cfg
        self.log: dict[str, Any] = {"kind": self.kind, "fired": False}

    def before_move(self, world: HighwayWorld) -> None:
        return


def _hold_speed(v: Any, final: float, idm_accel: float) -> float:
    """Acceleration that keeps ``v`` at or below ``final`` m/s without going backwards."""
    return max(min(idm_accel, (final - v.speed) / SIM_DT), -v.speed / SIM_DT)


@dataclass
class CutInHazard:
    """A car in a lane beside the ego holds a gap ahead of it, then cuts in.

    At the start a car is placed in a side lane (left or right at random where both exist) beside
    the ego; until ``start_s`` it holds its front at ``time_gap_s`` x the ego's speed ahead of the
    ego's front bumper; then it changes into the ego's lane with highway-env's lateral controller at
    time constant ``lateral_time_s`` (1 / KP_LATERAL) and drives on at ``speed_ratio`` x the ego's
    speed. ``clear_ahead_m`` of both lanes ahead of its start are cleared of traffic at the start. It fires at the latest ``max_wait_s`` after ``start_s`` wherever it is (``log`` has the
    time gap it fired at).
    """

    start_s: tuple[float, float] = (1.0, 3.0)
    time_gap_s: tuple[float, float] = (0.5, 1.2)
    lateral_time_s: tuple[float, float] = (0.6, 3.0)
    speed_ratio: tuple[float, float] = (0.75, 0.95)
    max_wait_s: float = 4.0
    hold_gain: float = 0.5              # 1/s^2 of position error, in m/s^2 per m (critically damped with 2 sqrt)
    clear_ahead_m: float = 60.0         # m of its lane and of the ego's cleared ahead of its start

    def __post_init__(self) -> None:
        for key in ("start_s", "time_gap_s", "lateral_time_s", "speed_ratio"):
            _check_span(getattr(self, key), f"cut_in.{key}")
        require(self.lateral_time_s[0] > 0, "cut_in.lateral_time_s", "must be > 0 s")
        require(self.max_wait_s >= 0, "cut_in.max_wait_s", "must be >= 0")
        require(self.hold_gain > 0, "cut_in.hold_gain", "must be > 0")
        require(self.clear_ahead_m >= 0, "cut_in.clear_ahead_m", "must be >= 0")

    def event(self) -> CutIn:
        return CutIn(self)


class CutIn(HazardEvent):
    """One episode's cut-in (``CutInHazard``)."""

    kind = "cut_in"
    car: Any = None             # the vehicle placed beside the ego (set by start)

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        c, ego = self.cfg, world.ego
        sides = world.env.road.network.side_lanes(ego.lane_index)
        side = sides[int(rng.integers(len(sides)))]
        self.t0 = _uniform(rng, c.start_s)
        self.gap_s = _uniform(rng, c.time_gap_s)
        self.tau = _uniform(rng, c.lateral_time_s)
        self.ratio = _uniform(rng, c.speed_ratio)
        lane = world.env.road.network.get_lane(side)
        s = _s(ego, lane) + ego.LENGTH + self.gap_s * ego.speed
        # room for it beside the ego and ahead (its own IDM would otherwise hold it back), and the ego's gap free
        _clear(world, side, s - 25.0, s + c.clear_ahead_m)
        _clear(world, ego.lane_index, _s(ego, lane) + 1.0, s + c.clear_ahead_m)
        self.car = _place(world, side, s, float(ego.speed))
        self.log.update(start_s=round(self.t0, 3), time_gap_s=round(self.gap_s, 3), lateral_time_s=round(self.tau, 3),
                        speed_ratio=round(self.ratio, 3))

    def _gap_error(self, world: HighwayWorld) -> tuple[float, float]:
        """(m the car's centre lies ahead of where the asked gap puts it, its time gap to the ego now, s)."""
        ego, car = world.ego, self.car
        lane = world.env.road.network.get_lane(car.lane_index)
        ahead = _s(car, lane) - _s(ego, lane)
        want = 0.5 * (ego.LENGTH + car.LENGTH) + self.gap_s * ego.speed
        bumper_gap = ahead - 0.5 * (ego.LENGTH + car.LENGTH)
        return ahead - want, bumper_gap / max(float(ego.speed), 1e-3)

    def before_move(self, world: HighwayWorld) -> None:
        car, ego, c = self.car, world.ego, self.cfg
        if car.crashed or self.log["fired"]:
            return
        error, gap_now = self._gap_error(world)
        if world.time >= self.t0 and (abs(error) < 2.0 or world.time >= self.t0 + c.max_wait_s):
            if ego.lane_index not in world.env.road.network.side_lanes(car.lane_index):
                return      # the ego left the lane beside the car: nothing to cut into
            car.target_lane_index = ego.lane_index
            car.KP_LATERAL = 1.0 / self.tau
            car.target_speed = self.ratio * float(ego.speed)
            self.log.update(fired=True, fired_at_s=round(world.time, 3), fired_time_gap_s=round(gap_now, 3))
            return
        hold = -c.hold_gain * error + 2.0 * np.sqrt(c.hold_gain) * (float(ego.speed) - float(car.speed))
        # its own IDM wins over holding the gap only where a car ahead in its lane is within half a second
        front, _ = world.env.road.neighbour_vehicles(car, car.lane_index)
        close = front is not None and car.lane_distance_to(front) - 0.5 * (car.LENGTH + front.LENGTH) < max(
            10.0, 0.5 * float(car.speed))
        car.action["acceleration"] = float(np.clip(min(hold, car.action["acceleration"]) if close else hold,
                                                   -6.0, 3.0))


@dataclass
class HardBrakeHazard:
    """The ego's leader brakes hard: at the start a leader is placed ``leader_gap_s`` x the ego's speed
    ahead in its lane at its speed (that stretch of lane cleared); at ``start_s`` it brakes at
    ``decel_mps2`` to ``final_fraction`` x its speed (one of the listed fractions: 0 = a standstill) and
    drives on at most that fast (slower where its own IDM brakes for a car ahead)."""

    start_s: tuple[float, float] = (3.0, 6.0)
    leader_gap_s: tuple[float, float] = (1.5, 2.5)
    decel_mps2: tuple[float, float] = (6.0, 8.0)
    final_fraction: tuple[float, ...] = (0.0, 0.3)

    def __post_init__(self) -> None:
        for key in ("start_s", "leader_gap_s", "decel_mps2"):
            _check_span(getattr(self, key), f"hard_brake.{key}")
        require(len(self.final_fraction) > 0 and all(0 <= f < 1 for f in self.final_fraction),
                "hard_brake.final_fraction", "expected fractions in [0, 1)")

    def event(self) -> HardBrake:
        return HardBrake(self)


class HardBrake(HazardEvent):
    """One episode's hard braking of the leader (``HardBrakeHazard``)."""

    kind = "hard_brake"
    final: float | None = None  # m/s it brakes to, fixed when it fires

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        c, ego = self.cfg, world.ego
        self.t0 = _uniform(rng, c.start_s)
        self.decel = _uniform(rng, c.decel_mps2)
        self.fraction = float(c.final_fraction[int(rng.integers(len(c.final_fraction)))])
        gap_s = _uniform(rng, c.leader_gap_s)
        lane = world.env.road.network.get_lane(ego.lane_index)
        s = _s(ego, lane) + ego.LENGTH + gap_s * ego.speed
        _clear(world, ego.lane_index, _s(ego, lane) + 1.0, s + 30.0)
        self.leader = _place(world, ego.lane_index, s, float(ego.speed))
        self.log.update(start_s=round(self.t0, 3), decel_mps2=round(self.decel, 3), final_fraction=self.fraction,
                        leader_gap_s=round(gap_s, 3))

    def before_move(self, world: HighwayWorld) -> None:
        v = self.leader
        if v.crashed or world.time < self.t0:
            return
        if self.final is None:
            self.final = self.fraction * float(v.speed)
            self.log.update(fired=True, fired_at_s=round(world.time, 3), speed_mps=round(float(v.speed), 3))
            v.target_speed = self.final
        accel = v.action["acceleration"]
        v.action["acceleration"] = (_hold_speed(v, self.final, accel) if v.speed <= self.final + 1e-9
                                    else max(-self.decel, (self.final - v.speed) / SIM_DT))


@dataclass
class StoppedCarHazard:
    """A broken-down car stands in the ego's lane ``ahead_m`` ahead of it at the start (beyond the
    perception range: first seen as the ego closes in); the lane between the ego and the car is cleared."""

    ahead_m: tuple[float, float] = (130.0, 200.0)

    def __post_init__(self) -> None:
        _check_span(self.ahead_m, "stopped_car.ahead_m", 10.0)

    def event(self) -> StoppedCar:
        return StoppedCar(self)


class StoppedCar(HazardEvent):
    """One episode's broken-down car (``StoppedCarHazard``)."""

    kind = "stopped_car"

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        ego = world.ego
        ahead = _uniform(rng, self.cfg.ahead_m)
        lane = world.env.road.network.get_lane(ego.lane_index)
        s = _s(ego, lane) + ahead
        # the lane is cleared from the ego to past the car: the hazard is the car itself, not a queue of traffic
        # merging out of the blocked lane in front of the ego (highway-env's MOBIL cars crash into each other
        # there, and the ego with them)
        _clear(world, ego.lane_index, _s(ego, lane) + 1.0, s + 15.0)
        _place(world, ego.lane_index, s, 0.0, cls=Vehicle)
        self.log.update(fired=True, ahead_m=round(ahead, 3))


class TruckVehicle(IDMVehicle):
    """A highway-env IDM vehicle with a truck's box (its class name marks it ``truck`` in scene logs)."""

    LENGTH = 12.0
    WIDTH = 2.5


@dataclass
class TrucksHazard:
    """Slow trucks in the right lanes: at the start ``fraction`` of all vehicles (drawn among those in the
    ``right_lanes`` rightmost lanes whose longer box overlaps no one) become trucks keeping their lane
    at ``speed_mps``."""

    fraction: tuple[float, float] = (0.10, 0.15)
    speed_mps: tuple[float, float] = (16.0, 20.0)
    right_lanes: int = 2

    def __post_init__(self) -> None:
        _check_span(self.fraction, "trucks.fraction")
        require(self.fraction[1] <= 1.0, "trucks.fraction", "must be <= 1")
        _check_span(self.speed_mps, "trucks.speed_mps")
        require(self.right_lanes >= 1, "trucks.right_lanes", "must be >= 1")

    def event(self) -> Trucks:
        return Trucks(self)


class Trucks(HazardEvent):
    """One episode's trucks (``TrucksHazard``)."""

    kind = "trucks"

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        c, road = self.cfg, world.env.road
        others = world.others()
        want = round(_uniform(rng, c.fraction) * len(others))
        made = 0
        for i in rng.permutation(len(others)):
            if made >= want:
                break
            v = others[int(i)]
            lanes = road.network.all_side_lanes(v.lane_index)
            if v.lane_index[2] < len(lanes) - c.right_lanes or not self._room(world, v):
                continue
            truck = TruckVehicle(road, v.position.copy(), float(v.heading), 0.0, target_lane_index=v.lane_index,
                                 enable_lane_change=False)
            truck.speed = truck.target_speed = _uniform(rng, c.speed_mps)
            road.vehicles[road.vehicles.index(v)] = truck
            made += 1
        self.log.update(fired=made > 0, trucks=made)

    @staticmethod
    def _room(world: HighwayWorld, v: Any) -> bool:
        """No other vehicle (the ego included) in ``v``'s lane within a truck's reach of it."""
        lane = world.env.road.network.get_lane(v.lane_index)
        s = _s(v, lane)
        reach = 0.5 * (TruckVehicle.LENGTH + Vehicle.LENGTH) + 2.0
        return not any(o is not v and o.lane_index == v.lane_index and abs(_s(o, lane) - s) < reach
                       for o in world.env.road.vehicles)


@dataclass
class TrafficSpeedHazard:
    """Faster (or slower) traffic: every other vehicle's speed and IDM target speed drawn from ``speed_mps``
    (with ``ego`` the ego's starting speed too; its driver chooses its speed from there)."""

    speed_mps: tuple[float, float] = (25.0, 35.0)
    ego: bool = True

    def __post_init__(self) -> None:
        _check_span(self.speed_mps, "traffic_speed.speed_mps")
        require(self.speed_mps[1] <= Vehicle.MAX_SPEED, "traffic_speed.speed_mps",
                f"must be <= highway-env's MAX_SPEED {Vehicle.MAX_SPEED} m/s")

    def event(self) -> TrafficSpeed:
        return TrafficSpeed(self)


class TrafficSpeed(HazardEvent):
    """One episode's traffic speeds (``TrafficSpeedHazard``)."""

    kind = "traffic_speed"

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        others = world.others()
        speeds = rng.uniform(*self.cfg.speed_mps, size=len(others) + 1)
        for v, speed in zip(others, speeds[1:], strict=True):
            v.speed = v.target_speed = float(speed)
        if self.cfg.ego:
            world.ego.speed = float(speeds[0])
        self.log.update(fired=True, mean_speed_mps=round(float(speeds[1:].mean()), 3) if len(others) else None,
                        ego_speed_mps=round(float(world.ego.speed), 3))


@dataclass
class LaneDropHazard:
    """The ego's lane ends ahead (a road whose lane ends at a static block: ``drivebet-lane-drop-v0``): the
    hazard watches, and fires once the ego's front reaches the drop zone, the last ``zone_m`` m before the
    block at the end of its starting lane (in that lane or beside it); ``log`` has the distance to the end at
    the start and whether the ego was still in the ending lane when it got there."""

    zone_m: float = 30.0

    def __post_init__(self) -> None:
        require(self.zone_m >= 0, "lane_drop.zone_m", "must be >= 0 m")

    def event(self) -> LaneDrop:
        return LaneDrop(self)


class LaneDrop(HazardEvent):
    """One episode's lane drop (``LaneDropHazard``)."""

    kind = "lane_drop"

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        ego = world.ego
        self.lane_index = ego.lane_index
        lane = world.env.road.network.get_lane(self.lane_index)
        ends = [o for o in world.statics() if o.lane_index == self.lane_index and _s(o, lane) > _s(ego, lane)]
        require(len(ends) > 0, "lane_drop", f"no static block ahead in the ego's lane {self.lane_index} "
                                            f"(env {world.env.spec.id}: a lane-drop road needs one)")
        self.end = min(ends, key=lambda o: _s(o, lane))
        self.log.update(ahead_m=round(self._to_end(world), 3))

    def _to_end(self, world: HighwayWorld) -> float:
        """m from the ego's front bumper to the block's rear, along the ending lane."""
        ego, lane = world.ego, world.env.road.network.get_lane(self.lane_index)
        return _s(self.end, lane) - _s(ego, lane) - 0.5 * (ego.LENGTH + self.end.LENGTH)

    def before_move(self, world: HighwayWorld) -> None:
        if self.log["fired"] or self._to_end(world) > self.cfg.zone_m:
            return
        self.log.update(fired=True, fired_at_s=round(world.time, 3),
                        in_ending_lane=world.ego.lane_index == self.lane_index)
