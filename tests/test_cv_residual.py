"""VQ-BeT with ``rvq.residual: cv``: chunks tokenised relative to the ego's constant-velocity chunk."""

import json

import numpy as np
import pytest
import torch

from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.normalize import CV_KEY, Normalizer, cv_chunk, cv_times, plan_stats
from drivebet.planner import Planner
from drivebet.samples import OBS_KEYS, load_samples
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples

BASE = ["train.rvq_steps=20", "train.steps=20", "train.batch_size=32", "train.progress=false", "train.threads=1"]


def _stats(T=3):
    unit = {"mean": [0.0], "std": [1.0]}
    return {"ego_history": unit, "ego_state": unit, "objects": unit,
            "target": {"mean": np.full((T, 3), 5.0).tolist(), "std": np.full((T, 3), 2.0).tolist()}}


def _ego(speeds, lateral=0.0, yaw=0.0):
    """Raw ego states (B, 11) with these speeds, lane offsets and lane yaws, the other features 0."""
    ego = np.zeros((len(speeds), 11), np.float32)
    ego[:, 0], ego[:, 3], ego[:, 4] = speeds, lateral, yaw
    return ego


def test_cv_chunk_and_residual_statistics_by_hand():
    times = np.array([0.5, 1.0, 1.5])
    chunk = cv_chunk(torch.tensor([10.0, 20.0]), torch.tensor(times))
    assert chunk.shape == (2, 3, 3)
    assert chunk[:, :, 0].tolist() == [[5.0, 10.0, 15.0], [10.0, 20.0, 30.0]] and not chunk[..., 1:].any()
    # two samples: one at constant velocity, one 2 m short at every waypoint; the second's last waypoint masked
    target = np.zeros((2, 3, 3))
    target[0, :, 0] = [5.0, 10.0, 15.0]
    target[1, :, 0] = [8.0, 18.0, 28.0]
    target[1, :, 1] = 1.0
    mask = np.array([[True, True, True], [True, True, False]])
    st = plan_stats(target, mask, _ego([10.0, 20.0]), times, "ego")
    assert np.allclose(st["mean"], [[-1.0, 0.5, 0.0], [-1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])
    assert np.allclose(st["std"], [[1.0, 0.5, 0.0], [1.0, 0.5, 0.0], [0.0, 0.0, 0.0]])


def test_normaliser_round_trips_relative_to_constant_velocity():
    stats = {**_stats(), CV_KEY: {"mean": np.full((3, 3), -1.0).tolist(), "std": np.full((3, 3), 0.5).tolist()}}
    n = Normalizer(stats, np.array([0.5, 1.0, 1.5]))
    target = torch.tensor([[[4.0, 0.5, 0.0], [9.0, 1.0, 0.0], [14.0, 1.5, 0.1]]])   # 10 m/s, 1 m short
    speed = torch.from_numpy(_ego([10.0]))
    z = n.target(target, speed)
    assert torch.allclose(z[0, :, 0], torch.zeros(3))                 # (x - v t - (-1)) / 0.5 = 0
    assert torch.allclose(z[0, :, 1], torch.tensor([3.0, 4.0, 5.0]))  # (y - 0 + 1) / 0.5
    assert torch.allclose(n.untarget(z, speed), target)
    s = torch.stack([z[0], z[0]])[None]                                # (B=1, S=2, T, 3): samples share the speed
    assert torch.allclose(n.untarget(s, speed), torch.stack([target[0], target[0]])[None])
    with pytest.raises(ValueError, match="raw ego state"):
        n.target(target)
    with pytest.raises(DataError, match=CV_KEY):
        Normalizer(_stats(), np.array([0.5, 1.0, 1.5]))
    plain = Normalizer(_stats())                                       # residual off: the old normalisation
    assert torch.allclose(plain.target(target), (target - 5.0) / 2.0)


def test_a_cv_residual_run_stores_its_statistics_and_plans_in_metres(tmp_path):
    data = synthetic_samples(tmp_path / "s", 300, 64, seed=1)
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, BASE + ["rvq.residual=cv"])
    train(cfg, data, tmp_path / "run")
    stats = json.loads((tmp_path / "run" / "stats.json").read_text())
    arrays = load_samples(data, "train")
    times = cv_times(cfg, {"horizon": arrays["target"].shape[1]}, None)
    assert times.tolist() == (np.arange(1, arrays["target"].shape[1] + 1) / 2.0).tolist()
    want = plan_stats(arrays["target"], arrays["target_mask"], arrays["ego_state"], times, "ego")
    assert np.allclose(stats[CV_KEY]["mean"], want["mean"]) and np.allclose(stats[CV_KEY]["std"], want["std"])
    planner = Planner.load(tmp_path / "run")
    obs = {k: v for k, v in load_samples(data, "val", limit=6).items() if k in OBS_KEYS}
    plan = planner.plan(obs, greedy=True).trajectories[:, 0]
    # by hand: the model's normalised chunk, times the residual std, plus the residual mean and v t
    with torch.no_grad():
        chunk, _, _ = planner.model.plan(planner.observation_tensors(obs), 1, True, 1.0, None, None)
    v = obs["ego_state"][:, 0][:, None]
    x = chunk[:, 0, :, 0].numpy() * np.array(stats[CV_KEY]["std"])[:, 0] + np.array(stats[CV_KEY]["mean"])[:, 0]
    assert np.allclose(plan[..., 0], x + v * times, atol=1e-4)
    # the residual statistics are what a reloaded run plans with: the same plan twice, bit for bit
    assert np.array_equal(Planner.load(tmp_path / "run").plan(obs, greedy=True).trajectories[:, 0], plan)
    with pytest.raises(ConfigError, match="rvq.residual"):
        load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, ["rvq.residual=speed"])
