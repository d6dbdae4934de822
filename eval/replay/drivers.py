"""The logged driver as a closed-loop driver: the reference rows of a replay.

- ``LogDriver`` (``log``): the ego replays its own logged track exactly; it is the reference
  the score's progress ratio is measured against (nuPlan compares with the expert's log).
- ``LoggedPlanDriver`` (``log-tracked``): at every replan it hands the tracker the logged future
  (6 s of logged waypoints in the ego frame), so the ego goes through the same tracker and bicycle
  as every planner; how far it stays from the log measures the tracker, not a planner.

Both drive a ``ReplayWorld`` only (a highway-env world has no log to replay).
"""

from __future__ import annotations

from drivebet.observation import ObservationConfig
from eval.closed_loop.config import TrackerConfig
from eval.closed_loop.drivers import Decision, TrackingDriver
from eval.closed_loop.frames import world_to_ego
from eval.closed_loop.world import EgoTrack
from eval.replay.world import ReplayWorld

LOG = "log"
LOG_TRACKED = "log-tracked"


class LogDriver:
    """The logged driver itself: the ego's logged track, replayed exactly."""

    name = LOG
    tracks_plans = False

    def __init__(self, obs_cfg: ObservationConfig | None = None) -> None:
        self.obs_cfg = obs_cfg or ObservationConfig()

    def install(self, world: ReplayWorld, tracker: TrackerConfig, expert_seed: int) -> None:
        """Make the world's ego replay its logged track."""
        world.replay_log()

    def decide(self, world: ReplayWorld, track: EgoTrack, replan: int, seed: int) -> Decision:
        """The log drives: no plan to hand over."""
        return Decision(trajectory=None)


class LoggedPlanDriver(TrackingDriver):
    """Plans the logged future: the logged ego's next ``future_s`` of waypoints, in the ego frame now."""

    name = LOG_TRACKED

    def __init__(self, obs_cfg: ObservationConfig | None = None) -> None:
        super().__init__(obs_cfg or ObservationConfig())

    def decide(self, world: ReplayWorld, track: EgoTrack, replan: int, seed: int) -> Decision:
        """(T, 3) the logged waypoints at the plan's times, in the ego frame of the ego's pose now."""
        return Decision(trajectory=world_to_ego(world.logged_future(self.times), world.ego_state()[:3]))
