"""The closed-loop episode loop: make the world, replan at ``replan_hz``, track every step, log.

One episode of one driver on one seed, in any ``World`` (``eval.closed_loop.world``):

1. The ``WorldSource`` makes episode i's world (for highway-env: the env reset with
   ``data_tools.highway.record.episode_seeds`` of (run seed, i), so closed-loop episode i of
   ``--seed s`` starts from the same traffic as recorded scene i of ``record-highway --seed s``);
   the driver installs its ego, then the world's scripted events start.
2. Every ``SIM_HZ / replan_hz`` steps the driver decides from the world (the ego's 10 Hz
   track in a ring buffer and the other agents, world frame); a plan with NaN/inf or no
   waypoint is replaced by braking in lane, and counted.
3. Every step the world moves (every agent acts, then moves) and the ego's state and
   time-to-collision to its leader are logged.

The episode ends at the duration, at a crash, or at the world's own termination (end of a
merge, end of a replayed log). Per-episode figures are computed from the ``EpisodeLog`` by
``metrics``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from data_tools.highway.env import SIM_DT, SIM_HZ
from drivebet.errors import ConfigError
from drivebet.scenelog import Road
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import Decision
from eval.closed_loop.frames import ego_to_world
from eval.closed_loop.lane_plan import distances_at
from eval.closed_loop.select import rollout_constant_velocity
from eval.closed_loop.tracker import reference_from_plan
from eval.closed_loop.world import EgoTrack, HighwaySource, World, WorldSource


@dataclass
class EpisodeLog:
    """What one episode recorded, one row per simulation step (t = 0 is the state after reset).

    t (F,) s; state (F, 4) world x, y, yaw, speed of the ego; ttc (F,) s to the leader in the
    ego's lane (inf when none or not closing); crashed / crash_time (s, NaN if none);
    replans and fallbacks counted; plan_s / sim_s / wall_s wall-clock seconds spent deciding
    (observation, planner, selection), simulating the world, and in the whole loop (logging
    included); end: "duration" | "crash" | "terminated"; env_id: the world source's name;
    partner: (7,) box (x, y, yaw, vx, vy, length, width) of the agent hit, None without a crash;
    ego_size: (2,) the ego's length and width, m (None: unknown; the side rule of ``collision_at_fault`` then off);
    events: what the world's scripted events did.
    """

    driver: str
    env_id: str
    episode: int
    env_seed: int
    t: np.ndarray
    state: np.ndarray
    ttc: np.ndarray
    crashed: bool
    crash_time: float
    replans: int
    fallbacks: int
    plan_s: float
    sim_s: float
    wall_s: float
    end: str
    road: Road | None = field(repr=False, default=None)
    partner: np.ndarray | None = None
    events: list[dict] = field(default_factory=list)
    ego_size: np.ndarray | None = None


def is_usable(plan: np.ndarray | None) -> bool:
    """A plan can be tracked: (T, 3) with at least one waypoint and every value finite."""
    return (plan is not None and plan.ndim == 2 and plan.shape[0] > 0 and plan.shape[1] == 3
            and bool(np.isfinite(plan).all()))


def episode_duration(world: World, cfg: ClosedLoopConfig) -> float:
    """Episode length, s: the config's, else the world's own (highway-env's ``duration``)."""
    return cfg.duration_s if cfg.duration_s is not None else world.duration_s


def source_of(source: str | WorldSource, cfg: ClosedLoopConfig) -> WorldSource:
    """A world source; a highway-env id stands for its stock traffic with ``cfg.env``'s overrides."""
    if isinstance(source, str):
        return HighwaySource(source, cfg.env.for_env(source), default_duration_s=cfg.default_duration_s)
    return source


def fallback_plan(world: World, times: np.ndarray, decel: float) -> np.ndarray:
    """(T, 3) ego-frame plan braking at ``decel`` m/s^2 along the centre of the ego's current lane."""
    return world.lane_plan(distances_at(times, world.ego_state()[3], decel))


# on_step(world, decision, anchor, plan): after every simulation step; ``anchor`` (3,) is the world
# pose the executed ``plan`` (T, 3, ego frame; the fallback when it replaced the decision) was made at.
OnStep = Callable[[World, Decision, np.ndarray | None, np.ndarray | None], None]


def log_stride(obs_cfg) -> int:
    """Simulation steps per observation step (``obs_cfg.dt``); ConfigError unless a whole number."""
    stride = round(obs_cfg.dt * SIM_HZ)
    if stride < 1 or abs(obs_cfg.dt * SIM_HZ - stride) > 1e-6:
        raise ConfigError(f"observation.dt: {obs_cfg.dt} s is not a multiple of the simulation step {SIM_DT} s")
    return stride


def start_track(world: World, obs_cfg, stride: int, steady_past: bool = False) -> EgoTrack:
    """The ego track at the start: the world's logged past (a replay's; none in highway-env) every
    ``stride`` steps, then the ego's state now. With ``steady_past`` the poses before the oldest one (all of
    them in highway-env, which spawns the ego at its speed in a lane) are that state driven back at its speed
    and heading instead of masked: the past of a car that drove steadily into the episode."""
    track = EgoTrack(obs_cfg.track_len)
    past = world.history((obs_cfg.track_len - 1) * stride)      # oldest first
    kept = past[::-1][stride - 1::stride][::-1]
    if steady_past:
        x, y, yaw, speed = (kept[0] if len(kept) else world.ego_state())[:4]
        back = np.arange(obs_cfg.track_len - 1 - len(kept), 0, -1) * stride * SIM_DT      # s before that state
        row = np.array([[x, y, yaw, speed * np.cos(yaw), speed * np.sin(yaw), 0.0, 0.0]])
        steady = rollout_constant_velocity(row, -back)[0, :, :3]                          # x, y, yaw
        kept = np.concatenate([np.column_stack([steady, np.full(len(back), speed)]), kept])
    for past_state in kept:
        track.push(past_state)
    track.push(world.ego_state())
    return track


def execute(world: World, decision: Decision, state: np.ndarray, times: np.ndarray, cfg: ClosedLoopConfig,
            future_dt: float) -> tuple[np.ndarray, bool]:
    """Hand a decision's plan (T, 3, ego frame at ``state``) to the world's tracker, braking in lane instead
    when it is unusable; (the plan executed, whether it was the fallback)."""
    plan = decision.trajectory
    fallback = not is_usable(plan)
    if fallback:
        plan = fallback_plan(world, times, cfg.fallback.decel)
    anchor = state[:3]
    world.follow(reference_from_plan(ego_to_world(plan, anchor), anchor, state[3], future_dt))
    return plan, fallback


def run_episode(driver, source: str | WorldSource, run_seed: int, episode: int, cfg: ClosedLoopConfig,
                render: bool = False, on_step: OnStep | None = None) -> EpisodeLog:
    """Drive episode ``episode`` of run seed ``run_seed`` of ``source`` (a WorldSource, or a highway-env
    id: its stock traffic) with ``driver`` (its ``obs_cfg`` sets the ego track's length and the plan's
    waypoint times).

    ``on_step`` (see ``OnStep``) lets the video writer draw the plan being tracked.
    """
    obs_cfg = driver.obs_cfg
    stride = log_stride(obs_cfg)
    source = source_of(source, cfg)
    world, env_seed, expert_seed = source.make(run_seed, episode, render=render)
    driver.install(world, cfg.tracker, expert_seed)
    world.start()
    track = start_track(world, obs_cfg, stride, cfg.steady_past)
    times = np.arange(1, obs_cfg.future_steps + 1) / obs_cfg.future_hz
    state = world.ego_state()
    states, ttcs = [state], [world.leader_ttc()]
    decision, anchor, plan = Decision(trajectory=None), None, None
    replans = fallbacks = 0
    plan_s = sim_s = 0.0
    end, crash_time = "duration", float("nan")
    start = time.perf_counter()
    for step in range(round(episode_duration(world, cfg) * SIM_HZ)):
        if step % cfg.steps_per_replan == 0:
            tic = time.perf_counter()
            decision = driver.decide(world, track, replans, env_seed)
            if driver.tracks_plans and not decision.keep:
                plan, fell_back = execute(world, decision, state, times, cfg, 1.0 / obs_cfg.future_hz)
                anchor, fallbacks = state[:3], fallbacks + fell_back
            replans += 1
            plan_s += time.perf_counter() - tic
        tic = time.perf_counter()
        terminated = world.step()
        sim_s += time.perf_counter() - tic
        state = world.ego_state()
        if (step + 1) % stride == 0:
            track.push(state)
        states.append(state)
        ttcs.append(world.leader_ttc())
        if on_step is not None:
            on_step(world, decision, anchor, plan)
        if world.crashed or terminated:
            end, crash_time = ("crash", round((step + 1) * SIM_DT, 6)) if world.crashed else ("terminated", crash_time)
            break
    wall_s = time.perf_counter() - start
    partner, events, ego_size = world.crash_partner(), world.events_log(), np.asarray(world.ego_size(), np.float64)
    world.close()
    states_arr = np.array(states)
    return EpisodeLog(driver=driver.name, env_id=source.name, episode=episode, env_seed=env_seed,
                      t=np.round(np.arange(len(states_arr)) * SIM_DT, 6), state=states_arr, ttc=np.array(ttcs),
                      crashed=world.crashed, crash_time=crash_time, replans=replans, fallbacks=fallbacks,
                      plan_s=plan_s, sim_s=sim_s, wall_s=wall_s, end=end, road=world.road,
                      partner=partner, events=events, ego_size=ego_size)
