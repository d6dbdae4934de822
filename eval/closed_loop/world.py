"""The closed loop's world interface and its highway-env implementation.

Everything the harness, the drivers, sample-and-select and the video need from a simulator
goes through ``World`` (nuPlan's split: what the other agents do is the world's business; the
planner, the ego controller and the metrics stay the same whichever world runs):

- the ego's state and size, the other agents' boxes, the road (``Road`` + ``RoadGeometry``);
- ``lane_plan``: a plan along the centre of the ego's current lane (constant velocity, the
  braking fallback);
- ``install_tracker`` / ``follow``: the ego becomes a plan-tracking vehicle and tracks a
  ``Reference``; ``install_expert``: the ego drives itself by the world's rule-based expert
  (worlds without one raise ConfigError);
- ``step``: one simulation step of ``SIM_DT`` s; ``crashed``, ``time``, ``leader_ttc``.

A ``WorldSource`` makes episode i's world from (run seed, episode), so an evaluation is a
deterministic function of (source, driver, run seed, episode). ``HighwaySource`` /
``HighwayWorld`` wrap highway-env; boxes come from ``data_tools.highway.convert.vehicle_rows``
(the recorder's conversion), so a snapshot holds exactly what a scene log of the same state
would hold and ``build_observation`` sees the same numbers online and offline: the other vehicles and
the road's static obstacles (``road.objects``: agents at speed 0, agent type static, ``is_truck`` 0).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from data_tools.highway.convert import lane_keys, road_from_env, static_objects, vehicle_rows
from data_tools.highway.env import SIM_HZ, make_env, step_simulation
from data_tools.highway.expert import ExpertConfig, install_expert
from data_tools.highway.record import episode_seeds
from drivebet.observation import WorldSnapshot
from drivebet.road import RoadGeometry
from drivebet.scenelog import Road
from eval.closed_loop.ego import install_tracking_ego
from eval.closed_loop.lane_plan import lane_plan
from eval.closed_loop.tracker import Reference

AGENT_COLUMNS = ("x", "y", "yaw", "vx", "vy", "length", "width")


class EgoTrack:
    """Ring buffer of the ego's last ``n`` world states (x, y, yaw, speed), one per log step.

    ``arrays()`` gives them oldest first with a mask that is False for slots before the
    episode started (their values are zeros).
    """

    def __init__(self, n: int) -> None:
        self.states = np.zeros((n, 4), dtype=np.float64)
        self.count = 0

    def push(self, state: np.ndarray) -> None:
        """Append one (4,) state as the newest entry."""
        self.states = np.roll(self.states, -1, axis=0)
        self.states[-1] = state
        self.count += 1

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """((n, 4) states, (n,) bool mask), oldest first, last = now."""
        n = len(self.states)
        mask = np.arange(n) >= n - min(self.count, n)
        return self.states.copy(), mask


class World(Protocol):
    """One closed-loop episode's simulator, seen in the world frame (x east, y north, yaw CCW)."""

    road: Road
    geometry: RoadGeometry
    duration_s: float        # the episode's length unless the config sets one

    @property
    def time(self) -> float:
        """s since the episode started."""

    @property
    def crashed(self) -> bool:
        """True once the ego's box has hit another agent's."""

    def ego_state(self) -> np.ndarray:
        """(4,) world x, y, yaw, speed of the ego."""

    def ego_size(self) -> np.ndarray:
        """(2,) length, width of the ego box, m."""

    def history(self, n: int) -> np.ndarray:
        """(k, 4) world x, y, yaw, speed of the ego at the k <= n simulation steps before the episode
        began, oldest first (a replay's logged past; (0, 4) where the ego has none)."""

    def agents(self) -> tuple[np.ndarray, np.ndarray]:
        """Other agents: ((N, 7) x, y, yaw, vx, vy, length, width, (N,) int8 agent type)."""

    def lane_plan(self, distances: np.ndarray) -> np.ndarray:
        """(T, 3) ego-frame plan ``distances`` (T,) m along the centre of the ego's current lane."""

    def install_tracker(self, tracker: Any) -> None:
        """Make the ego a plan-tracking vehicle (``TrackerConfig``) in its current state."""

    def install_expert(self, cfg: ExpertConfig, rng: np.random.Generator) -> None:
        """Let the world's rule-based expert drive the ego (ConfigError where there is none)."""

    def expert_rollout(self, cfg: ExpertConfig, seed: int, since_change_s: float, times: np.ndarray) -> np.ndarray:
        """(T, 3) world x, y, yaw of the world's expert driving on from the ego's state now for ``times`` (T,)
        s, in a copy of the world (ConfigError where there is no expert); ``since_change_s`` s since the
        ego's last lane change (the expert's minimum interval between changes counts from it)."""

    def start(self) -> None:
        """Begin the episode once the driver installed its ego (a scenario's scripted events start here)."""

    def follow(self, reference: Reference) -> None:
        """Track ``reference`` (world frame) from now on."""

    def step(self) -> bool:
        """Advance every agent and the ego by one step of SIM_DT s; True when the world ends the episode."""

    def leader_ttc(self) -> float:
        """Time-to-collision, s, to the agent ahead in the ego's lane at constant speeds (inf if none)."""

    def crash_partner(self) -> np.ndarray | None:
        """(7,) box (as ``agents`` rows) of the agent the ego collided with, None before any collision."""

    def events_log(self) -> list[dict[str, Any]]:
        """What the episode's scripted events did (JSON-ready; [] without events)."""

    def close(self) -> None:
        """Release the simulator."""


class WorldSource(Protocol):
    """Makes the world of each episode of an evaluation; ``name`` labels the reports."""

    name: str

    def make(self, run_seed: int, episode: int, render: bool = False) -> tuple[World, int, int]:
        """(world, episode seed (seeds the planner's sampling), expert seed) of episode ``episode``."""


def snapshot(world: World, track: EgoTrack) -> WorldSnapshot:
    """A one-anchor WorldSnapshot (B = 1) of now: the ego track, ego size and the other agents."""
    states, mask = track.arrays()
    agents, types = world.agents()
    return WorldSnapshot(
        ego_track=states[None],
        ego_track_mask=mask[None],
        ego_size=np.asarray(world.ego_size(), dtype=np.float64)[None],
        agents=agents[None],
        agents_type=types[None],
        agents_mask=np.ones((1, len(agents)), dtype=bool),
    )


# An event inside a highway-env episode (a scenario's scripted hazard): ``start(world, rng)`` once the
# ego is installed, then ``before_move(world)`` every step after all vehicles chose their controls.
class Event(Protocol):
    log: dict[str, Any]     # what the event did (kind, when, who), JSON-ready

    def start(self, world: HighwayWorld, rng: np.random.Generator) -> None: ...

    def before_move(self, world: HighwayWorld) -> None: ...


class HighwayWorld:
    """A running highway-env episode (one road, one ego) behind the ``World`` interface.

    ``env`` stays reachable for what only highway-env has (rendering, DAgger's branching).
    ``events`` are started by ``start`` and run inside every ``step``.
    """

    def __init__(self, env, events: list[Event] | None = None, event_seed: int = 0,
                 default_duration_s: float = 40.0) -> None:
        self.env = env.unwrapped
        self.road: Road = road_from_env(self.env.road)
        self.geometry = RoadGeometry(self.road)
        self.lane_id_of = {key: i for i, key in enumerate(lane_keys(self.env.road))}
        self.duration_s = float(self.env.config.get("duration", default_duration_s))
        self.events = list(events or [])
        self.event_seed = event_seed

    @property
    def ego(self):
        """The highway-env ego vehicle."""
        return self.env.vehicle

    @property
    def time(self) -> float:
        """s since reset (highway-env steps at the policy rate, SIM_HZ)."""
        return float(self.env.time)

    @property
    def crashed(self) -> bool:
        """highway-env's own box collision of the ego."""
        return bool(self.ego.crashed)

    def others(self) -> list:
        """Every road vehicle but the ego, in road order (the traffic; hazards edit it)."""
        ego = self.ego
        return [v for v in self.env.road.vehicles if v is not ego]

    def statics(self) -> list:
        """The road's static obstacles (``road.objects``, solid ones), in road order."""
        return static_objects(self.env.road)

    def ego_state(self) -> np.ndarray:
        """(4,) world x, y, yaw, speed of the ego."""
        r = vehicle_rows([self.ego], self.lane_id_of)
        return np.array([r["x"][0], r["y"][0], r["yaw"][0], r["speed"][0]], dtype=np.float64)

    def ego_size(self) -> np.ndarray:
        """(2,) the ego's highway-env LENGTH and WIDTH, m."""
        return np.array([self.ego.LENGTH, self.ego.WIDTH], dtype=np.float64)

    def history(self, n: int) -> np.ndarray:
        """A highway-env episode starts at reset: no past, (0, 4)."""
        return np.zeros((0, 4))

    def agents(self) -> tuple[np.ndarray, np.ndarray]:
        """Other vehicles, then static obstacles (speed 0, their LENGTH/WIDTH and heading): ((N, 7) x, y, yaw,
        vx, vy, length, width world frame, (N,) int8 type)."""
        others = self.others() + self.statics()
        if not others:
            return np.zeros((0, 7)), np.zeros(0, dtype=np.int8)
        r = vehicle_rows(others, None, (*AGENT_COLUMNS, "agent_type"))    # no lane ids: a snapshot has none
        return np.array([r[k] for k in AGENT_COLUMNS]).T.copy(), r["agent_type"]   # np.stack's bytes, faster

    def lane_plan(self, distances: np.ndarray) -> np.ndarray:
        """(T, 3) ego-frame plan along the centre of highway-env's current lane of the ego."""
        return lane_plan(self.ego.lane, self.ego_state()[:3], self.ego.position, distances)

    def install_tracker(self, tracker) -> None:
        """Replace the ego by a plan-tracking vehicle in the same state."""
        install_tracking_ego(self.env, tracker)

    def install_expert(self, cfg: ExpertConfig, rng: np.random.Generator) -> None:
        """Replace the ego by the recorder's IDM/MOBIL expert with parameters drawn from ``rng``."""
        install_expert(self.env, rng, cfg)

    def branch(self) -> HighwayWorld:
        """A copy of this world whose env and events are deep copies, copied together (an event's vehicles are
        the copy's, so ``step`` runs the events there as here); this world is left untouched. The road
        geometry and lane ids are shared (read-only)."""
        copied = copy.copy(self)
        copied.env, copied.events = copy.deepcopy((self.env, self.events))
        return copied

    def expert_rollout(self, cfg: ExpertConfig, seed: int, since_change_s: float, times: np.ndarray,
                       reach_m: float = 100.0) -> np.ndarray:
        """The recorder's expert (parameters from ``seed``) in place of the ego in a deep copy of the env
        holding the vehicles within ``reach_m`` of the ego, simulated to the last of ``times`` (multiples of
        SIM_DT); its world poses at ``times``. The copy's traffic drives on by its own rules (scripted events
        do not act in it); this env is untouched."""
        road = self.env.road
        everyone = road.vehicles
        ego = np.asarray(self.ego.position)
        # only the vehicles that can matter within the horizon are copied and simulated
        road.vehicles = [v for v in everyone if v is self.ego or np.hypot(*(v.position - ego)) <= reach_m]
        try:
            sim = copy.deepcopy(self.env)
        finally:
            road.vehicles = everyone
        expert = install_expert(sim, np.random.default_rng(seed), cfg)
        expert.since_change = since_change_s
        steps = np.round(np.asarray(times) * SIM_HZ).astype(int)
        track = []                                     # (x, y, yaw) after each simulation step
        for _ in range(int(steps[-1])):
            step_simulation(sim)
            r = vehicle_rows([expert], self.lane_id_of)
            track.append((r["x"][0], r["y"][0], r["yaw"][0]))
        sim.close()
        return np.array(track, dtype=np.float64)[steps - 1]

    def start(self) -> None:
        """Start the episode's events (after the ego is installed), each with its own seeded generator."""
        for i, event in enumerate(self.events):
            event.start(self, np.random.default_rng([self.event_seed, i]))

    def follow(self, reference: Reference) -> None:
        """Hand ``reference`` to the plan-tracking ego."""
        self.ego.follow(reference)

    def _before_move(self) -> None:
        for event in self.events:
            event.before_move(self)

    def step(self) -> bool:
        """One SIM_DT step of the road (``step_simulation``); True at the env's own termination."""
        return step_simulation(self.env, self._before_move if self.events else None)

    def leader_ttc(self) -> float:
        """Time-to-collision (s) of the ego to the vehicle or static obstacle ahead in its lane at constant speeds
        (highway-env's ``neighbour_vehicles`` searches ``road.objects`` too).

        Gap = distance along the lane between the box centres minus half of both lengths;
        0 when the boxes already overlap along the lane, inf with no leader or no closing speed.
        """
        ego = self.ego
        lane = self.env.road.network.get_lane(ego.lane_index)
        leader, _ = self.env.road.neighbour_vehicles(ego, ego.lane_index)
        if leader is None:
            return float("inf")
        s_ego = lane.local_coordinates(ego.position)[0]
        s_lead = lane.local_coordinates(leader.position)[0]
        gap = s_lead - s_ego - 0.5 * (ego.LENGTH + leader.LENGTH)
        if gap <= 0.0:
            return 0.0
        closing = (ego.speed * np.cos(ego.heading - lane.heading_at(s_ego))
                   - leader.speed * np.cos(leader.heading - lane.heading_at(s_lead)))
        return float(gap / closing) if closing > 0.0 else float("inf")

    def crash_partner(self) -> np.ndarray | None:
        """(7,) box of the crashed vehicle or obstacle nearest to the ego once the ego crashed (highway-env
        marks both)."""
        if not self.crashed:
            return None
        hit = [v for v in self.others() + self.statics() if v.crashed]
        if not hit:
            return None
        r = vehicle_rows(hit, self.lane_id_of)
        boxes = np.stack([r[k] for k in AGENT_COLUMNS], axis=1)
        ego = self.ego_state()
        return boxes[int(np.argmin(np.hypot(boxes[:, 0] - ego[0], boxes[:, 1] - ego[1])))]

    def events_log(self) -> list[dict[str, Any]]:
        """Each event's ``log`` dict, in order."""
        return [dict(event.log) for event in self.events]

    def close(self) -> None:
        """Close the env."""
        self.env.close()


# builds one episode's events from its world (``[]``: stock traffic)
EventFactory = Callable[[], list[Event]]


@dataclass(frozen=True)
class HighwaySource:
    """Episodes of a highway-env id: episode i of run seed s starts from the traffic of
    ``record-highway --seed s`` scene i (``episode_seeds``); ``env_config`` overrides the env's
    defaults; ``events`` (a scenario's hazards) build each episode's scripted events."""

    env_id: str
    env_config: dict[str, Any] = field(default_factory=dict)
    name: str = ""
    events: EventFactory | None = None
    default_duration_s: float = 40.0

    def __post_init__(self) -> None:
        if not self.name:
            object.__setattr__(self, "name", self.env_id)

    def __hash__(self) -> int:
        return hash((self.env_id, self.name))

    def make(self, run_seed: int, episode: int, render: bool = False) -> tuple[HighwayWorld, int, int]:
        """The reset env of the episode as a HighwayWorld, its env seed and expert seed."""
        env_seed, expert_seed = episode_seeds(run_seed, episode)
        env = make_env(self.env_id, self.env_config, env_seed, render=render)
        events = self.events() if self.events is not None else []
        return HighwayWorld(env, events, env_seed, self.default_duration_s), env_seed, expert_seed

