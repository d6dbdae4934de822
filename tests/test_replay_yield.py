"""Reactive replay agents yield before a logged lane change that leaves no safe gap (eval.replay.idm)."""

import numpy as np
import pytest
from synthetic import AgentSpec, scene_from_specs, write_log

from drivebet.errors import ConfigError
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.harness import run_episode
from eval.replay.drivers import LogDriver
from eval.replay.episodes import ReplayConfig, load_scene, replay_episodes
from eval.replay.idm import IDMConfig, path_lateral
from eval.replay.world import ReplaySource

CFG = ClosedLoopConfig()
EGO_X0 = 50.0


def drive_log(log, yield_lane_changes: bool):
    """The logged driver through episode 0 of ``log`` in reactive mode: (episode log, (T, N, 7) agent boxes
    per step, (T, N) their logged boxes at the same frames)."""
    cfg = ReplayConfig(idm=IDMConfig(yield_lane_changes=yield_lane_changes))
    src = ReplaySource(tuple(replay_episodes([str(log)], None, cfg)), "reactive", cfg)
    boxes, logged = [], []

    def seen(world, decision, anchor, plan):
        boxes.append(world.agents()[0].copy())
        logged.append(world.scene.dense.state[world.frame, world.agent_columns()][:, :2].copy())

    episode = run_episode(LogDriver(), src, 0, 0, CFG, on_step=seen)
    return episode, np.array(boxes), np.array(logged)


@pytest.fixture(scope="module")
def cut_in_log(tmp_path_factory):
    """The ego in lane 1 at 25 m/s; agent 1 starts 12 m ahead of it in lane 0 and changes left into lane 1
    over frames 40..80, in the log still 12 m ahead; agent 2, 50 m ahead of agent 1 in lane 0 at 20 m/s,
    holds agent 1 up in reactive mode, so that it reaches its lane change beside the ego."""
    specs = [AgentSpec(lane=1, x0=EGO_X0, speed=25.0),
             AgentSpec(lane=0, x0=EGO_X0 + 12.0, speed=25.0, change_frame=40, change_to=1),
             AgentSpec(lane=0, x0=EGO_X0 + 62.0, speed=20.0)]
    return write_log(tmp_path_factory.mktemp("yield") / "cut", [scene_from_specs("cut", specs, 200)])


@pytest.fixture(scope="module")
def ample_gap_log(tmp_path_factory):
    """The ego in lane 1 at 25 m/s; agent 1 starts 40 m ahead of it in lane 0 at 25 m/s and changes into
    lane 1 over frames 40..80 with nothing holding it up."""
    specs = [AgentSpec(lane=1, x0=EGO_X0, speed=25.0),
             AgentSpec(lane=0, x0=EGO_X0 + 40.0, speed=25.0, change_frame=40, change_to=1)]
    return write_log(tmp_path_factory.mktemp("yield") / "ample", [scene_from_specs("ample", specs, 200)])


def test_a_held_up_agent_yields_to_the_ego_beside_it_and_merges_behind(cut_in_log):
    blind, _, _ = drive_log(cut_in_log, yield_lane_changes=False)
    # without the check it changes lanes into the ego that is now beside it (log: 12 m ahead)
    assert blind.crashed and blind.end == "crash"
    assert blind.crash_time == pytest.approx(4.3, abs=0.2)
    episode, boxes, _ = drive_log(cut_in_log, yield_lane_changes=True)
    assert not episode.crashed and episode.end == "duration" and len(episode.t) == 151
    n = min(len(boxes), len(episode.state))
    agent, ego = boxes[:n, 0], episode.state[:n]
    assert agent[-1, 1] == pytest.approx(3.5, abs=0.01)                 # it did change into lane 1 ...
    assert ego[-1, 0] - agent[-1, 0] > 4.5 + 2.0                        # ... behind the ego
    beside = np.abs(agent[:, 1] - 3.5) < 0.5 * (1.9 + 1.9)              # steps its box overlaps lane 1's ego laterally
    assert (ego[beside, 0] - agent[beside, 0]).min() > 4.5              # only once the ego is past it


def test_an_agent_with_an_ample_gap_changes_lanes_as_logged(ample_gap_log):
    blind, blind_boxes, _ = drive_log(ample_gap_log, yield_lane_changes=False)
    episode, boxes, logged = drive_log(ample_gap_log, yield_lane_changes=True)
    assert not episode.crashed and episode.end == "duration" and len(episode.t) == 151
    np.testing.assert_allclose(boxes, blind_boxes, rtol=0, atol=1e-9)   # the check never held it back
    off_log = np.hypot(*(boxes[:, 0, :2] - logged[:, 0]).T)
    assert off_log.max() < 0.1                                          # m: its logged path and timing
    assert boxes[-1, 0, 1] == pytest.approx(3.5, abs=0.01)


def test_path_lateral_grows_by_one_lane_width_over_a_lane_change(cut_in_log):
    scene = load_scene(str(cut_in_log), "cut")
    dense = scene.dense
    lane = path_lateral(dense.state[..., :2], dense.state[..., 2], dense.valid, scene.geometry)
    assert np.ptp(lane[:, 0, 0]) == pytest.approx(0.0, abs=1e-9)          # the ego keeps its lane
    assert lane[-1, 1, 0] - lane[0, 1, 0] == pytest.approx(3.5, abs=1e-6)  # agent 1: one lane to the left
    assert lane[:, :, 1] == pytest.approx(3.5)                              # lane widths


@pytest.mark.parametrize("field,value", [("safe_decel", 0.0), ("safe_decel", -4.0), ("yield_lane_changes", "no")])
def test_bad_yield_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=f"replay.idm.{field}"):
        IDMConfig(**{field: value})
