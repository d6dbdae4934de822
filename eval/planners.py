"""Planners the open-loop evaluation compares: the learned ones and the constant-velocity baseline.

Every planner speaks the ``drivebet.planner.Planner`` interface: ``plan(obs, num_samples,
greedy, temperature, top_k, seed) -> Plan`` with trajectories (B, S, T, 3) in the ego frame.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drivebet.errors import ConfigError, DataError
from drivebet.model.registry import MODEL_KINDS
from drivebet.planner import Plan, Planner

PLANNER_KINDS = (*MODEL_KINDS, "cv")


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


def load_planner(kind: str, run: str | Path | None = None,
                 features: dict[str, list[dict[str, str]]] | None = None,
                 num_waypoints: int = 12, dt: float = 0.5, device: str = "cpu") -> Any:
    """A planner by kind: "cv" (needs ``features`` to find the speed column; no run) or a trained
    "vqbet" / "mlp" run folder loaded through ``Planner.load`` on ``device`` (cpu, cuda or auto;
    the run must hold that kind)."""
    if kind not in PLANNER_KINDS:
        raise ConfigError(f"planner kind {kind!r} is not one of {list(PLANNER_KINDS)}")
    if kind == "cv":
        if features is None:
            return ConstantVelocityPlanner(num_waypoints=num_waypoints, dt=dt)
        return ConstantVelocityPlanner.from_features(features, num_waypoints, dt)
    if run is None:
        raise ConfigError(f"planner {kind!r} needs a run folder (--run RUN)")
    planner = Planner.load(run, device=device)
    if planner.name != kind:
        raise ConfigError(f"run {run} holds a {planner.name!r} model, not {kind!r}")
    return planner
