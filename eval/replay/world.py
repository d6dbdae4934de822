"""Log replay behind the closed loop's ``World`` interface (nuPlan's CLS-NR / CLS-R on any scene log).

Episode i of a ``ReplaySource`` is the i-th (scene, ego agent, anchor frame) of its logs: the ego
starts at that logged vehicle's state at the anchor, its 10 Hz logged past fills the harness's
ego track (``history``), and from then on it is driven by the planner through the same tracker
(``eval.closed_loop.tracker.control``) and the same kinematic bicycle (``eval.replay.kinematics``)
as in the highway-env closed loop. The other agents

- ``non-reactive``: replay their logged boxes exactly, frame by frame (they appear and disappear
  as in the log);
- ``reactive``: follow their logged paths with IDM that sees the ego and the other agents ahead
  (``eval.replay.idm``; with ``idm.yield_lane_changes``, off by default, they also yield before a
  logged lane change that the target lane leaves no safe gap for - the road's lanes tell the change).

Collisions: the ego's oriented box against every agent's at each 10 Hz step
(``eval.metrics.collision.boxes_overlap``, strict overlap). The episode ends after
``horizon_s`` (the world's ``duration_s``), at the first collision, or when the log ends (the
scene's last frame or the end of the ego's logged track: ``step`` returns True).

Which (scene, ego, anchor) episodes a log gives: ``eval.replay.episodes``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from data_tools.highway.env import SIM_DT
from data_tools.highway.expert import ExpertConfig
from data_tools.highway.record import episode_seeds
from drivebet.errors import ConfigError
from drivebet.scenelog import Road
from eval.closed_loop.config import TrackerConfig
from eval.closed_loop.frames import world_to_ego
from eval.closed_loop.tracker import Reference, control
from eval.metrics.collision import boxes_overlap
from eval.replay.episodes import EpisodeKey, ReplayConfig, Scene, check_mode, load_scene
from eval.replay.idm import IDMAgents, IDMConfig
from eval.replay.kinematics import bicycle_step

_BOX = [0, 1, 2, 4, 5, 6, 7]   # DenseScene state columns -> World.agents columns (x, y, yaw, vx, vy, length, width)


class ReplayWorld:
    """One replayed episode behind the ``World`` interface (see the module docstring).

    ``scene`` is the scene, ``ego`` the agent id driven by the planner from ``frame``; the episode
    lasts ``horizon_s`` at most.
    """

    def __init__(self, scene: Scene, ego: int, frame: int, mode: str, horizon_s: float, idm: IDMConfig) -> None:
        self.scene = scene
        self.mode = check_mode(mode)
        self.road: Road = scene.meta.road
        self.geometry = scene.geometry
        dense = scene.dense
        self.ego_col = int(dense.columns_of([ego])[0])
        usable = scene.usable(self.ego_col)
        after = np.flatnonzero(~usable[frame:])
        self.log_end = frame + (int(after[0]) - 1 if len(after) else len(usable) - 1 - frame)  # last usable frame
        self.anchor = frame
        self.frame = frame
        self.duration_s = round(min(horizon_s, (self.log_end - frame) * SIM_DT), 6)
        row = dense.state[frame, self.ego_col]
        self._state = row[[0, 1, 2, 3]].astype(np.float64)
        self._size = row[[6, 7]].astype(np.float64)
        self._others = np.flatnonzero(np.arange(len(dense.agent_ids)) != self.ego_col)
        self._types = dense.agent_type[np.argmax(dense.valid, axis=0), np.arange(len(dense.agent_ids))]
        self._idm = None
        if mode == "reactive":
            exclude = np.zeros(len(dense.agent_ids), dtype=bool)
            exclude[self.ego_col] = True
            self._idm = IDMAgents(dense.state, dense.valid, frame, idm, exclude, self.geometry)
        self._driving: str | None = None            # "tracker" | "log", set by the driver's install
        self._tracker: TrackerConfig | None = None
        self._reference: Reference | None = None
        self._elapsed = 0.0                          # s since the reference's anchor
        self._accel = self._logged_accel(frame)      # the last acceleration command (jerk limit): the log's now
        self._crashed = False
        self._partner: np.ndarray | None = None

    def _logged_accel(self, frame: int) -> float:
        """The logged ego's acceleration into ``frame`` (m/s^2; 0 where the frame before is not usable): the tracker's
        jerk limit starts from it, as the highway-env ego's starts from its spawn at constant speed."""
        if frame == 0 or not self.scene.usable(self.ego_col)[frame - 1]:
            return 0.0
        speed = self.scene.dense.state[frame - 1:frame + 1, self.ego_col, 3].astype(np.float64)
        return float(speed[1] - speed[0]) / SIM_DT

    @property
    def time(self) -> float:
        """s since the anchor."""
        return round((self.frame - self.anchor) * SIM_DT, 9)

    @property
    def crashed(self) -> bool:
        """True once the ego's box overlapped an agent's."""
        return self._crashed

    def ego_state(self) -> np.ndarray:
        """(4,) world x, y, yaw (wrapped to (-pi, pi]), speed of the ego."""
        x, y, yaw, v = self._state
        return np.array([x, y, np.arctan2(np.sin(yaw), np.cos(yaw)), v], dtype=np.float64)

    def ego_size(self) -> np.ndarray:
        """(2,) the logged ego's length, width, m."""
        return self._size.copy()

    def history(self, n: int) -> np.ndarray:
        """(k, 4) the logged ego's x, y, yaw, speed at the ``k <= n`` frames before the anchor it was
        logged without a gap, oldest first (the harness pushes them into its ego track first)."""
        usable = self.scene.usable(self.ego_col)[max(0, self.anchor - n):self.anchor]
        gap = np.flatnonzero(~usable)
        first = self.anchor - len(usable) + (int(gap[-1]) + 1 if len(gap) else 0)
        return self.scene.dense.state[first:self.anchor, self.ego_col, :4].astype(np.float64)

    def agent_columns(self) -> np.ndarray:
        """(N,) the scene's dense column of every ``agents`` row now, in the same order (the video's agent ids)."""
        present = self.scene.dense.valid[self.frame] if self._idm is None else self._idm.active
        return self._others[present[self._others]]

    def agents(self) -> tuple[np.ndarray, np.ndarray]:
        """Other agents now: ((N, 7) x, y, yaw, vx, vy, length, width world frame, (N,) int8 type)."""
        cols = self.agent_columns()
        if self._idm is None:
            return self.scene.dense.state[self.frame, cols][:, _BOX], self.scene.dense.agent_type[self.frame, cols]
        boxes, _ = self._idm.boxes()
        return boxes[cols], self._types[cols]

    def lane_plan(self, distances: np.ndarray) -> np.ndarray:
        """(T, 3) ego-frame plan ``distances`` (T,) m along the centre of the ego's current lane of the
        log's road from the ego's projection on it (``RoadGeometry.project`` then ``along``)."""
        pose = self.ego_state()[:3]
        p = self.geometry.project(pose[None, :2], pose[None, 2])
        d = np.asarray(distances, dtype=np.float64)
        a = self.geometry.along(np.repeat(p["lane"], len(d)), p["s"][0] + d)
        return world_to_ego(np.column_stack([a["xy"], a["heading"]]), pose)

    def install_tracker(self, tracker: TrackerConfig) -> None:
        """The planner drives the ego through the tracker from now on (no plan yet: it coasts)."""
        self._driving, self._tracker = "tracker", tracker

    def install_expert(self, cfg: ExpertConfig, rng: np.random.Generator) -> None:
        """A scene log has no rule-based expert: ConfigError (its reference is the logged driver, ``log``)."""
        raise ConfigError("replay: a scene log has no rule-based expert to drive the ego; the logged driver "
                          "(the 'log' row) is the reference")

    def expert_rollout(self, cfg: ExpertConfig, seed: int, since_change_s: float, times: np.ndarray) -> np.ndarray:
        """No rule-based expert in a log: ConfigError (``log-tracked`` hands the tracker the logged future)."""
        raise ConfigError("replay: a scene log has no rule-based expert for expert-tracked; the 'log-tracked' row "
                          "is the logged driver through the tracker")

    def replay_log(self) -> None:
        """The ego replays its own logged track exactly (the ``log`` reference)."""
        self._driving = "log"

    def start(self) -> None:
        """Nothing is scripted in a replay: the log is the script."""

    def follow(self, reference: Reference) -> None:
        """Track ``reference`` (world frame) from now on; its anchor is now."""
        self._reference, self._elapsed = reference, 0.0

    def logged_future(self, times: np.ndarray) -> np.ndarray:
        """(T, 3) world x, y, yaw of the logged ego ``times`` (T,) s after now; past the end of its
        usable track, its last logged pose moved on at its last speed."""
        dense = self.scene.dense
        k = self.frame + np.round(np.asarray(times, dtype=np.float64) / SIM_DT).astype(np.int64)
        f = np.minimum(k, self.log_end)
        pose = dense.state[f, self.ego_col, :3].astype(np.float64)
        last = dense.state[self.log_end, self.ego_col]
        extra = (k - f) * SIM_DT * last[3]
        pose[:, 0] += extra * np.cos(last[2])
        pose[:, 1] += extra * np.sin(last[2])
        return pose

    def _ego_box(self) -> np.ndarray:
        """(7,) the ego as an agents row."""
        x, y, yaw, v = self._state
        return np.array([x, y, yaw, v * np.cos(yaw), v * np.sin(yaw), *self._size])

    def step(self) -> bool:
        """One SIM_DT step: every agent and the ego choose their controls from now, then all move; the
        ego's box is checked against the agents'. True once the log ends (its scene or the ego's track)."""
        if self._idm is not None:
            accel = self._idm.accelerations(self._ego_box()[None], self._state[3:4])
        if self._driving == "log":
            self._state = self.scene.dense.state[self.frame + 1, self.ego_col, :4].astype(np.float64)
        elif self._driving == "tracker":
            steering = accel_cmd = 0.0
            if self._reference is not None:
                pose = self.ego_state()[:3]
                steering, accel_cmd = control(self._reference, pose, float(self._state[3]), self._elapsed,
                                              float(self._size[0]), self._tracker, self._accel, SIM_DT)
                self._accel = accel_cmd
            self._state = bicycle_step(self._state, steering, accel_cmd, float(self._size[0]), SIM_DT)
            self._elapsed += SIM_DT
        else:
            raise ConfigError("replay: the driver installed no ego (install_tracker or replay_log)")
        if self._idm is not None:
            self._idm.step(accel, SIM_DT)
        self.frame += 1
        self._check_collision()
        return self.frame >= self.log_end

    def _check_collision(self) -> None:
        """Latch ``crashed`` (and the box hit, the nearest overlapping one) at the first overlap."""
        if self._crashed:
            return
        boxes, _ = self.agents()
        if not len(boxes):
            return
        ego = self._ego_box()
        hit = boxes_overlap(np.repeat(ego[None, [0, 1, 2, 5, 6]], len(boxes), axis=0), boxes[:, [0, 1, 2, 5, 6]])
        if hit.any():
            near = np.flatnonzero(hit)
            d = np.hypot(boxes[near, 0] - ego[0], boxes[near, 1] - ego[1])
            self._crashed, self._partner = True, boxes[near[int(np.argmin(d))]].copy()

    def leader_ttc(self) -> float:
        """Time-to-collision (s) to the nearest agent ahead in the ego's lane at constant speeds.

        Lanes by ``RoadGeometry.lane_of`` (the agent on the ego's lane or on its successor); gap =
        distance along the lane between the centres minus half of both lengths (0 when they
        already overlap along it); inf with no such agent or no closing speed.
        """
        boxes, _ = self.agents()
        if not len(boxes):
            return float("inf")
        geom = self.geometry
        ego = self.ego_state()
        e = geom.lane_of(ego[None, :2], ego[None, 2])
        a = geom.lane_of(boxes[:, :2], boxes[:, 2])
        lane, s = int(e["lane"][0]), float(e["s"][0])
        ahead = np.where(a["lane"] == lane, a["s"] - s, np.inf)
        succ = int(geom.successor[lane])
        if succ >= 0:
            ahead = np.where(a["lane"] == succ, a["s"] + geom.lane_len[lane] - s, ahead)
        ahead = np.where(ahead > 0, ahead, np.inf)
        i = int(np.argmin(ahead))
        if not np.isfinite(ahead[i]):
            return float("inf")
        gap = ahead[i] - 0.5 * (self._size[0] + boxes[i, 5])
        if gap <= 0.0:
            return 0.0
        closing = (ego[3] * np.cos(ego[2] - e["heading"][0])
                   - np.hypot(boxes[i, 3], boxes[i, 4]) * np.cos(boxes[i, 2] - a["heading"][i]))
        return float(gap / closing) if closing > 1e-9 else float("inf")   # float noise of equal speeds: not closing

    def crash_partner(self) -> np.ndarray | None:
        """(7,) box (as ``agents`` rows) of the agent the ego hit first, None before any collision."""
        return None if self._partner is None else self._partner.copy()

    def events_log(self) -> list[dict[str, Any]]:
        """A replay scripts no events."""
        return []

    def close(self) -> None:
        """Nothing to release."""


@dataclass(frozen=True, eq=False)
class ReplaySource:
    """The replay episodes ``episodes`` (``replay_episodes``) in ``mode`` behind the ``WorldSource``
    interface; ``name`` labels the reports."""

    episodes: tuple[EpisodeKey, ...]
    mode: str
    cfg: ReplayConfig = field(default_factory=ReplayConfig)
    name: str = "replay"

    def __post_init__(self) -> None:
        check_mode(self.mode)

    def make(self, run_seed: int, episode: int, render: bool = False) -> tuple[ReplayWorld, int, int]:
        """(world, episode seed, expert seed) of episode ``episode`` (seeds as ``episode_seeds``). ``render``
        changes nothing: a replay's frames are drawn from the world's state (``eval.replay.render``)."""
        if not 0 <= episode < len(self.episodes):
            raise ConfigError(f"replay: episode {episode} asked, the selection holds {len(self.episodes)}")
        key = self.episodes[episode]
        world = ReplayWorld(load_scene(key.log, key.scene_id), key.ego, key.frame, self.mode,
                            self.cfg.horizon_s, self.cfg.idm)
        env_seed, expert_seed = episode_seeds(run_seed, episode)
        return world, env_seed, expert_seed

