"""Closed-loop figures: Wilson interval, nuPlan-style score, comfort derivatives, lane changes, progress."""

import dataclasses

import numpy as np
import pytest

from drivebet.scenelog import Lane, Road
from eval.closed_loop.config import MetricsConfig
from eval.closed_loop.harness import EpisodeLog
from eval.closed_loop.metrics import (
    aggregate,
    comfort,
    count_lane_changes,
    episode_metrics,
    episode_score,
    progress_ratio,
    savgol_derivative,
    wilson_interval,
)

CFG = MetricsConfig()


def test_wilson_interval_hand_checked():
    # 0 of 10: centre = half = (1.96^2 / 20) / (1 + 1.96^2 / 10) = 0.19208 / 1.38415 = 0.13877
    lo, hi = wilson_interval(0, 10, 1.96)
    assert lo == 0.0 and hi == pytest.approx(0.27754, abs=1e-5)
    # 5 of 10: centre 0.5, half = 1.96 * sqrt(0.025 + 0.009604) / 1.38416 = 0.26341 (the textbook [0.2366, 0.7634])
    lo, hi = wilson_interval(5, 10, 1.96)
    assert (lo, hi) == pytest.approx((0.5 - 0.26341, 0.5 + 0.26341), abs=1e-5)
    assert wilson_interval(10, 10, 1.96)[1] == 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)


def _m(progress, collided=False, off_road=False, ttc_ok=True, comfortable=True):
    return {"progress_m": progress, "collided": collided, "off_road": off_road, "ttc_ok": ttc_ok,
            "comfort": {"comfortable": comfortable}}


def test_score_hand_checked():
    # ratio 300/400 = 0.75; weighted = (5 * 0.75 + 5 * 1 + 2 * 0) / 12 = 0.7291667
    s = episode_score(_m(300.0, comfortable=False), 400.0, CFG)
    assert s["progress_ratio"] == 0.75 and s["multiplier"] == 1.0
    assert s["score"] == pytest.approx(8.75 / 12)
    assert episode_score(_m(300.0, collided=True), 400.0, CFG)["score"] == 0.0
    assert episode_score(_m(300.0, off_road=True), 400.0, CFG)["score"] == 0.0
    assert episode_score(_m(70.0), 400.0, CFG)["score"] == 0.0          # 17.5% < 20% of the expert
    assert episode_score(_m(90.0), 400.0, CFG)["score"] == pytest.approx((5 * 0.225 + 5 + 2) / 12)
    assert episode_score(_m(500.0, ttc_ok=False), 400.0, CFG)["score"] == pytest.approx(7 / 12)  # ratio clipped
    assert progress_ratio(0.0, 0.5) == 1.0  # the expert stood still


def test_savgol_derivatives_are_exact_on_a_parabola():
    t = np.arange(40) * 0.1
    x = 3.0 * t ** 2 - t + 2.0
    np.testing.assert_allclose(savgol_derivative(x, 0.1, 15, 2, 1), 6.0 * t - 1.0, atol=1e-9)
    np.testing.assert_allclose(savgol_derivative(x, 0.1, 15, 2, 2), 6.0, atol=1e-8)
    short = savgol_derivative(x[:6], 0.1, 15, 2, 1)  # shorter than the window: window 5
    np.testing.assert_allclose(short, 6.0 * t[:6] - 1.0, atol=1e-9)


def _track(speed, yaw):
    n = len(speed)
    x = np.concatenate([[0.0], np.cumsum(speed[:-1] * 0.1)])
    return np.stack([x, np.zeros(n), yaw, speed], axis=1)


def test_comfort_bounds():
    steady = _track(np.full(50, 25.0), np.zeros(50))
    assert comfort(steady, 0.1, CFG)["comfortable"]
    braking = _track(25.0 - 5.0 * np.arange(50) * 0.1, np.zeros(50))  # -5 m/s^2 < -4.05
    c = comfort(braking, 0.1, CFG)
    assert not c["comfortable"] and not c["within"]["lon_accel"] and c["within"]["lat_accel"]
    assert c["min_lon_accel"] == pytest.approx(-5.0)
    turning = _track(np.full(50, 25.0), 0.25 * np.arange(50) * 0.1)  # 0.25 rad/s at 25 m/s: 6.25 m/s^2 lateral
    c = comfort(turning, 0.1, CFG)
    assert c["within"]["yaw_rate"] and not c["within"]["lat_accel"]
    assert c["max_abs_lat_accel"] == pytest.approx(6.25)


def test_comfort_judges_a_manoeuvre_at_the_start_as_it_judges_it_later():
    # 4 m/s^2 to the left for 1 s, then 4 to the right (0.16 rad/s at 25 m/s): begun at t = 0 and 3 s in
    t = np.arange(80) * 0.1
    rate = np.where(t < 1.0, 0.16, np.where(t < 2.0, -0.16, 0.0))
    yaw = np.concatenate([[0.0], np.cumsum(rate[:-1] * 0.1)])
    at_start = _track(np.full(80, 25.0), yaw)
    later = _track(np.full(80, 25.0), np.concatenate([np.zeros(30), yaw[:50]]))
    skip = comfort(at_start, 0.1, CFG)          # the default: the first / last half-window are not judged
    assert skip["within"]["lat_accel"]
    assert skip["max_abs_lat_accel"] == pytest.approx(comfort(later, 0.1, CFG)["max_abs_lat_accel"])
    assert skip["max_abs_lat_accel"] == pytest.approx(3.2571428571, abs=1e-6)  # the centred window's 4 -> 3.26
    fit = comfort(at_start, 0.1, dataclasses.replace(CFG, comfort_edges="fit"))
    assert not fit["within"]["lat_accel"] and fit["max_abs_lat_accel"] > 7.0   # the first window's polynomial
    # a 0.3 s stab of the brake at the start (a spawn too close to a leader) is seen only by windows holding it at
    # their edge (3.8 m/s^3, within); the same stab 2 s in by a centred one (4.5, over)
    speed = np.full(60, 25.0)
    speed[1:4] -= 0.6 * np.arange(1, 4)
    speed[4:] = speed[3]
    assert comfort(_track(speed, np.zeros(60)), 0.1, CFG)["within"]["lon_jerk"]
    late = np.concatenate([np.full(20, 25.0), speed[:40]])
    assert not comfort(_track(late, np.zeros(60)), 0.1, CFG)["within"]["lon_jerk"]
    # braking at -5 m/s^2 from t = 0 for 5 s is still found
    braking = comfort(_track(25.0 - 5.0 * np.arange(50) * 0.1, np.zeros(50)), 0.1, CFG)
    assert braking["min_lon_accel"] == pytest.approx(-5.0) and not braking["within"]["lon_accel"]


def test_lane_change_count_ignores_short_wobbles():
    ev = np.zeros(60, dtype=np.int8)
    ev[10] = 1          # left ...
    ev[12] = -1         # ... and back 2 steps later: a wobble
    ev[30] = -1         # a real change to the right, held to the end
    assert count_lane_changes(ev, 10) == 1
    ev[50] = -1         # another one near the end (the last lane always counts)
    assert count_lane_changes(ev, 10) == 2
    assert count_lane_changes(np.zeros(5, dtype=np.int8), 10) == 0


def test_episode_metrics_on_a_straight_road():
    road = Road(lanes=[Lane(0, np.array([[0.0, 0.0], [1000.0, 0.0]]), 4.0),
                       Lane(1, np.array([[0.0, 4.0], [1000.0, 4.0]]), 4.0)])
    n = 101
    t = np.arange(n) * 0.1
    state = np.stack([100.0 + 20.0 * t, np.zeros(n), np.zeros(n), np.full(n, 20.0)], axis=1)
    state[40:60, 1] = np.linspace(0.0, 4.0, 20)  # moves into the left lane over 2 s (a lane change)
    state[60:, 1] = 4.0
    state[90:95, 1] = 7.0                    # 0.5 s with the centre off the road (y > 6)
    log = EpisodeLog(driver="x", env_id="highway-fast-v0", episode=0, env_seed=0, t=t, state=state,
                     ttc=np.full(n, np.inf), crashed=False, crash_time=float("nan"), replans=20, fallbacks=2,
                     plan_s=0.0, sim_s=0.0, wall_s=0.0, end="duration", road=road)
    m = episode_metrics(log, CFG)
    assert m["progress_m"] == pytest.approx(200.0)
    assert m["mean_speed"] == pytest.approx(20.0)
    assert m["off_road"] and m["off_road_s"] == pytest.approx(0.5)
    assert m["lane_changes"] == 1
    assert m["min_ttc_s"] is None and m["ttc_ok"]
    agg = aggregate([m], {0: 400.0}, CFG)
    assert agg["off_road_rate"] == 1.0 and agg["fallback_rate"] == 0.1
    assert agg["score"] == 0.0 and agg["mean_progress_ratio"] == 0.5
