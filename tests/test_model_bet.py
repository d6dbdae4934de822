"""BeT: deterministic k-means bins stored in the run, both lane changes sampled, exact reload."""

import numpy as np
import pytest
import torch
from safetensors.torch import load_file
from two_modes import check_reload, lane_shares, train_two_modes

from drivebet import Planner, load_samples
from drivebet.model.bet.model import kmeans


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return train_two_modes(tmp_path_factory.mktemp("bet"), "bet", ["train.steps=100"])


def test_kmeans_finds_separated_clusters_and_repeats_with_its_seed():
    pts = torch.tensor([[0.0, 0.0], [0.2, 0.0], [10.0, 10.0], [10.0, 10.4], [-5.0, 5.0], [-5.2, 5.0]])
    centres = kmeans(pts, 3, 10, torch.Generator().manual_seed(0))
    got = centres[centres[:, 0].argsort()]
    assert torch.allclose(got, torch.tensor([[-5.1, 5.0], [0.1, 0.0], [10.0, 10.2]]), atol=1e-5)
    again = kmeans(pts, 3, 10, torch.Generator().manual_seed(0))
    assert torch.equal(centres, again)


def test_bins_are_fitted_once_and_travel_with_the_weights(toy):
    data, run = toy
    planner = Planner.load(run)
    stored = load_file(str(run / "model.safetensors"))["centres"]
    assert torch.equal(planner.model.centres, stored)
    assert len(torch.unique(stored, dim=0)) == stored.shape[0] == 16          # configs/tiny/bet.yaml: 16 bins
    # the two manoeuvres sit in different bins: final lateral offsets of the centres take both signs
    y_end = planner.normalizer.untarget(stored.view(16, 12, 3))[:, -1, 1]
    assert (y_end > 2.0).any() and (y_end < -2.0).any()


def test_bet_samples_both_lane_changes(toy):
    left, right = lane_shares(Planner.load(toy[1]), toy[0])
    assert left > 0.25 and right > 0.25 and left + right > 0.9, (left, right)


def test_bet_reloads_to_identical_plans(toy):
    check_reload(*toy)
    plan = Planner.load(toy[1]).plan(load_samples(toy[0], split="test", limit=2), num_samples=4, seed=0)
    assert plan.codes.shape == (2, 4, 1) and plan.probs.shape == (2, 4) and (plan.probs > 0).all()


def test_same_seed_same_bins(tmp_path):
    _, run_a = train_two_modes(tmp_path / "a", "bet", ["train.steps=2"])
    _, run_b = train_two_modes(tmp_path / "b", "bet", ["train.steps=2"])
    a, b = load_file(str(run_a / "model.safetensors")), load_file(str(run_b / "model.safetensors"))
    assert all(np.array_equal(a[k].numpy(), b[k].numpy()) for k in a)
