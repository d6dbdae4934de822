"""The IDM/MOBIL expert as a probe planner: every probe case re-enacted in highway-env.

The learned planners imitate ``data_tools.highway.expert.ExpertVehicle``; this module asks the
teacher the probes' questions, so that a criterion the expert itself fails is not asked of its
students. For each case of an ``eval.probes.cases.ProbeCases`` family:

- the probe road becomes a highway-env road of straight lanes, lane i centred at env
  y = +i * lane_width from x = 0 to road_length (the probe frame has lane i at y = -i * lane_width:
  the recorder's mirror ``y_world = -y_env``, ``yaw_world = -heading_env`` of
  ``data_tools.highway.convert``; ``to_env`` / ``vehicle_rows`` map both ways), without a
  speed limit, so the expert's desired speed is never clipped;
- the ego is an ``ExpertVehicle`` in the state the case's ego track ends in (position, heading,
  speed; its history was driven straight at constant speed, and the expert's controls have no
  memory beyond that state), with fixed parameters: desired speed = its speed now (a free lane
  means "keep going"), IDM time headway and MOBIL politeness from ``eval.probes.config.ExpertProbeConfig``
  (the middles of the recorder's ranges), no random lane-change wishes;
- every other car is scripted: at each 0.1 s step it is put where the probe's judge predicts it
  (``eval.probes.cases.hazard_boxes``' rule: constant velocity, or, for ``lane_aware`` families' hazards,
  finishing its lane change), with the speed it moved at over that step, so the expert's IDM reads
  the same closing speeds as the judge assumes;
- the simulation runs the observation's ``future_s`` at its ``dt`` (10 Hz, the recorder's rate) and
  the ego's poses at the waypoint times, in the ego frame at the anchor, are the (T, 3) plan.

Lane changes follow the case's ``command`` (``lane_policy: command``): 0 keep = no lane change
(the training data's command 0 means the expert kept its lane for the 6 s); 1 left / 2 right = a
standing wish to change to that side, executed once MOBIL's safety criterion holds (the
recorder's discretionary changes), and MOBIL only ever considers that side. ``lane_policy:
mobil`` ignores the command and lets MOBIL (incentive, keep-right bias, safety) choose freely.

The expert is deterministic: its greedy plan and its K "sampled" plans are the same plan.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road as EnvRoad
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from data_tools.highway.convert import vehicle_rows
from data_tools.highway.expert import LEFT, RIGHT, ExpertConfig, ExpertParams, ExpertVehicle
from drivebet.observation import ObservationConfig
from drivebet.road import RoadGeometry
from eval.closed_loop.frames import world_to_ego
from eval.closed_loop.select import rollout_constant_velocity, rollout_lane_aware

if TYPE_CHECKING:
    from eval.probes.cases import ProbeCases
    from eval.probes.config import ExpertProbeConfig, ProbesConfig


def to_env(poses: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) probe/world x, y, yaw -> ((..., 2) highway-env positions, (...,) env headings): y and yaw mirrored."""
    poses = np.asarray(poses, dtype=np.float64)
    return np.stack([poses[..., 0], -poses[..., 1]], axis=-1), -poses[..., 2]


def env_road(lanes: int, lane_width: float, length: float) -> EnvRoad:
    """A highway-env road of ``lanes`` straight lanes ("0" -> "1", index i centred at env y = i * lane_width,
    x from 0 to ``length`` m), no speed limit; outer edges continuous, inner ones striped."""
    net = RoadNetwork()
    for i in range(lanes):
        lines = (LineType.CONTINUOUS_LINE if i == 0 else LineType.STRIPED,
                 LineType.CONTINUOUS_LINE if i == lanes - 1 else LineType.NONE)
        net.add_lane("0", "1", StraightLane([0.0, i * lane_width], [length, i * lane_width], width=lane_width,
                                            line_types=lines, speed_limit=None))
    return EnvRoad(network=net, np_random=np.random.RandomState(0), record_history=False)


class ScriptedVehicle(Vehicle):
    """A highway-env vehicle that ignores controls and moves along given poses, one per simulation step.

    ``poses`` (n, 3) world x, y, yaw at steps 1..n; ``start`` (7,) its agent row now (x, y, yaw, vx, vy,
    length, width). At step k its speed is its displacement over that step along its heading / dt, the
    closing speed the expert's IDM sees."""

    def __init__(self, road: EnvRoad, start: np.ndarray, poses: np.ndarray, dt: float):
        pos, heading = to_env(start[:3])
        super().__init__(road, pos, float(heading), float(np.hypot(start[3], start[4])))
        self.LENGTH, self.WIDTH = float(start[5]), float(start[6])
        self.path, self.headings = to_env(poses)
        prev = np.concatenate([pos[None], self.path[:-1]])
        along = np.stack([np.cos(self.headings), np.sin(self.headings)], axis=-1)
        self.speeds = np.sum((self.path - prev) * along, axis=-1) / dt
        self.k = 0

    def act(self, action: dict | str | None = None) -> None:
        """Scripted: no controls."""

    def step(self, dt: float) -> None:
        """Move to the next scripted pose."""
        self.position = self.path[self.k].copy()
        self.heading, self.speed = float(self.headings[self.k]), float(self.speeds[self.k])
        self.k += 1
        self.on_state_update()


class ProbeExpert(ExpertVehicle):
    """``ExpertVehicle`` whose lane changes may be limited to some sides (LEFT -1 / RIGHT +1, highway-env's
    lane-index steps); ``sides=None`` leaves every reachable lane to MOBIL."""

    def __init__(self, *args, sides: tuple[int, ...] | None = None, **kwargs):
        super().__init__(*args, **kwargs)
        self.sides = sides

    def reachable_side_lanes(self) -> list:
        lanes = super().reachable_side_lanes()
        return lanes if self.sides is None else [ln for ln in lanes if ln[2] - self.lane_index[2] in self.sides]


def _install(road: EnvRoad, state: np.ndarray, size: np.ndarray, command: int, cfg: ExpertProbeConfig,
             dt: float) -> ProbeExpert:
    """The ego expert at world ``state`` (x, y, yaw, speed) with box ``size`` (length, width), following
    ``command`` under ``cfg.lane_policy`` (see the module docstring)."""
    pos, heading = to_env(state[:3])
    params = ExpertParams(desired_speed=float(state[3]), politeness=cfg.politeness, time_headway=cfg.time_headway_s,
                          discretionary_rate=0.0)
    side = {1: LEFT, 2: RIGHT}.get(int(command))
    sides = None if cfg.lane_policy == "mobil" else (() if side is None else (side,))
    ego = ProbeExpert(road, pos, float(heading), float(state[3]), params, ExpertConfig(),
                      np.random.default_rng(0), dt, sides=sides)
    ego.LENGTH, ego.WIDTH = float(size[0]), float(size[1])
    if cfg.lane_policy == "command" and side is not None:
        ego.wish = (side, np.inf)  # never expires: executed as soon as the change is safe
    return ego


def expert_drive(state: np.ndarray, size: np.ndarray, command: int, agents: np.ndarray, agent_poses: np.ndarray,
                 road: EnvRoad, cfg: ExpertProbeConfig, dt: float) -> tuple[np.ndarray, bool]:
    """Drive the expert on the empty highway-env ``road`` from world ``state`` (4,) x, y, yaw, speed with box
    ``size`` (length, width) among scripted cars, following ``command`` (0 keep, 1 left, 2 right) under
    ``cfg.lane_policy``.

    ``agents`` (N, 7) agent rows now; ``agent_poses`` (N, n, 3) their world poses after steps 1..n, dt s
    apart. Returns ((n, 3) the ego's world x, y, yaw after each step, whether it crashed in highway-env)."""
    ego = _install(road, state, size, command, cfg, dt)
    road.vehicles = [ego, *(ScriptedVehicle(road, a, p, dt) for a, p in zip(agents, agent_poses, strict=True))]
    out = np.empty((agent_poses.shape[1], 3))
    for k in range(len(out)):
        road.act()
        road.step(dt)
        r = vehicle_rows([ego], {})
        out[k] = r["x"][0], r["y"][0], r["yaw"][0]
    return out, bool(ego.crashed)


def expert_plans(cases: ProbeCases, geometry: RoadGeometry, obs_cfg: ObservationConfig, cfg: ProbesConfig,
                 expert: ExpertProbeConfig) -> tuple[np.ndarray, np.ndarray]:
    """((B, 1 + num_samples, T, 3) float64 ego-frame plans, (B,) bool crashed in highway-env) of the ``expert``
    on ``cases`` on ``cfg``'s road (its 1 + K plans per case are one deterministic plan), waypoints every
    1 / future_hz s as ``obs_cfg`` asks. The other cars move as the judge predicts them: constant
    velocity, hazards of ``lane_aware`` families along their lane."""
    stride, n = obs_cfg.future_stride, obs_cfg.future_steps * obs_cfg.future_stride
    times = obs_cfg.dt * np.arange(1, n + 1)
    snap = cases.snapshot
    plans = np.empty((len(cases.params), obs_cfg.future_steps, 3))
    crashed = np.zeros(len(cases.params), dtype=bool)
    road = env_road(cfg.lanes, cfg.lane_width, cfg.road_length)  # one road; each drive sets its vehicles
    for b in range(len(cases.params)):  # one highway-env simulation per case: the simulator is sequential
        present = snap.agents_mask[b]
        agents = snap.agents[b][present]
        poses = rollout_constant_velocity(agents, times)[..., :3]
        aware = cases.hazard[b][present] & cases.lane_aware
        if aware.any():
            poses[aware] = rollout_lane_aware(agents[aware], times, geometry)[..., :3]
        world, crashed[b] = expert_drive(snap.ego_track[b, -1], snap.ego_size[b], int(cases.command[b]), agents,
                                         poses.reshape(len(agents), n, 3), road, expert, obs_cfg.dt)
        plans[b] = world_to_ego(world[stride - 1::stride], snap.ego_track[b, -1, :3])
    return np.repeat(plans[:, None], 1 + cfg.num_samples, axis=1), crashed
