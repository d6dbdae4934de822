"""The plan-tracking ego: a highway-env vehicle that follows the latest plan at every step.

highway-env calls ``act()`` on every vehicle before each simulation step; this vehicle
answers with the tracker's steering and acceleration for its current ``Reference``
(world frame), converted to highway-env's mirrored frame (y down, heading clockwise):
a left turn in the world is a negative steering angle there.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

from data_tools.highway.env import SIM_DT
from eval.closed_loop.config import TrackerConfig
from eval.closed_loop.tracker import Reference, control


class PlanTrackingVehicle(Vehicle):
    """A kinematic highway-env vehicle driven by ``tracker.control`` on the plan it was given."""

    def __init__(self, road, position, heading: float = 0.0, speed: float = 0.0,
                 tracker: TrackerConfig | None = None) -> None:
        super().__init__(road, position, heading, speed)
        self.tracker = tracker or TrackerConfig()
        self.reference: Reference | None = None
        self.plan_elapsed = 0.0  # s since the reference's anchor
        self.accel_command = 0.0  # m/s^2, the last acceleration commanded (jerk limit): spawned at constant speed
        self._step_dt = SIM_DT    # s, the simulation step (updated by step())

    @classmethod
    def replacing(cls, vehicle: Vehicle, tracker: TrackerConfig) -> PlanTrackingVehicle:
        """A tracking vehicle in the same state (position, heading, speed) as ``vehicle``."""
        v = cls(vehicle.road, np.array(vehicle.position, dtype=np.float64), float(vehicle.heading),
                float(vehicle.speed), tracker)
        if hasattr(vehicle, "color"):
            v.color = vehicle.color
        return v

    @property
    def world_pose(self) -> np.ndarray:
        """(3,) world x, y, yaw of the box centre."""
        return np.array([self.position[0], -self.position[1], -self.heading], dtype=np.float64)

    def follow(self, reference: Reference) -> None:
        """Track ``reference`` from now on; its anchor is the current time."""
        self.reference = reference
        self.plan_elapsed = 0.0

    def act(self, action: dict | str | None = None) -> None:
        """Set steering and acceleration from the tracker (highway-env's meta-actions are ignored)."""
        if self.reference is None:
            self.action = {"steering": 0.0, "acceleration": 0.0}
            return
        steering, accel = control(self.reference, self.world_pose, float(self.speed), self.plan_elapsed,
                                  self.LENGTH, self.tracker, self.accel_command, self._step_dt)
        self.accel_command = accel
        self.action = {"steering": -steering, "acceleration": accel}

    def step(self, dt: float) -> None:
        """Integrate highway-env's bicycle model for ``dt`` s and advance the plan clock."""
        super().step(dt)
        self.plan_elapsed += dt
        self._step_dt = dt


def install_tracking_ego(env, tracker: TrackerConfig) -> PlanTrackingVehicle:
    """Replace ``env.unwrapped.vehicle`` (on the road and as the controlled vehicle) by a tracking ego."""
    base = env.unwrapped
    old = base.vehicle
    ego = PlanTrackingVehicle.replacing(old, tracker)
    ego.check_collisions = True
    roads = base.road.vehicles
    roads[roads.index(old)] = ego
    base.vehicle = ego
    return ego
