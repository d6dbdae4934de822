"""DART-style perturbation bursts on the recorded vehicles' controls (recovery data).

The expert alone never leaves the lane centre, so a planner trained on it never sees how
to come back from a small tracking error. While recording, short bursts add a constant
offset to a vehicle's steering angle and acceleration; between bursts (and after one) the
vehicle's own controller drives, so the frames after a burst show the expert steering back.
The sample builder never uses a perturbed frame as a target (``drivebet.scenelog`` records
them per agent as ``SceneMeta.perturbed``), only as history.

Bursts start at a Poisson rate per vehicle, at least ``min_interval_s`` after that vehicle's
previous burst ended; each lasts a uniform number of frames in ``duration_s``, with a
steering offset and an acceleration offset whose magnitudes are uniform in ``steer`` and
``accel`` and whose signs are random. With highway-env's lane-keeping controller a held
steering offset d (rad) at speed v moves the car towards d * v * 0.6 s off the centre (time
constant 0.6 s) with a heading error of about d at release.

A share ``hold_fraction`` of the bursts are lateral holds instead: for ``hold_duration_s`` the
vehicle's own controller steers to a line ``hold_offset_m`` beside its lane centre (random side;
its position is shifted by the offset for the steering law only), so the car settles there
and drives parallel to the lane, heading along it. At release it has a constant offset and no
heading error: the state a driver reaches by drifting within the lane, which steering bursts
never produce (they always release with a heading error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivebet.config import require

NOISE_TARGETS = ("ego", "all")


@dataclass
class NoiseConfig:
    """Perturbation bursts (off when ``rate_per_min`` is 0)."""

    rate_per_min: float = 0.0                  # bursts per minute of driving, per perturbed vehicle; 0 = off
    duration_s: tuple[float, float] = (0.3, 1.0)  # s, uniform burst length
    steer: tuple[float, float] = (0.025, 0.10)  # rad, |steering offset| uniform in [low, high], random sign
    accel: tuple[float, float] = (0.5, 1.5)    # m/s^2, |acceleration offset| uniform in [low, high], random sign
    min_interval_s: float = 8.0                # s from a burst's end to that vehicle's next burst
    vehicles: str = "ego"                      # "ego": the expert only; "all": every vehicle on the road
    hold_fraction: float = 0.0                 # share of bursts that are lateral holds (0: steering bursts only)
    hold_offset_m: tuple[float, float] = (0.2, 0.6)   # m, |offset| held beside the lane centre, random side
    hold_duration_s: tuple[float, float] = (2.5, 4.0)  # s, uniform hold length (>= 2 s: a whole history)

    def __post_init__(self) -> None:
        require(self.rate_per_min >= 0, "noise.rate_per_min", "must be >= 0 (0 = off)")
        for name in ("duration_s", "steer", "accel", "hold_offset_m", "hold_duration_s"):
            lo, hi = getattr(self, name)
            require(0 <= lo <= hi, f"noise.{name}", f"expected 0 <= low <= high, got {[lo, hi]}")
        require(self.duration_s[0] > 0, "noise.duration_s", "bursts must last > 0 s")
        require(self.hold_duration_s[0] > 0, "noise.hold_duration_s", "holds must last > 0 s")
        require(0 <= self.hold_fraction <= 1, "noise.hold_fraction", "must lie in [0, 1]")
        require(self.min_interval_s >= 0, "noise.min_interval_s", "must be >= 0")
        require(self.vehicles in NOISE_TARGETS, "noise.vehicles", f"must be one of {list(NOISE_TARGETS)}")

    @property
    def enabled(self) -> bool:
        return self.rate_per_min > 0


@dataclass
class _Burst:
    frames_left: int
    steer: float
    accel: float
    hold: float = 0.0  # m beside the lane centre (a lateral hold; steer and accel are 0), 0: a steering burst


class BurstInjector:
    """Adds burst offsets to vehicles' controls between ``road.act()`` and ``road.step()``.

    ``perturb(vehicles, frame)`` is called once per simulation step, the step that produces
    recorded frame ``frame``; it marks ``frame`` as perturbed for every vehicle it offsets.
    ``intervals[id(vehicle)]`` lists ``[first, last]`` perturbed frames (inclusive), in order.
    Draws come from ``rng`` in the order of ``vehicles``, so a recording is a function of its seed.
    """

    def __init__(self, cfg: NoiseConfig, rng: np.random.Generator, dt: float):
        self.cfg = cfg
        self.rng = rng
        self.p_start = 1.0 - float(np.exp(-cfg.rate_per_min / 60.0 * dt))
        self.frames, self.hold_frames = _frame_span(cfg.duration_s, dt), _frame_span(cfg.hold_duration_s, dt)
        self.gap_frames = round(cfg.min_interval_s / dt)
        self.active: dict[int, _Burst] = {}
        self.intervals: dict[int, list[list[int]]] = {}

    def _free(self, key: int, frame: int) -> bool:
        done = self.intervals.get(key)
        return key not in self.active and (not done or frame - done[-1][1] > self.gap_frames)

    def perturb(self, vehicles: list, frame: int) -> None:
        """Start bursts, offset ``vehicle.action`` of every vehicle in a burst, record the frames."""
        start = self.rng.random(len(vehicles)) < self.p_start
        for v, s in zip(vehicles, start, strict=True):
            key = id(v)
            if v.crashed:
                self.active.pop(key, None)
                continue
            if s and self._free(key, frame):
                self.active[key] = self._draw()
                self.intervals.setdefault(key, []).append([frame, frame])
            burst = self.active.get(key)
            if burst is None:
                continue
            limit = v.MAX_STEERING_ANGLE
            steering = _hold_steering(v, burst.hold) if burst.hold else v.action["steering"] + burst.steer
            v.action = {"steering": float(np.clip(steering, -limit, limit)),
                        "acceleration": float(v.action["acceleration"] + burst.accel)}
            self.intervals[key][-1][1] = frame
            burst.frames_left -= 1
            if burst.frames_left == 0:
                del self.active[key]

    def _draw(self) -> _Burst:
        """One new burst. With ``hold_fraction`` 0 the draws are those of steering bursts only (same bytes)."""
        if self.cfg.hold_fraction > 0 and self.rng.random() < self.cfg.hold_fraction:
            sign = self.rng.choice([-1.0, 1.0])
            return _Burst(int(self.rng.integers(self.hold_frames[0], self.hold_frames[1] + 1)), 0.0, 0.0,
                          float(sign * self.rng.uniform(*self.cfg.hold_offset_m)))
        sign = self.rng.choice([-1.0, 1.0], size=2)
        return _Burst(int(self.rng.integers(self.frames[0], self.frames[1] + 1)),
                      float(sign[0] * self.rng.uniform(*self.cfg.steer)),
                      float(sign[1] * self.rng.uniform(*self.cfg.accel)))


def _frame_span(seconds: tuple[float, float], dt: float) -> tuple[int, int]:
    """A (low, high) duration in s as whole simulation steps, at least one each."""
    return max(1, round(seconds[0] / dt)), max(1, round(seconds[1] / dt))


def _hold_steering(vehicle, offset: float) -> float:
    """The vehicle's own lane-keeping steering (highway-env ``steering_control``) towards the line ``offset`` m
    beside its target lane's centre (positive: the lane's +lateral side): its position is shifted by -offset
    across the lane for the steering law only."""
    lane = vehicle.road.network.get_lane(vehicle.target_lane_index)
    lon, _ = lane.local_coordinates(vehicle.position)
    shift = np.asarray(lane.position(lon, offset)) - np.asarray(lane.position(lon, 0.0))
    true = vehicle.position
    vehicle.position = true - shift
    try:
        return vehicle.steering_control(vehicle.target_lane_index)
    finally:
        vehicle.position = true
