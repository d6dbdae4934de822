"""minADE_K, minFDE_K, miss rate and diversity of sampled plans, by hand."""

import numpy as np

from eval.metrics import ade_fde, code_entropy, endpoint_diversity


def test_min_ade_and_min_fde_pick_the_best_of_k_plans():
    target = np.zeros((1, 2, 3))
    target[0, :, 0] = [10.0, 20.0]
    plans = np.repeat(target[:, None], 2, axis=1)
    plans[0, 0, :, 1] = [1.0, 3.0]        # errors 1, 3: ADE 2, FDE 3
    plans[0, 1, :, 1] = [2.0, 2.5]        # errors 2, 2.5: ADE 2.25, FDE 2.5
    ade, fde = ade_fde(plans, target, np.ones((1, 2), bool))
    np.testing.assert_allclose(ade, [[2.0, 2.25]])
    np.testing.assert_allclose(fde, [[3.0, 2.5]])
    assert ade.min(axis=1)[0] == 2.0 and fde.min(axis=1)[0] == 2.5   # different plans win each


def test_ade_and_fde_skip_invalid_waypoints():
    target = np.zeros((2, 3, 3))
    plans = np.zeros((2, 1, 3, 3))
    plans[:, 0, :, 0] = [[1.0, 900.0, 3.0], [1.0, 1.0, 900.0]]
    mask = np.array([[True, False, True], [True, True, False]])
    ade, fde = ade_fde(plans, target, mask)
    np.testing.assert_allclose(ade[:, 0], [2.0, 1.0])
    assert fde[0, 0] == 3.0 and np.isnan(fde[1, 0])   # no valid 6 s waypoint: no FDE


def test_endpoint_diversity_is_the_mean_pairwise_endpoint_distance():
    plans = np.zeros((1, 3, 2, 3))
    plans[0, :, -1, :2] = [[0.0, 0.0], [3.0, 4.0], [6.0, 8.0]]   # pairs 5, 10, 5
    np.testing.assert_allclose(endpoint_diversity(plans), [20.0 / 3.0])
    assert np.isnan(endpoint_diversity(plans[:, :1])[0])


def test_code_entropy_in_bits():
    assert code_entropy(np.array([[0, 0], [1, 1]])) == 1.0
    assert code_entropy(np.zeros(8, dtype=np.int64)) == 0.0
    assert abs(code_entropy(np.arange(4)) - 2.0) < 1e-12
