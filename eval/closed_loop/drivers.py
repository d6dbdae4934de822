"""The drivers the harness compares: the IDM/MOBIL expert, constant velocity and learned planners.

A driver installs its ego into a freshly made ``World`` (``install``) and, every
replanning step, returns a ``Decision`` (``decide``): a plan of T waypoints in the ego
frame that the harness hands to the plan-tracking ego. The expert drives itself and
returns no plan; the others all go through the same tracker, so their figures compare
controllers on equal terms.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from data_tools.highway.expert import ExpertConfig
from drivebet.model.config import FREE_COMMAND
from drivebet.model.registry import MODEL_KINDS
from drivebet.observation import ObservationConfig, build_observation
from drivebet.planner import planner_commands
from eval.closed_loop.config import PlannerConfig, SelectConfig, TrackerConfig
from eval.closed_loop.ensemble import blend_with_previous
from eval.closed_loop.frames import ego_to_world, world_to_ego
from eval.closed_loop.lane_plan import distances_at
from eval.closed_loop.route import DrawnCommands, LaneCommitment, RouteConfig, free_command, route_command
from eval.closed_loop.select import (
    brake_along,
    check_times,
    choose,
    consistency_deviation,
    propose,
    rollout_constant_velocity,
    rollout_lane_aware,
    score_proposals,
)
from eval.closed_loop.world import EgoTrack, World, snapshot

DRIVERS = ("expert", "cv", *MODEL_KINDS)  # the references, then every learned model kind


@dataclass
class Decision:
    """One replanning step's output.

    trajectory: (T, 3) ego-frame x, y, yaw to execute, or None when the driver drives itself;
    proposals: (C, T, 3) the candidates under sample-and-select (else None): the K sampled
    plans, then (with ``select.brake_decel`` > 0) the same K paths driven braking;
    chosen: index of the executed proposal.
    """

    trajectory: np.ndarray | None
    proposals: np.ndarray | None = None
    chosen: int = 0
    keep: bool = False      # go on tracking the plan handed over at an earlier replan (planner.execute_s)


def plan_seed(episode_seed: int, replan: int) -> int:
    """The sampling seed of one replanning step: a deterministic function of (episode seed, step)."""
    return int(np.random.SeedSequence([episode_seed, replan]).generate_state(1)[0])


class ExpertDriver:
    """The IDM/MOBIL expert of the recorder (``data_tools.highway.expert``), its parameters seeded per episode."""

    name = "expert"
    tracks_plans = False

    def __init__(self, cfg: ExpertConfig, obs_cfg: ObservationConfig) -> None:
        self.cfg = cfg
        self.obs_cfg = obs_cfg

    def install(self, world: World, tracker: TrackerConfig, expert_seed: int) -> None:
        """Let the world's expert drive the ego, its parameters drawn from ``expert_seed``."""
        world.install_expert(self.cfg, np.random.default_rng(expert_seed))

    def decide(self, world: World, track: EgoTrack, replan: int, seed: int) -> Decision:
        """The expert plans inside its own vehicle: no plan to hand over."""
        return Decision(trajectory=None)


class TrackingDriver:
    """Base of the drivers whose plans the plan-tracking ego executes."""

    tracks_plans = True

    def __init__(self, obs_cfg: ObservationConfig) -> None:
        self.obs_cfg = obs_cfg
        self.times = np.arange(1, obs_cfg.future_steps + 1) / obs_cfg.future_hz   # (T,) s after the anchor

    def install(self, world: World, tracker: TrackerConfig, expert_seed: int) -> None:
        """Make the world's ego a plan-tracking vehicle in the same state."""
        world.install_tracker(tracker)


class ConstantVelocityDriver(TrackingDriver):
    """Holds its lane at its current speed: a plan along the current lane's centre at constant speed."""

    name = "cv"

    def decide(self, world: World, track: EgoTrack, replan: int, seed: int) -> Decision:
        """A plan along the current lane at the current speed."""
        return Decision(trajectory=world.lane_plan(distances_at(self.times, world.ego_state()[3])))


class TrackedExpertDriver(TrackingDriver):
    """The expert driven through the tracker, as every planner is: at each replan its plan is its own
    rollout (``World.expert_rollout``: the recorder's expert, parameters from the episode's expert seed,
    driving a copy of the world for the plan's horizon), so its comfort and progress compare with the
    planners' on equal terms. Lane changes of the ego (by ``RoadGeometry``) restart the expert's
    minimum interval between changes."""

    name = "expert-tracked"

    def __init__(self, cfg: ExpertConfig, obs_cfg: ObservationConfig) -> None:
        super().__init__(obs_cfg)
        self.cfg = cfg

    def install(self, world: World, tracker: TrackerConfig, expert_seed: int) -> None:
        """A plan-tracking ego; the expert's parameters come from ``expert_seed`` at every replan."""
        super().install(world, tracker, expert_seed)
        self.expert_seed = expert_seed
        self._lane: int | None = None
        self._changed_at = -np.inf

    def decide(self, world: World, track: EgoTrack, replan: int, seed: int) -> Decision:
        """The expert's rollout from now, in the ego frame."""
        state = world.ego_state()
        lane = int(world.geometry.project(state[None, :2], state[None, 2])["lane_id"][0])
        if self._lane is not None and lane != self._lane:
            self._changed_at = world.time
        self._lane = lane
        since = min(world.time - self._changed_at, self.cfg.min_interval_s)
        poses = world.expert_rollout(self.cfg, self.expert_seed, since, self.times)
        return Decision(trajectory=world_to_ego(poses, state[:3]))


class PlannerDriver(TrackingDriver):
    """A learned planner (``Planner.load(run).plan``) on observations from the shared builder.

    With ``select_k`` > 0, K plans are sampled in one pass, each also driven braking, and the
    best candidate by ``eval.closed_loop.select`` is executed (headway-checked, and scored for
    consistency with the plan chosen at the previous replan, which the driver keeps);
    otherwise one plan (greedy by default).

    A command-conditioned run (one whose commands hold "free") is told "free" at every replan: the planner
    decides its lane changes, as a run without a command does. The observation builder's own command is 0
    (keep: it has no future to derive one from), which would forbid every lane change; a run with only the 3
    hindsight commands still gets it, as before. With ``route`` (``--planner NAME+route``) the command comes
    from the route at every replan instead (``eval.closed_loop.route``: left / right where the route changes
    lanes, or drawn ones with ``route.draw_rate``, else that free or keep). With ``planner.commit_s`` a run
    told free, left and right (not under select) has its own lane changes held where that command is free
    (``eval.closed_loop.route.LaneCommitment``).
    """

    def __init__(self, planner, obs_cfg: ObservationConfig, planner_cfg: PlannerConfig,
                 select_cfg: SelectConfig, select_k: int = 0, route: RouteConfig | None = None,
                 label: str | None = None) -> None:
        super().__init__(obs_cfg)
        self.planner = planner
        self.name = (planner.name + (f"+select{select_k}" if select_k > 0 else "")
                     + ("+route" if route is not None else ""))
        self.planner_cfg = planner_cfg
        self.select_cfg = select_cfg
        self.select_k = int(select_k)
        # the plan executed at the previous replan: world frame (T, 3), its anchor pose (3,) and when
        # it was made (s since reset); and the primary code chosen then (hysteresis)
        self._previous: tuple[np.ndarray, np.ndarray, float] | None = None
        self._code: int | None = None
        self._planned_at = 0.0      # s since reset of the last plan of its own (planner.execute_s)
        commands = planner_commands(planner)
        self.command = np.array([FREE_COMMAND]) if "free" in commands else None   # (class docstring)
        self.route = route
        # what the route's free is for this run (a ConfigError naming the planner when it reads no command)
        self._free = None if route is None else free_command(planner, label or self.name)
        self.draws: DrawnCommands | None = None   # this episode's drawn commands (route.draw_rate > 0)
        # planner.commit_s: only a run told free, left and right holds its lane changes
        holds = planner_cfg.commit_s > 0 and LaneCommitment.fits(commands) and select_k <= 0
        self.commit = LaneCommitment(planner_cfg.commit_s) if holds else None
        self.name += f"+commit{planner_cfg.commit_s:g}" if holds else ""

    def decide(self, world: World, track: EgoTrack, replan: int, seed: int) -> Decision:
        """Observation from the world -> the planner's plan (or the best of K sampled ones).

        ``replan`` counts the episode's replanning steps and ``seed`` is the episode's env seed:
        together they seed the sampling, so an episode repeats exactly.
        """
        snap = snapshot(world, track)
        if replan == 0 and self.route is not None and self.route.draw_rate > 0:
            self.draws = DrawnCommands(self.route, seed)
        if replan == 0 and self.commit is not None:
            self.commit.side = None
        told = self.command_now(world)
        obs = build_observation(snap, world.geometry, self.obs_cfg, told)
        sample_seed = plan_seed(seed, replan)
        pose = snap.ego_track[0, -1, :3]
        if self.select_k <= 0:
            now = world.time
            if replan > 0 and now - self._planned_at < self.planner_cfg.execute_s - 1e-6:
                return Decision(trajectory=None, keep=True)
            self._planned_at = now
            plan = self._own_plan(obs, pose, replan, sample_seed, now)
            if self.commit is not None:        # a run that holds reads free: told is never None
                self.commit.planned(world, ego_to_world(plan, pose), pose, int(told[0]))
            return Decision(trajectory=plan)
        plans, probs = propose(self.planner, obs, self.select_k, self.select_cfg, sample_seed)
        agents = snap.agents[0]
        sc = self.select_cfg
        finite = np.isfinite(plans).all(axis=(1, 2))
        if sc.brake_decel > 0:
            # each sampled path also driven braking: a way out when every sampled speed profile is unsafe
            braked = brake_along(np.where(finite[:, None, None], plans, 0.0), float(world.ego_state()[3]),
                                 self.times, sc.brake_decel)
            plans = np.concatenate([plans, np.where(finite[:, None, None], braked, np.nan)])
            probs = None if probs is None else np.concatenate([probs, probs])
        near = np.hypot(agents[:, 0] - pose[0], agents[:, 1] - pose[1]) <= sc.agent_range
        times = check_times(self.times, sc.substeps)
        # Safe only if safe under both predictions of the others (see eval.closed_loop.select).
        boxes = np.concatenate([rollout_constant_velocity(agents[near], times),
                                rollout_lane_aware(agents[near], times, world.geometry)])
        # Non-finite plans cannot be scored; they rank last (the harness would brake on them anyway).
        finite = np.isfinite(plans).all(axis=(1, 2))
        scored = np.where(finite[:, None, None], plans, 0.0)
        scores = score_proposals(scored, pose, snap.ego_size[0], boxes, world.geometry, sc.substeps,
                                 (sc.margin_length, sc.margin_width), sc.headway_s, float(self.times[0]))
        scores.safe_fraction = np.where(finite, scores.safe_fraction, -1.0)
        now = world.time
        if replan == 0:
            self._previous = None
        previous, shift = (None, 0.0) if self._previous is None else (self._previous[0], now - self._previous[2])
        scores.deviation = consistency_deviation(scored, previous, pose, self.times, shift)
        best = choose(scores, probs, sc.progress_tolerance, sc.consistency_weight, sc.lane_change_cost)
        self._previous = (ego_to_world(plans[best], pose), pose.copy(), now)
        return Decision(trajectory=plans[best], proposals=plans, chosen=best)

    def command_now(self, world: World) -> np.ndarray | None:
        """(1,) int64 the command handed to the planner now: the route's (``route_command``, free as the run
        takes it) with a route, else the fixed one (None: the observation builder's keep)."""
        if self.route is None:
            command = self.command
        else:
            told = route_command(world, self.route, float(self.times[-1]), self.draws)
            command = np.array([self._free if told == FREE_COMMAND else told])
        if self.commit is None or command is None:
            return command
        return np.array([self.commit.command(world, int(command[0]))])

    def _own_plan(self, obs: dict[str, np.ndarray], pose: np.ndarray, replan: int, seed: int,
                  now: float) -> np.ndarray:
        """The planner's single plan (T, 3, ego frame) with its own temporal consistency:
        ``planner.hysteresis`` favours the primary code of the last replan, ``planner.ensemble``
        blends the plan with the overlapping rest of the last one (``eval.closed_loop.ensemble``);
        ``planner.execute_s`` (in ``decide``) executes that much of each plan before planning again."""
        pc = self.planner_cfg
        if replan == 0:
            self._previous, self._code = None, None
        extra = {}
        if pc.hysteresis > 0 and self._code is not None:
            extra["primary_bias"] = np.zeros((1, self.planner.cfg.rvq.codebook_size))
            extra["primary_bias"][0, self._code] = pc.hysteresis
        plan = self.planner.plan(obs, num_samples=1, greedy=pc.greedy, temperature=pc.temperature,
                                 top_k=pc.top_k, seed=seed, **extra)
        if plan.codes is not None:
            self._code = int(plan.codes[0, 0, 0])
        traj = np.asarray(plan.trajectories[0, 0], dtype=np.float64)
        if pc.ensemble <= 0:
            return traj
        world = ego_to_world(traj, pose)
        if self._previous is not None:
            prev, prev_pose, prev_t = self._previous
            world = blend_with_previous(world, self.times, prev, prev_pose, now - prev_t, pc.ensemble)
        self._previous = (world, pose.copy(), now)
        return world_to_ego(world, pose)
