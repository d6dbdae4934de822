import numpy as np
import pytest

from drivebet.errors import DataError
from drivebet.samples import ARRAYS, load_samples, write_samples


def _arrays(n, rng):
    shapes = {"ego_history": (n, 4, 4), "ego_history_mask": (n, 4), "ego_state": (n, 10), "objects": (n, 8, 10),
              "objects_mask": (n, 8), "command": (n,), "target": (n, 12, 3), "target_mask": (n, 12),
              "gt_boxes": (n, 6, 12, 5), "gt_boxes_mask": (n, 6, 12), "scene_index": (n,), "ego_id": (n,),
              "anchor_t": (n,), "anchor_pose": (n, 3)}
    return {k: rng.normal(size=shapes[k]).astype(dt) if dt.startswith("float") else
            (rng.random(shapes[k]) > 0.5).astype(dt) for k, (dt, _) in ARRAYS.items()}


def _manifest():
    return {"features": {}, "config": {}, "scenes": [], "stats": {}}


def test_write_then_load_is_identical(tmp_path):
    rng = np.random.default_rng(0)
    splits = {"train": _arrays(5, rng), "test": _arrays(3, rng)}
    write_samples(tmp_path / "s", splits, _manifest())
    got = load_samples(tmp_path / "s", "test")
    for k in ARRAYS:
        np.testing.assert_array_equal(got[k], splits["test"][k])
    assert load_samples(tmp_path / "s", "train", limit=2)["target"].shape == (2, 12, 3)


def test_nan_array_is_refused_and_nothing_is_left(tmp_path):
    a = _arrays(4, np.random.default_rng(1))
    a["target"][2, 3, 1] = np.nan
    with pytest.raises(DataError, match=r"array 'target' has NaN/inf at sample 2"):
        write_samples(tmp_path / "s", {"train": a}, _manifest())
    assert list(tmp_path.iterdir()) == []


def test_truncated_array_and_missing_split_are_named(tmp_path):
    write_samples(tmp_path / "s", {"train": _arrays(4, np.random.default_rng(2))}, _manifest())
    with pytest.raises(DataError, match="no split 'val'"):
        load_samples(tmp_path / "s", "val")
    f = tmp_path / "s" / "train" / "objects.npy"
    f.write_bytes(f.read_bytes()[:200])
    with pytest.raises(DataError, match=r"objects\.npy: unreadable"):
        load_samples(tmp_path / "s", "train")
