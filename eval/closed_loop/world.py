"""The live highway-env scene in the world frame: the ego's 10 Hz track and world snapshots.

Boxes come from ``data_tools.highway.convert.vehicle_rows`` — the same conversion the
recorder applies — so a snapshot built here holds exactly what a scene log of the same
state would hold, and ``build_observation`` sees the same numbers online and offline.
"""

from __future__ import annotations

import numpy as np

from data_tools.highway.convert import lane_keys, road_from_env, vehicle_rows
from drivebet.observation import WorldSnapshot
from drivebet.road import RoadGeometry
from drivebet.scenelog import Road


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


class LiveScene:
    """World-frame view of a running highway-env episode (one road, one ego)."""

    def __init__(self, env) -> None:
        self.env = env.unwrapped
        self.road: Road = road_from_env(self.env.road)
        self.geometry = RoadGeometry(self.road)
        self.lane_id_of = {key: i for i, key in enumerate(lane_keys(self.env.road))}

    @property
    def ego(self):
        """The highway-env ego vehicle."""
        return self.env.vehicle

    def others(self) -> list:
        """Every road vehicle but the ego, in road order."""
        ego = self.ego
        return [v for v in self.env.road.vehicles if v is not ego]

    def ego_state(self) -> np.ndarray:
        """(4,) world x, y, yaw, speed of the ego."""
        r = vehicle_rows([self.ego], self.lane_id_of)
        return np.array([r["x"][0], r["y"][0], r["yaw"][0], r["speed"][0]], dtype=np.float64)

    def agents(self) -> tuple[np.ndarray, np.ndarray]:
        """Other vehicles: ((N, 7) x, y, yaw, vx, vy, length, width world frame, (N,) int8 type)."""
        others = self.others()
        if not others:
            return np.zeros((0, 7)), np.zeros(0, dtype=np.int8)
        r = vehicle_rows(others, self.lane_id_of)
        cols = np.stack([r[k] for k in ("x", "y", "yaw", "vx", "vy", "length", "width")], axis=1)
        return cols, r["agent_type"]

    def snapshot(self, track: EgoTrack) -> WorldSnapshot:
        """A one-anchor WorldSnapshot (B = 1) of now: the ego track, ego size and other agents."""
        states, mask = track.arrays()
        agents, types = self.agents()
        ego = self.ego
        return WorldSnapshot(
            ego_track=states[None],
            ego_track_mask=mask[None],
            ego_size=np.array([[ego.LENGTH, ego.WIDTH]], dtype=np.float64),
            agents=agents[None],
            agents_type=types[None],
            agents_mask=np.ones((1, len(agents)), dtype=bool),
        )
