"""Warm start (`drivebet train --init RUN`, used by DAgger rounds): the new run starts from RUN's
weights, keeps RUN's normalisation stats, skips stage 1, and refuses a different model."""

import json

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.train import train
from drivebet.train.sampling import (
    braking_repeats,
    closing_leader,
    closing_repeats,
    refused_command,
    refused_repeats,
    refused_samples,
    sample_pool,
)
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples

BASE = ["train.rvq_steps=20", "train.steps=20", "train.batch_size=32", "train.progress=false"]


def _cfg(*extra):
    return load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, BASE + list(extra))


def test_warm_start_keeps_weights_stats_and_codebooks(tmp_path):
    first = synthetic_samples(tmp_path / "a", 300, 64, seed=1)
    other = synthetic_samples(tmp_path / "b", 300, 64, seed=2)       # other samples: other stats
    train(_cfg(), first, tmp_path / "run0")
    # lr so small that one step cannot move a weight by more than ~1e-12: the result is run0 itself
    train(_cfg(f"train.init={tmp_path / 'run0'}", "train.steps=1", "train.lr=1.0e-12", "train.weight_decay=0"),
          other, tmp_path / "run1")

    assert json.loads((tmp_path / "run1" / "stats.json").read_text()) == \
        json.loads((tmp_path / "run0" / "stats.json").read_text())
    assert json.loads((tmp_path / "run1" / "stats.json").read_text()) != \
        json.loads((other / "manifest.json").read_text())["stats"]
    records = [json.loads(line) for line in (tmp_path / "run1" / "log.jsonl").read_text().splitlines()]
    assert {r["stage"] for r in records} == {2}                         # no stage 1: the codebooks are run0's
    assert [r["step"] for r in records if "split" not in r] == [1]
    w0, w1 = load_file(tmp_path / "run0" / "model.safetensors"), load_file(tmp_path / "run1" / "model.safetensors")
    assert w0.keys() == w1.keys()
    for key in w0:
        if key.startswith("rvq."):
            assert torch.equal(w0[key], w1[key]), key                   # frozen in stage 2: bit-identical
        else:
            assert torch.allclose(w0[key], w1[key], atol=1e-9, rtol=0), key
    # the same steps from scratch do move the weights: the test above can tell a warm start from none
    train(_cfg("train.steps=1", "train.rvq_steps=1"), other, tmp_path / "scratch")
    w2 = load_file(tmp_path / "scratch" / "model.safetensors")
    assert any(not torch.allclose(w0[k], w2[k], atol=1e-3) for k in w0)


def test_warm_start_refuses_another_model(tmp_path):
    data = synthetic_samples(tmp_path / "a", 300, 64, seed=1)
    train(_cfg(), data, tmp_path / "run0")
    with pytest.raises(ConfigError, match=r"train.init: gpt.n_layer"):
        train(_cfg(f"train.init={tmp_path / 'run0'}", "gpt.n_layer=3"), data, tmp_path / "run1")
    assert not (tmp_path / "run1").exists()
    with pytest.raises(Exception, match="not a run folder"):
        train(_cfg(f"train.init={tmp_path / 'nothing'}"), data, tmp_path / "run2")


def test_sample_pool_repeats_the_named_sources():
    manifest = {"scenes": [{"source": "highway-env"}, {"source": "dagger"}, {"source": "sumo"}]}
    scene_index = np.array([0, 0, 1, 2, 1], np.int32)
    assert sample_pool(manifest, scene_index, {}, "S").tolist() == [0, 1, 2, 3, 4]
    assert sample_pool(manifest, scene_index, {"dagger": 3}, "S").tolist() == [0, 1, 2, 2, 2, 3, 4, 4, 4]
    assert sample_pool(manifest, scene_index, {"dagger": 2, "sumo": 2}, "S").tolist() == [0, 1, 2, 2, 3, 3, 4, 4]
    with pytest.raises(ConfigError, match=r"train.repeat: source 'highd' has no scenes in S"):
        sample_pool(manifest, scene_index, {"highd": 2}, "S")
    with pytest.raises(ConfigError, match="repeat"):
        _cfg("train.repeat={dagger: 0}")


def test_closing_leaders_are_drawn_more_often():
    # slot 0 = ego_ahead (gap m, closing m/s); TTC 6 s: 20 m at 4 m/s (5 s) counts, 30 m at 4 m/s (7.5 s) does not,
    # 10 m at 0.4 m/s (too slow to count), an opening leader, an absent one, an overlapping leader closing in
    nb = np.zeros((6, 6, 2), np.float32)
    nb[:, 0] = [[20.0, 4.0], [30.0, 4.0], [1.0, 0.4], [5.0, -2.0], [10.0, 5.0], [-1.0, 1.0]]
    mask = np.ones((6, 6), bool)
    mask[4, 0] = False
    nb[1, 1] = [1.0, 9.0]  # a closing car behind (slot 1) does not count
    assert closing_leader(nb, mask, 6.0).tolist() == [True, False, False, False, False, True]
    assert closing_leader(nb, mask, 8.0).tolist() == [True, True, False, False, False, True]
    arrays = {"neighbours": nb, "neighbours_mask": mask}
    assert closing_repeats(arrays, 1, 6.0, "S") is None
    reps = closing_repeats(arrays, 4, 6.0, "S")
    assert reps.tolist() == [4, 1, 1, 1, 1, 4]
    manifest = {"scenes": [{"source": "highway-env"}, {"source": "dagger"}]}
    pool = sample_pool(manifest, np.array([0, 0, 1, 0, 0, 1], np.int32), {"dagger": 2}, "S", reps)
    assert np.bincount(pool).tolist() == [4, 1, 2, 1, 1, 8]   # the two factors multiply
    with pytest.raises(ConfigError, match="train.repeat_closing: S has no neighbours array"):
        closing_repeats({}, 4, 6.0, "S")
    with pytest.raises(ConfigError, match="repeat_closing"):
        _cfg("train.repeat_closing=0")
    with pytest.raises(ConfigError, match="closing_ttc_s"):
        _cfg("train.closing_ttc_s=0")


def _told(command, ends, lane_y, valid_to=12):
    """Samples told ``command`` whose 12-waypoint target runs straight to ``ends`` (x, y) - valid up to
    waypoint ``valid_to`` - with the ego lane's centre ahead at x = 10 .. 200 m, y = lane_y(x)."""
    n = len(command)
    t = np.linspace(1 / 12, 1.0, 12)
    target = np.zeros((n, 12, 3), np.float32)
    target[..., :2] = t[None, :, None] * np.asarray(ends, np.float32)[:, None]
    mask = np.zeros((n, 12), bool)
    mask[:, :valid_to] = True
    target[:, valid_to:] = 99.0                       # beyond the mask: must not be read
    x = np.arange(1, 21) * 10.0
    lanes = np.zeros((n, 3, 20, 2), np.float32)
    lanes[:, 0, :, 0], lanes[:, 0, :, 1] = x, lane_y(x)
    return {"command": np.asarray(command, np.int64), "target": target, "target_mask": mask,
            "lanes_ahead": lanes, "lanes_ahead_mask": np.ones((n, 3, 20), bool)}


def test_refused_commands_are_told_samples_that_keep_their_lane():
    straight = _told([1, 1, 2, 2, 0], [[150, 0.3], [150, 4.0], [150, -1.4], [150, -3.8], [150, 0.0]], lambda x: 0 * x)
    # told left and kept (0.3 m off), changed (4 m), told right and kept (1.4 m), changed, not told at all
    assert refused_command(straight).tolist() == [True, False, True, False, False]
    # a lane curving left, 150 m ahead it is 11.25 m to the left (y = x^2 / 2000): a target that follows it keeps
    # its lane though its ego-frame y is 11 m; one that runs straight on left the lane (to the right of it)
    curve = _told([1, 2, 1], [[150, 11.25], [150, 0.0], [150, 15.2]], lambda x: x * x / 2000.0)
    assert refused_command(curve).tolist() == [True, False, False]
    # only the valid waypoints count: the last valid one (waypoint 6 of 12) is what is judged
    short = _told([1], [[150, 0.2]], lambda x: 0 * x, valid_to=6)
    short["target"][0, 5, :2] = [80.0, 4.0]
    assert refused_command(short).tolist() == [False]
    assert refused_repeats(straight, 1, "S") is None
    assert refused_repeats(straight, 5, "S").tolist() == [5, 1, 5, 1, 1]
    missing = dict(straight)
    del missing["lanes_ahead"]
    with pytest.raises(ConfigError, match="train.repeat_refused: S has no lanes_ahead array"):
        refused_repeats(missing, 5, "S")
    with pytest.raises(ConfigError, match="train.refused_keep: S has no lanes_ahead array"):
        refused_samples(missing, "S", "train.refused_keep")     # refused_keep needs them too, checked the same way
    assert refused_repeats(missing, 5, "S", np.array([True, False])).tolist() == [5, 1]   # given: not recomputed
    with pytest.raises(ConfigError, match="repeat_refused"):
        _cfg("train.repeat_refused=0")


def test_braking_targets_are_drawn_more_often_in_stage_1_only(tmp_path):
    # 12 waypoints at 0.5 s; ego at 20 m/s: constant velocity ends at 120 m (6 s). Ends 90 m (30 m short: braking),
    # 110 m (10 m short), a target valid to waypoint 4 (2 s, cv 40 m) ending 15 m (25 m short), and one all masked
    target = np.zeros((4, 12, 3), np.float32)
    target[:, :, 0] = np.linspace(0, 1, 12, dtype=np.float32)[None] * np.array([[90.0], [110.0], [0.0], [0.0]])
    target[2, 3, 0] = 15.0
    mask = np.ones((4, 12), bool)
    mask[2, 4:] = False
    mask[3] = False
    ego = np.zeros((4, 11), np.float32)
    ego[:, 0] = 20.0
    arrays = {"target": target, "target_mask": mask, "ego_state": ego}
    times = np.arange(1, 13) / 2.0
    assert braking_repeats(arrays, 1, 20.0, times, "S") is None
    assert braking_repeats(arrays, 5, 20.0, times, "S").tolist() == [5, 1, 5, 1]
    assert braking_repeats(arrays, 5, 5.0, times, "S").tolist() == [5, 5, 5, 1]
    with pytest.raises(ConfigError, match="train.rvq_repeat_braking: S has no ego_state array"):
        braking_repeats({"target": target, "target_mask": mask}, 5, 20.0, times, "S")
    with pytest.raises(ConfigError, match="rvq_repeat_braking.*no stage 1"):
        load_config(default_config_path("mlp.yaml"), RunConfig, ["train.rvq_repeat_braking=3"])
    with pytest.raises(ConfigError, match="braking_m"):
        _cfg("train.braking_m=0")
    # through training: the codebooks move with the weight (the option reaches stage 1)
    data = synthetic_samples(tmp_path / "a", 300, 64, seed=1)
    train(_cfg(), data, tmp_path / "plain")
    train(_cfg("train.rvq_repeat_braking=20", "train.braking_m=0.5"), data, tmp_path / "braking")
    plain, braking = (load_file(tmp_path / r / "model.safetensors") for r in ("plain", "braking"))
    assert not torch.equal(plain["rvq.decoder.0.weight"], braking["rvq.decoder.0.weight"])
    # a warm start skips stage 1 and keeps its run's codebooks whatever the weight says
    train(_cfg(f"train.init={tmp_path / 'braking'}", "train.rvq_repeat_braking=20", "train.steps=1"), data,
          tmp_path / "warm")
    warm = load_file(tmp_path / "warm" / "model.safetensors")
    assert torch.equal(warm["rvq.decoder.0.weight"], braking["rvq.decoder.0.weight"])
