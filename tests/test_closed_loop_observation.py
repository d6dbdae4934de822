"""The observation built online from the live road equals the sample built offline from a recording."""

import dataclasses

import numpy as np

from data_tools.build.config import BuildConfig, SplitConfig
from data_tools.build.pipeline import build_samples
from data_tools.highway.record import HighwayRecordConfig, record_highway
from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig, build_observation
from drivebet.samples import OBS_KEYS, load_samples
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ExpertDriver
from eval.closed_loop.harness import run_episode
from eval.closed_loop.world import snapshot


class ObservingExpert(ExpertDriver):
    """The expert, building the planner observation at every replanning step as a planner driver would."""

    def __init__(self, cfg, obs_cfg):
        super().__init__(cfg, obs_cfg)
        self.seen: dict[float, dict[str, np.ndarray]] = {}

    def decide(self, scene, track, replan, seed):
        t = round(replan * 0.5, 6)
        self.seen[t] = build_observation(snapshot(scene, track), scene.geometry, self.obs_cfg)
        return super().decide(scene, track, replan, seed)


def test_online_observation_equals_offline_sample(tmp_path):
    rec = load_config(default_config_path("tiny/highway.yaml"), HighwayRecordConfig)
    rec = dataclasses.replace(rec, duration_s=9.0)
    record_highway(rec, 1, 11, tmp_path / "logs", progress=False)
    # occlusion on: the online and offline builds must also agree on who hides whom (and so on
    # the leaders and followers taken from the objects seen); lane geometry ahead from the live road
    obs_cfg = ObservationConfig(occlusion=True, max_objects=4, lanes_ahead=True, neighbours=True)
    build = BuildConfig(observation=obs_cfg, splits=SplitConfig(train=1.0, val=0.0, test=0.0))
    build_samples([tmp_path / "logs"], tmp_path / "samples", build, progress=False)
    offline = load_samples(tmp_path / "samples", "train")
    mine = offline["ego_id"] == 0  # the recorded ego is agent 0
    assert mine.sum() == 7  # anchors at 0, 0.5, ..., 3.0 s have a full 6 s future in 9 s

    cfg = dataclasses.replace(load_config(default_config_path("tiny/closed_loop.yaml"), ClosedLoopConfig),
                              duration_s=3.5, expert=rec.expert)
    cfg.env.common = dict(rec.env_config)
    driver = ObservingExpert(cfg.expert, obs_cfg)
    run_episode(driver, rec.env_id, 11, 0, cfg)
    for i in np.flatnonzero(mine):
        online = driver.seen[round(float(offline["anchor_t"][i]), 6)]
        # every input but the command: offline it is the label of the ego's future lane changes,
        # online nobody knows the future, so it is "keep" (0)
        for key in OBS_KEYS:
            if key != "command":
                np.testing.assert_array_equal(online[key][0], offline[key][i], err_msg=key)
        assert online["command"][0] == 0
    # the test means something: objects were perceived and compared, neighbours found, lanes seen
    assert offline["objects_mask"][mine].sum() > 0
    assert offline["neighbours_mask"][mine].sum() > 0 and offline["lanes_ahead_mask"][mine].all(axis=2)[:, 0].all()
