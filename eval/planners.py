"""The constant-velocity baseline planner (``cv``; the learned ones are ``drivebet.planner.Planner``).

It speaks the ``drivebet.planner.Planner`` interface: ``plan(obs, num_samples,
greedy, temperature, top_k, seed) -> Plan`` with trajectories (B, S, T, 3) in the ego frame.
"""

from __future__ import annotations

import numpy as np

from drivebet.errors import DataError
from drivebet.planner import Plan


class ConstantVelocityPlanner:
    """Keeps the current speed straight ahead: waypoint k at (speed * k * dt, 0) with yaw 0, ego frame.

    Deterministic, so every one of the S samples is the same plan.
    """

    name = "cv"

    def __init__(self, speed_column: int = 0, num_waypoints: int = 12, dt: float = 0.5):
        self.speed_column = int(speed_column)
        self.num_waypoints = int(num_waypoints)
        self.dt = float(dt)

    @classmethod
    def from_features(cls, features: dict[str, list[dict[str, str]]], num_waypoints: int = 12,
                      dt: float = 0.5) -> ConstantVelocityPlanner:
        """Find the ego_state "speed" column by name in a manifest's (or observation_features') ``features``."""
        names = [f["name"] for f in features.get("ego_state", [])]
        if "speed" not in names:
            raise DataError(f"features['ego_state'] has no 'speed' column (have {names})")
        return cls(names.index("speed"), num_waypoints, dt)

    def plan(self, obs: dict[str, np.ndarray], num_samples: int = 1, greedy: bool = False,
             temperature: float = 1.0, top_k: int | None = None, seed: int | None = None) -> Plan:
        """obs["ego_state"] (B, Fe) -> Plan with trajectories (B, num_samples, T, 3); sampling options are moot."""
        speed = np.asarray(obs["ego_state"], dtype=np.float64)[:, self.speed_column]      # (B,) m/s
        t = self.dt * np.arange(1, self.num_waypoints + 1)                                # (T,) s
        traj = np.zeros((len(speed), num_samples, self.num_waypoints, 3), dtype=np.float32)
        traj[..., 0] = (speed[:, None] * t[None, :])[:, None, :]
        return Plan(trajectories=traj, codes=None, probs=None)
