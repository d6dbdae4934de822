import json

import numpy as np
import pytest

from drivebet.errors import DataError
from drivebet.sample_writer import write_samples
from drivebet.samples import ARRAYS, GT_INDEX, STORED, dense_gt, load_samples, read_manifest


def _arrays(n, rng):
    shapes = {"ego_history": (n, 4, 4), "ego_history_mask": (n, 4), "ego_state": (n, 10), "objects": (n, 8, 10),
              "objects_mask": (n, 8), "command": (n,), "target": (n, 12, 3), "target_mask": (n, 12),
              "gt_boxes": (n, 6, 12, 5), "gt_boxes_mask": (n, 6, 12), "scene_index": (n,), "ego_id": (n,),
              "anchor_t": (n,), "anchor_pose": (n, 3)}
    out = {k: rng.normal(size=shapes[k]).astype(dt) if dt.startswith("float") else
           (rng.random(shapes[k]) > 0.5).astype(dt) for k, (dt, _) in ARRAYS.items()}
    out["gt_boxes"][..., 2] = rng.uniform(-3.0, 3.0, shapes["gt_boxes_mask"])  # yaws inside [-pi, pi]
    out["gt_boxes"] *= out["gt_boxes_mask"][..., None]                          # the format: 0 where masked
    return out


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
    lazy = load_samples(tmp_path / "s", "train", mmap=True)
    np.testing.assert_array_equal(lazy["gt_boxes"][1:4], splits["train"]["gt_boxes"][1:4])
    np.testing.assert_array_equal(lazy["gt_boxes_mask"][-1], splits["train"]["gt_boxes_mask"][-1])
    m = read_manifest(tmp_path / "s")
    assert m["version"] == 2 and m["splits"]["test"]["gt_waypoints"] == 12
    # one table row per (sample, filled slot, waypoint): no dense (B, A, T, 5) array on disk
    filled = splits["test"]["gt_boxes_mask"].any(axis=2).sum()
    assert m["splits"]["test"]["gt_rows"] == 12 * filled
    assert sorted(p.stem for p in (tmp_path / "s" / "test").iterdir()) == sorted([*STORED, "gt_table", "gt_table_valid"])


def test_masked_boxes_read_back_as_zero_and_yaws_wrapped(tmp_path):
    a = _arrays(2, np.random.default_rng(3))
    a["gt_boxes_mask"][:] = False
    a["gt_boxes_mask"][0, 1, :4] = True
    a["gt_boxes"][0, 1, :] = [10.0, -2.0, 4.0, 4.5, 1.9]       # yaw 4 rad: read back as 4 - 2 pi
    write_samples(tmp_path / "s", {"test": a}, _manifest())
    got = load_samples(tmp_path / "s", "test")
    assert got["gt_boxes_mask"].sum() == 4
    np.testing.assert_allclose(got["gt_boxes"][0, 1, :4], [[10.0, -2.0, 4.0 - 2 * np.pi, 4.5, 1.9]] * 4, rtol=1e-6)
    assert not got["gt_boxes"][0, 1, 4:].any() and not got["gt_boxes"][1].any()


def test_dense_gt_transforms_table_rows_to_the_ego_frame():
    # a table of 2 steps x 2 agents in a scene frame; the ego at (10, 5) heading north (yaw pi/2)
    table = np.array([[10.0, 15.0, 1.6, 4.0, 2.0], [0.0, 5.0, -3.0, 5.0, 2.0],
                      [10.0, 25.0, 1.6, 4.0, 2.0], [0.0, 0.0, 0.0, 0.0, 0.0]], np.float32)
    valid = np.array([True, True, True, False])
    yaw = np.float32(np.pi / 2)
    index = {"gt_agents": np.array([[0, 1, -1]], np.int32), "gt_base": np.array([0]), "gt_step": np.array([2]),
             "gt_pose": np.array([[10.0, 5.0, yaw, np.cos(yaw), np.sin(yaw)]], np.float32)}
    boxes, mask = dense_gt(index, table, valid, 2)
    assert mask.tolist() == [[[True, True], [True, False], [False, False]]]
    # agent 0: 10 m then 20 m straight ahead, yaw 1.6 - pi/2; agent 1: 10 m to the left, yaw -3 - pi/2 + 2 pi
    np.testing.assert_allclose(boxes[0, 0], [[10.0, 0.0, 1.6 - np.pi / 2, 4.0, 2.0], [20.0, 0.0, 1.6 - np.pi / 2, 4.0, 2.0]],
                               atol=1e-5)
    np.testing.assert_allclose(boxes[0, 1, 0], [0.0, 10.0, 2 * np.pi - 3.0 - np.pi / 2, 5.0, 2.0], atol=1e-5)
    assert not boxes[0, 1, 1].any() and not boxes[0, 2].any()


def test_format_1_folders_are_read_and_unknown_versions_refused(tmp_path):
    a = _arrays(4, np.random.default_rng(4))
    (tmp_path / "v1" / "train").mkdir(parents=True)
    for k, v in a.items():
        np.save(tmp_path / "v1" / "train" / f"{k}.npy", v)
    manifest = {**_manifest(), "format": "drivebet-samples", "version": 1, "splits": {"train": {"n": 4}}}
    (tmp_path / "v1" / "manifest.json").write_text(json.dumps(manifest))
    got = load_samples(tmp_path / "v1", "train", mmap=True)
    for k in ARRAYS:
        np.testing.assert_array_equal(got[k], a[k])
    (tmp_path / "v1" / "manifest.json").write_text(json.dumps({**manifest, "version": 7}))
    with pytest.raises(DataError, match=r"manifest\.json: field 'version' is 7; this drivebet reads samples format "
                                        r"versions \[1, 2\]"):
        load_samples(tmp_path / "v1", "train")


def test_gt_index_outside_the_table_is_named(tmp_path):
    write_samples(tmp_path / "s", {"train": _arrays(4, np.random.default_rng(5))}, _manifest())
    f = tmp_path / "s" / "train" / "gt_base.npy"
    base = np.load(f)
    base[2] += 10_000
    np.save(f, base)
    with pytest.raises(DataError, match=r"train/gt_base\.npy: sample 2 reads rows outside gt_table\.npy"):
        load_samples(tmp_path / "s", "train")
    assert set(load_samples(tmp_path / "s", "train", keys=("target",))) == {"target"}  # GT not read: no error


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
    for name in ("objects", "gt_table", *GT_INDEX):
        f = tmp_path / "s" / "train" / f"{name}.npy"
        data = f.read_bytes()
        f.write_bytes(data[:100])
        with pytest.raises(DataError, match=rf"{name}\.npy: unreadable"):
            load_samples(tmp_path / "s", "train")
        f.write_bytes(data)
