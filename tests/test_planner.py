"""Planner.load/plan on a trained tiny run: shapes, determinism, save -> load fidelity, errors."""

import json

import numpy as np
import pytest

from drivebet import Planner, load_samples
from drivebet.config import default_config_path, load_config
from drivebet.errors import DataError
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples

WAYPOINT = {"1s": 1, "2s": 3, "3s": 5, "4s": 7, "5s": 9, "6s": 11}


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("planner")
    data = synthetic_samples(root / "samples", 1500, 200, seed=3)
    out = {"data": data}
    for kind in ("vqbet", "mlp"):
        cfg = load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig,
                          ["train.steps=100", "train.rvq_steps=100"])
        train(cfg, data, root / kind)
        out[kind] = root / kind
    return out


def test_plan_shapes_codes_and_probabilities(runs):
    obs = load_samples(runs["data"], split="test", limit=8)
    plan = Planner.load(runs["vqbet"]).plan(obs, num_samples=4, seed=0)
    assert plan.trajectories.shape == (8, 4, 12, 3) and plan.trajectories.dtype == np.float32
    assert plan.codes.shape == (8, 4, 2) and plan.codes.dtype == np.int64
    assert plan.probs.shape == (8, 4) and plan.probs.dtype == np.float32
    assert ((plan.codes >= 0) & (plan.codes < 8)).all()
    assert ((plan.probs > 0) & (plan.probs <= 1)).all()


def test_greedy_is_deterministic_and_seeded_sampling_reproducible(runs):
    obs = load_samples(runs["data"], split="test", limit=16)
    planner = Planner.load(runs["vqbet"])
    a = planner.plan(obs, num_samples=3, greedy=True)
    b = planner.plan(obs, num_samples=3, greedy=True)
    assert np.array_equal(a.trajectories, b.trajectories)
    assert np.array_equal(a.trajectories[:, 0], a.trajectories[:, 2])
    s1 = planner.plan(obs, num_samples=8, temperature=2.0, seed=5)
    s2 = planner.plan(obs, num_samples=8, temperature=2.0, seed=5)
    s3 = planner.plan(obs, num_samples=8, temperature=2.0, seed=6)
    assert np.array_equal(s1.trajectories, s2.trajectories) and np.array_equal(s1.codes, s2.codes)
    assert not np.array_equal(s1.codes, s3.codes)


def test_loaded_planner_reproduces_the_validation_l2_measured_in_training(runs):
    best = json.loads((runs["vqbet"] / "best.json").read_text())
    val = load_samples(runs["data"], split="val")
    plan = Planner.load(runs["vqbet"]).plan(val, greedy=True)
    err = np.linalg.norm(plan.trajectories[:, 0, :, :2] - val["target"][..., :2], axis=-1) * val["target_mask"]
    per_step = err.sum(0) / val["target_mask"].sum(0)
    for name, k in WAYPOINT.items():
        assert per_step[k] == pytest.approx(best[f"l2_{name}"], rel=1e-4, abs=1e-4)


def test_extra_keys_are_ignored_and_wrong_feature_dims_rejected(runs):
    obs = load_samples(runs["data"], split="test", limit=4)
    planner = Planner.load(runs["vqbet"])
    base = planner.plan(obs, greedy=True).trajectories
    only_obs = {k: obs[k] for k in ("ego_history", "ego_history_mask", "ego_state", "objects", "objects_mask",
                                    "command")}
    assert np.array_equal(planner.plan(only_obs, greedy=True).trajectories, base)
    bad = dict(obs, objects=obs["objects"][..., :-1])
    with pytest.raises(DataError, match="object_features"):
        planner.plan(bad)


def test_mlp_baseline_loads_through_the_same_api(runs):
    obs = load_samples(runs["data"], split="test", limit=5)
    planner = Planner.load(runs["mlp"])
    plan = planner.plan(obs, num_samples=3)
    assert planner.name == "mlp"
    assert plan.trajectories.shape == (5, 3, 12, 3) and plan.codes is None and plan.probs is None
    assert np.isfinite(plan.trajectories).all()


def test_run_folder_without_weights_is_a_clear_error(tmp_path):
    with pytest.raises(DataError, match="config.json"):
        Planner.load(tmp_path)


def test_training_log_shows_both_codebooks_in_use_and_val_l2_falling(runs):
    records = [json.loads(line) for line in (runs["vqbet"] / "log.jsonl").read_text().splitlines()]
    steps = [r for r in records if "split" not in r]
    assert [r["step"] for r in steps] == list(range(1, 201))
    last_rvq = [r for r in steps if r["stage"] == 1][-1]
    assert last_rvq["usage0"] > 0.5 and last_rvq["usage1"] > 0.5
    val = [r for r in records if r.get("split") == "val" and r["stage"] == 2]
    assert len(val) == 2 and val[-1]["l2_avg"] < val[0]["l2_avg"]
    assert all(k in steps[-1] for k in ("loss", "lr", "grad_norm", "code0_loss", "code1_loss", "offset_loss"))
