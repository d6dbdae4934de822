"""The ego's motion model in log replay: highway-env's kinematic bicycle, in the world frame.

``highway_env.vehicle.kinematics.Vehicle.step`` integrates, with its reference point at the box
centre and the rear / front axles at half the length behind / ahead of it (explicit Euler, one
step of ``dt``):

    beta    = atan(tan(delta) / 2)                  slip angle of the centre
    x, y   += v (cos(psi + beta), sin(psi + beta)) dt
    psi    += v sin(beta) / (L / 2) dt
    v      += a dt

with the acceleration first limited so that a speed above ``MAX_SPEED`` (below ``MIN_SPEED``)
is brought back towards it (``clip_actions``). highway-env's frame is mirrored (y down, heading
clockwise); in the world frame (y up, yaw counter-clockwise, steering positive = left) the
equations are the same with y, psi and delta negated, which cancel out: the update below is
that of ``Vehicle.step`` seen in the world frame, so the replayed ego moves exactly as the
plan-tracking ego of the highway-env closed loop does.
"""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.kinematics import Vehicle

MAX_SPEED = Vehicle.MAX_SPEED   # m/s (40)
MIN_SPEED = Vehicle.MIN_SPEED   # m/s (-40)


def limited_accel(speed: float, accel: float, max_speed: float = MAX_SPEED, min_speed: float = MIN_SPEED) -> float:
    """The acceleration (m/s^2) ``Vehicle.clip_actions`` lets through at ``speed`` m/s."""
    if speed > max_speed:
        return min(accel, 1.0 * (max_speed - speed))
    if speed < min_speed:
        return max(accel, 1.0 * (min_speed - speed))
    return accel


def bicycle_step(state: np.ndarray, steering: float, accel: float, length: float, dt: float) -> np.ndarray:
    """One step of ``dt`` s of the bicycle from world ``state`` (4,) x, y, yaw, speed -> the next (4,).

    ``steering``: front-wheel angle, rad, positive turns left; ``accel``: m/s^2 (speed-limited as
    highway-env does); ``length``: m, the box length (axles at +-length/2 of the centre). Yaw is not
    wrapped (highway-env's heading is not either).
    """
    x, y, yaw, speed = (float(v) for v in state)
    accel = limited_accel(speed, float(accel))
    beta = np.arctan(1 / 2 * np.tan(float(steering)))
    x += speed * np.cos(yaw + beta) * dt
    y += speed * np.sin(yaw + beta) * dt
    yaw += speed * np.sin(beta) / (length / 2) * dt
    speed += accel * dt
    return np.array([x, y, yaw, speed], dtype=np.float64)
