"""VQ-BeT with ``rvq.frame: lane``: chunks tokenised in the ego's lane frame (drivebet.normalize.to_lane_frame);
end to end also with ``rvq.residual: cv`` in either frame."""

import json
import math

import numpy as np
import pytest
import torch

from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.normalize import (
    CV_KEY,
    LANE_CV_KEY,
    LANE_KEY,
    Normalizer,
    cv_times,
    from_lane_frame,
    plan_stats,
    to_lane_frame,
)
from drivebet.planner import Planner
from drivebet.samples import OBS_KEYS, load_samples
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples

BASE = ["train.rvq_steps=20", "train.steps=20", "train.batch_size=32", "train.progress=false", "train.threads=1"]


def _ego(speeds, lateral, yaw):
    ego = np.zeros((len(speeds), 11), np.float32)
    ego[:, 0], ego[:, 3], ego[:, 4] = speeds, lateral, yaw
    return ego


def test_the_lane_centre_ahead_maps_to_y_zero_by_hand():
    # the ego 0.5 m left of its lane centre, yawed 0.1 rad left of the lane: in the ego frame the lane runs at
    # -0.1 rad, and its centre passes 0.5 m to the ego's right (along the lane's normal)
    th, lat = 0.1, 0.5
    s = torch.tensor([0.0, 10.0, 50.0], dtype=torch.float64)
    centre = torch.stack([s * math.cos(th) - lat * math.sin(th), -s * math.sin(th) - lat * math.cos(th),
                          torch.full_like(s, -th)], dim=-1)[None]            # (1, 3, 3): driving along the lane
    lane = to_lane_frame(centre, torch.tensor([lat], dtype=torch.float64), torch.tensor([th], dtype=torch.float64))
    assert torch.allclose(lane[0], torch.stack([s, torch.zeros(3, dtype=torch.float64),
                                                torch.zeros(3, dtype=torch.float64)], -1), atol=1e-12)
    # the ego itself sits at its lateral offset, with its heading error
    me = to_lane_frame(torch.zeros(1, 1, 3, dtype=torch.float64), torch.tensor([lat], dtype=torch.float64),
                       torch.tensor([th], dtype=torch.float64))
    assert torch.allclose(me[0, 0], torch.tensor([0.0, lat, th], dtype=torch.float64))


def test_lane_frame_round_trips_for_any_sample_shape():
    g = torch.Generator().manual_seed(0)
    chunk = torch.randn(4, 3, 6, 3, generator=g, dtype=torch.float64) * 10      # (B, S, T, 3)
    lat, yaw = torch.randn(4, generator=g, dtype=torch.float64), torch.randn(4, generator=g, dtype=torch.float64)
    back = from_lane_frame(to_lane_frame(chunk, lat, yaw), lat, yaw)
    assert torch.allclose(back, chunk, atol=1e-12)
    # the samples of one observation share its transform: sample 1 of obs 2 as a batch of one
    one = to_lane_frame(chunk[2:3, 1], lat[2:3], yaw[2:3])
    assert torch.allclose(to_lane_frame(chunk, lat, yaw)[2, 1], one[0])


def test_lane_frame_statistics_and_normaliser_by_hand():
    times = np.array([1.0, 2.0])
    # two 10 m/s keep-lane chunks from 0.4 m left and 0.4 m right of the centre, returning to it: in the lane
    # frame y goes 0.4 -> 0 and -0.4 -> 0, so the lane-frame mean is 0 and x - v t is 0
    target = np.zeros((2, 2, 3))
    target[:, :, 0] = [10.0, 20.0]
    target[0, :, 1] = [-0.2, -0.4]
    target[1, :, 1] = [0.2, 0.4]
    ego = _ego([10.0, 10.0], [0.4, -0.4], [0.0, 0.0])
    mask = np.ones((2, 2), bool)
    st = plan_stats(target, mask, ego, times, "lane")
    assert np.allclose(st["mean"], 0.0)
    assert np.allclose(st["std"], [[0.0, 0.2, 0.0], [0.0, 0.0, 0.0]])
    st_ego = plan_stats(target, mask, ego, None, "ego")                        # the plain target statistics
    assert np.allclose(st_ego["mean"], [[10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    unit = {"mean": [0.0], "std": [1.0]}
    stats = {"ego_history": unit, "ego_state": unit, "objects": unit, "target": st_ego,
             LANE_CV_KEY: {"mean": np.zeros((2, 3)).tolist(), "std": np.full((2, 3), 0.5).tolist()}}
    n = Normalizer(stats, times, "lane")
    z = n.target(torch.tensor(target, dtype=torch.float32), torch.from_numpy(ego))
    assert torch.allclose(z[:, :, 1], torch.tensor([[0.4, 0.0], [-0.4, 0.0]]), atol=1e-6)   # (y_lane - 0) / 0.5
    assert torch.allclose(z[:, :, 0], torch.zeros(2, 2), atol=1e-6)
    assert torch.allclose(n.untarget(z, torch.from_numpy(ego)), torch.tensor(target, dtype=torch.float32), atol=1e-6)
    with pytest.raises(ValueError, match="raw ego state"):
        n.untarget(z)
    with pytest.raises(DataError, match=LANE_KEY):                              # lane frame without cv
        Normalizer(stats, None, "lane")


@pytest.mark.parametrize("frame, residual, key", [("lane", "none", LANE_KEY), ("lane", "cv", LANE_CV_KEY),
                                                   ("ego", "cv", CV_KEY)])
def test_a_run_stores_its_target_statistics_and_plans_in_the_ego_frame(tmp_path, frame, residual, key):
    data = synthetic_samples(tmp_path / "s", 300, 64, seed=1)
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig,
                      BASE + [f"rvq.frame={frame}", f"rvq.residual={residual}"])
    train(cfg, data, tmp_path / "run")
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    arrays = load_samples(data, "train")
    times = cv_times(cfg, {"horizon": arrays["target"].shape[1]}, None)
    assert (times is None) == (residual == "none")
    if times is not None:                                                        # the samples' 2 Hz waypoints
        assert times.tolist() == (np.arange(1, arrays["target"].shape[1] + 1) / 2.0).tolist()
    assert not {LANE_KEY, LANE_CV_KEY, CV_KEY} - {key} & set(stats)              # only its own entry is stored
    want = plan_stats(arrays["target"], arrays["target_mask"], arrays["ego_state"], times, frame)
    assert np.allclose(stats[key]["mean"], want["mean"]) and np.allclose(stats[key]["std"], want["std"])
    planner = Planner.load(tmp_path / "run")
    obs = {k: v for k, v in load_samples(data, "val", limit=6).items() if k in OBS_KEYS}
    plan = planner.plan(obs, greedy=True).trajectories[:, 0]
    # by hand: the normalised chunk times std plus mean (plus v t), then back from the lane frame
    with torch.no_grad():
        chunk, _, _ = planner.model.plan(planner.observation_tensors(obs), 1, True, 1.0, None, None)
    lane = chunk[:, 0].double() * torch.tensor(stats[key]["std"]).clamp_min(1e-3) + torch.tensor(stats[key]["mean"])
    if times is not None:
        lane[..., 0] += torch.from_numpy(obs["ego_state"][:, 0]).double()[:, None] * torch.from_numpy(times)
    ego = torch.from_numpy(obs["ego_state"]).double()
    want_plan = from_lane_frame(lane, ego[:, 3], ego[:, 4]) if frame == "lane" else lane
    assert np.allclose(plan, want_plan.numpy(), atol=1e-3)
    assert np.array_equal(Planner.load(tmp_path / "run").plan(obs, greedy=True).trajectories[:, 0], plan)


def test_an_unknown_frame_or_residual_is_a_config_error():
    with pytest.raises(ConfigError, match="rvq.frame"):
        load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, ["rvq.frame=world"])
    with pytest.raises(ConfigError, match="rvq.residual"):
        load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, ["rvq.residual=speed"])
