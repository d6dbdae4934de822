"""VQ-BeT with ``rvq.residual: cv``: chunks tokenised relative to the ego's constant-velocity chunk (a trained run
end to end: tests/test_lane_frame.py)."""

import numpy as np
import pytest
import torch

from drivebet.errors import DataError
from drivebet.normalize import CV_KEY, Normalizer, cv_chunk, plan_stats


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
