"""Vectorised parts of the observation builder against their straightforward forms."""

import numpy as np

from drivebet.lane_features import _nearest_point


def test_nearest_chain_point_is_the_first_argmin_of_the_squared_distances():
    rng = np.random.default_rng(0)
    B, J, P = 300, 31, 2000
    # chains 10 m apart along gently curving lanes, some bent back on themselves, some with repeated points
    heading = rng.normal(0.0, 0.3, (B, 1)) + np.cumsum(rng.normal(0.0, 0.15, (B, J)), axis=1)
    heading[:20] += np.linspace(0.0, 2.5 * np.pi, J)                     # loops: far-apart points close in x
    cx, cy = np.cumsum(10.0 * np.cos(heading), axis=1) - 100.0, np.cumsum(10.0 * np.sin(heading), axis=1)
    cx[:10, 5], cy[:10, 5] = cx[:10, 4], cy[:10, 4]                     # ties go to the first
    b = rng.integers(0, B, P)
    k = rng.integers(0, J, P)
    x = cx[b, k] + rng.normal(0.0, 4.0, P)
    y = cy[b, k] + rng.normal(0.0, 4.0, P)
    x[:30], y[:30] = cx[b[:30], 4], cy[b[:30], 4]                         # exactly on a point
    ref = np.argmin((x[:, None] - cx[b]) ** 2 + (y[:, None] - cy[b]) ** 2, axis=1)
    assert _nearest_point(x, y, cx, cy, b).tolist() == ref.tolist()
    assert _nearest_point(x[:40], y[:40], cx, cy, b[:40]).tolist() == ref[:40].tolist()   # few pairs: every pair
    assert _nearest_point(x[:0], y[:0], cx, cy, b[:0]).tolist() == []


def test_gather_is_take_along_axis_on_axis_1():
    from drivebet.perception import _gather

    rng = np.random.default_rng(2)
    B, N = 37, 11
    idx = np.argsort(rng.random((B, N)), axis=1)[:, :6]
    for a in (rng.random((B, N)) < 0.5, rng.normal(size=(B, N, 2)), rng.normal(size=(B, N, 7))[:, :, ::2]):
        ref = np.take_along_axis(a, idx.reshape(idx.shape + (1,) * (a.ndim - 2)), axis=1)
        got = _gather(a, idx)
        assert got.dtype == ref.dtype and np.array_equal(got, ref)
    assert _gather(rng.normal(size=(B, 0, 3)), np.zeros((B, 0), np.int64)).shape == (B, 0, 3)
