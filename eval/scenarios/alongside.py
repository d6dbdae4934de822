"""The DAgger-only hazard ``alongside``: a slower leader ahead of the ego and a car beside it that stays (the
probes' ``lane_change_blocked`` on the road); the scripted-hazard conventions of ``eval.scenarios.hazards``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from drivebet.config import require
from eval.closed_loop.world import HighwayWorld
from eval.scenarios.hazards import HazardEvent, _check_span, _clear, _place, _s, _uniform


@dataclass
class AlongsideHazard:
    """A lane change wanted and blocked: a slower leader ahead of the ego, a car beside it that stays.

    At the start a car is placed in a side lane (left or right at random where both exist) with its centre
    ``offset_m`` ahead of the ego's (negative: behind), driving at the ego's speed + ``speed_delta_mps`` and keeping
    that speed and its lane (no lane changes); a leader ``leader_gap_m`` ahead of the ego's front bumper in the ego's
    lane, ``leader_slower_mps`` slower than the ego and keeping that speed and its lane. The side lane ``clear_m``
    around the car and the ego's lane up to ``clear_m`` past the leader are cleared of traffic. A DAgger-only hazard
    (configs/dagger/alongside.yaml): driven with drawn route commands it gives the planner told towards a lane
    with a car alongside while a slow leader makes the change attractive, whose labelling expert waits.
    ``start_s`` > 0: both are placed at that time (drawn), relative to the ego's state then, instead of at the
    start - DAgger labels a state only once the observation's history lies behind the ego (2 s), and by then a
    planner has braked behind a leader placed at the start and the car beside has pulled away, so the state the
    probes ask about (closing in on the leader, the car overlapping) is never labelled."""

    offset_m: tuple[float, float] = (-8.0, 8.0)
    speed_delta_mps: tuple[float, float] = (-1.0, 1.0)
    leader_gap_m: tuple[float, float] = (25.0, 45.0)
    leader_slower_mps: tuple[float, float] = (4.0, 8.0)
    clear_m: float = 30.0
    start_s: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        _check_span(self.start_s, "alongside.start_s")
        _check_span(self.offset_m, "alongside.offset_m", -1e9)
        _check_span(self.speed_delta_mps, "alongside.speed_delta_mps", -1e9)
        _check_span(self.leader_gap_m, "alongside.leader_gap_m", 5.0)
        _check_span(self.leader_slower_mps, "alongside.leader_slower_mps")
        require(self.clear_m >= 0, "alongside.clear_m", "must be >= 0")

    def event(self) -> Alongside:
        return Alongside(self)


class Alongside(HazardEvent):
    """One episode's car alongside and slow leader (``AlongsideHazard``)."""

    kind = "alongside"
    car: Any = None             # the vehicle beside the ego (set by start)
    leader: Any = None          # the slow leader (set by start)

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None:
        c = self.cfg
        sides = world.env.road.network.side_lanes(world.ego.lane_index)
        self.side_pick = int(rng.integers(len(sides)))
        self.draws = (_uniform(rng, c.offset_m), _uniform(rng, c.speed_delta_mps), _uniform(rng, c.leader_gap_m),
                      _uniform(rng, c.leader_slower_mps))
        self.t0 = _uniform(rng, c.start_s) if c.start_s[1] > 0 else 0.0   # drawn only where asked: old bytes kept
        if self.t0 <= 0.0:
            self._place_both(world)

    def before_move(self, world: HighwayWorld) -> None:
        if self.car is None and world.time >= self.t0:
            self._place_both(world)

    def _place_both(self, world: HighwayWorld) -> None:
        """The car beside and the leader, placed relative to the ego's state now."""
        c, ego = self.cfg, world.ego
        sides = world.env.road.network.side_lanes(ego.lane_index)
        side = sides[min(self.side_pick, len(sides) - 1)]     # the ego may have changed lanes before a late start
        offset, delta, gap, slower = self.draws
        v = float(ego.speed)
        lane = world.env.road.network.get_lane(ego.lane_index)
        s_ego = _s(ego, lane)
        s_car = _s(ego, world.env.road.network.get_lane(side)) + offset
        s_lead = s_ego + ego.LENGTH + gap
        _clear(world, side, s_car - c.clear_m, s_car + c.clear_m)
        _clear(world, ego.lane_index, s_ego + 1.0, s_lead + c.clear_m)
        speed = max(v + delta, 0.0)
        self.car = _place(world, side, s_car, speed)
        self.leader = _place(world, ego.lane_index, s_lead, max(v - slower, 0.0))
        self.log.update(fired=True, side=int(side[2]), offset_m=round(offset, 3), speed_mps=round(speed, 3),
                        leader_gap_m=round(gap, 3), leader_slower_mps=round(slower, 3))
        if self.t0 > 0.0:
            self.log.update(fired_at_s=round(world.time, 3))
