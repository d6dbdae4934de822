"""Two manoeuvres from one state: VQ-BeT samples both lane changes, a plain regressor averages them."""

import numpy as np
import pytest

from drivebet import Planner, load_samples
from drivebet.config import default_config_path, load_config
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.model import LANE_WIDTH, synthetic_samples


@pytest.fixture(scope="module")
def two_modes(tmp_path_factory):
    root = tmp_path_factory.mktemp("modes")
    data = synthetic_samples(root / "samples", 1024, 64, seed=4, modes=("left", "right"), ambiguous=True)
    for kind, extra in (("vqbet", ["train.rvq_steps=100", "train.steps=100"]),
                        ("mlp", ["train.steps=100", "mlp.loss=l2"])):
        cfg = load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig, extra)
        train(cfg, data, root / kind)
    return data, root


def test_vqbet_samples_cover_both_lane_changes_while_regression_averages_them(two_modes):
    data, root = two_modes
    obs = load_samples(data, split="test", limit=4)
    y_end = Planner.load(root / "vqbet").plan(obs, num_samples=64, seed=0).trajectories[..., -1, 1]   # (4, 64)
    left = (np.abs(y_end - LANE_WIDTH) < 1.0).mean()
    right = (np.abs(y_end + LANE_WIDTH) < 1.0).mean()
    assert left > 0.25 and right > 0.25, (left, right)
    assert left + right > 0.9
    mlp_y = Planner.load(root / "mlp").plan(obs, greedy=True).trajectories[:, 0, -1, 1]
    assert np.abs(mlp_y).max() < 1.0                # the mean of +4 m and -4 m: neither lane
