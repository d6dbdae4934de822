"""Fast paths of the scene-log reader and the sample builder against their straightforward forms."""

import numpy as np
import pytest
from synthetic import known_scene

from data_tools.build.scene import _unique_ids
from drivebet.errors import DataError
from drivebet.scenelog import validate_agents


def test_unique_ids_equal_numpy_unique_for_dense_and_sparse_ids():
    rng = np.random.default_rng(0)
    for ids in (rng.integers(0, 300, 5000), rng.integers(0, 2**31 - 1, 400), np.zeros(0, np.int64),
                np.array([7, 7, 3, 12, 3])):
        ref_ids, ref_inv = np.unique(ids, return_inverse=True)
        got_ids, got_inv = _unique_ids(ids.astype(np.int64))
        assert got_ids.tolist() == ref_ids.tolist() and got_inv.tolist() == ref_inv.tolist()


def _frame() -> tuple:
    meta, df = known_scene("parts-000")
    return meta, df.reset_index(drop=True)


@pytest.mark.parametrize(("column", "value", "problem"), [
    ("x", np.nan, "NaN or inf"), ("yaw", 2e3, "outside"), ("width", 0.0, "outside"),
    ("agent_type", 5, "outside"), ("lane_id", -3, "outside"), ("frame", 10**6, "outside"),
])
def test_a_bad_value_is_named_at_its_row(column, value, problem):
    meta, df = _frame()
    row = len(df) // 3
    bad = df.copy()
    bad[column] = bad[column].astype(np.float64 if isinstance(value, float) else np.int64)
    bad.loc[row, column] = value
    with pytest.raises(DataError, match=rf"where: column '{column}' row {row} is .*{problem}"):
        validate_agents(bad, "where", meta.n_frames)


def test_a_repeated_key_is_named_in_sorted_and_shuffled_tables():
    meta, df = _frame()
    assert validate_agents(df, "where", meta.n_frames) is not None
    bad = df.copy()
    bad.loc[9, ["frame", "agent_id"]] = bad.loc[8, ["frame", "agent_id"]].to_numpy()
    with pytest.raises(DataError, match=r"where: row 9 repeats \(frame, agent_id\)"):
        validate_agents(bad, "where", meta.n_frames)
    shuffled = bad.sample(frac=1.0, random_state=2).reset_index(drop=True)
    second = int(np.flatnonzero(shuffled.duplicated(["frame", "agent_id"]).to_numpy())[0])
    with pytest.raises(DataError, match=rf"where: row {second} repeats"):
        validate_agents(shuffled, "where", meta.n_frames)


def test_block_statistics_have_the_bits_of_whole_array_numpy():
    from data_tools.build import stats

    rng = np.random.default_rng(5)
    n = 3 * stats.STATS_ROWS + 17
    for shape in ((n, 4), (n, 16, 10), (n, 12, 3), (n, 3, 20, 2), (n, 6, 2)):
        x = (rng.normal(size=shape) * 10.0 ** rng.uniform(-4, 4, size=shape)).astype(np.float32)
        x[rng.random(shape) < 0.1] = -0.0
        mask = rng.random(shape[:-1]) < 0.7
        v = x[mask].astype(np.float64)
        got = stats._stats(x, mask)
        assert got["mean"] == v.mean(axis=0).tolist()
        assert got["std"] == np.maximum(v.std(axis=0), 1e-3).tolist()
        m, w = mask[..., None], x.astype(np.float64)
        count = np.maximum(m.sum(axis=0), 1)
        mean = (w * m).sum(axis=0) / count
        got = stats._position_stats(x, mask, 0.1)
        assert got["mean"] == mean.tolist()
        assert got["std"] == np.maximum(np.sqrt((((w - mean) ** 2) * m).sum(axis=0) / count), 0.1).tolist()


def test_near_agents_keep_the_alive_order_of_a_loop():
    from data_tools.build import sample
    from data_tools.build.anchors import scene_anchors
    from data_tools.build.config import BuildConfig
    from data_tools.synthetic import random_scene

    meta, df = random_scene("near-000", n_agents=60, n_frames=200, seed=4)
    cfg = BuildConfig(max_anchors_per_ego=5)
    dense, _, (frame, ego, _, _) = scene_anchors(meta, df, cfg, "near/agents/near-000.parquet")
    pose = dense.state[frame, ego, 0:3]
    alive = dense.alive_columns()
    cols, rel = sample._near_agents(dense, alive, frame, ego, pose, 150.0)
    assert (cols >= 0).sum(axis=1).max() < (alive[frame] >= 0).sum(axis=1).max()   # some are far
    for i in range(len(frame)):
        ref = []
        for c in alive[frame[i]]:
            if c < 0 or c == ego[i]:
                continue
            dx, dy = dense.state[frame[i], c, 0:2] - pose[i, 0:2]
            x = np.cos(pose[i, 2]) * dx + np.sin(pose[i, 2]) * dy
            y = -np.sin(pose[i, 2]) * dx + np.cos(pose[i, 2]) * dy
            if np.hypot(x, y) <= 150.0:
                ref.append((c, x, y))
        n = len(ref)
        assert cols[i, :n].tolist() == [c for c, _, _ in ref] and (cols[i, n:] == -1).all()
        np.testing.assert_allclose(rel[i, :n], np.array([[x, y] for _, x, y in ref]).reshape(n, 2), atol=1e-9)
        assert (rel[i, n:] == 0).all()


def test_kept_freed_memory_is_reused_without_page_faults():
    import subprocess
    import sys

    code = """
import resource, numpy as np
from drivebet.memory import keep_freed_memory
def faults():
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(40):                      # temporaries of 1 to 4 MB, freed together
        blocks = [np.ones(2**20 // 8 * (1 + k)) for k in range(4)]
        del blocks
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
default = faults()
kept = keep_freed_memory()
print(kept, default, faults())
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    if out[0] != "True":
        pytest.skip("not glibc: malloc settings unchanged")
    default, kept = int(out[1]), int(out[2])
    assert default > 20_000 and kept < 5_000     # 40 x 2560 pages faulted in afresh, then reused


def test_kept_freed_memory_stops_numpy_asking_for_huge_pages():
    import subprocess
    import sys

    code = """
import resource, numpy as np
from drivebet.memory import _numpy_huge_pages, keep_freed_memory
keep_freed_memory()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.zeros(64 * 2**20 // 8)
a[:] = 1.0                                     # a fresh 64 MB array, touched
print(_numpy_huge_pages(True), resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.split()
    if out[0] == "None":
        pytest.skip("this numpy has no huge-page switch")
    assert out[0] == "False"                     # the builder's setting: off
    assert int(out[1]) >= 16_000                 # 16384 pages of 4 kB faulted in, not 32 huge pages


def test_gt_index_check_names_the_first_sample_a_slot_by_slot_check_finds():
    from drivebet.samples import check_gt_index

    rng = np.random.default_rng(7)
    B, A, T, rows = 400, 8, 12, 5000
    for trial in range(30):
        agents = np.where(rng.random((B, A)) < 0.6, rng.integers(0, 40, (B, A)), -1).astype(np.int32)
        base = rng.integers(0, 4500, B).astype(np.int64)
        step = rng.integers(0, 40, B).astype(np.int64)
        if trial % 3:                                   # a few samples read below row 0 or past the end
            hit = rng.integers(0, B, 3)
            base[hit] = np.where(rng.random(3) < 0.5, -45, rows - 5)
        filled = agents >= 0
        first = base[:, None] + agents
        bad = filled & ((first < 0) | (first + step[:, None] * (T - 1) >= rows))
        index = {"gt_agents": agents, "gt_base": base, "gt_step": step}
        assert bad.any() == bool(trial % 3) or not filled[hit].any()
        if bad.any():
            with pytest.raises(DataError, match=rf"w/gt_base\.npy: sample {np.argwhere(bad)[0, 0]} reads rows"):
                check_gt_index(index, rows, T, "w")
        else:
            check_gt_index(index, rows, T, "w")


def test_scenes_on_an_identical_road_share_one_geometry():
    from data_tools.build.scene import road_geometry
    from drivebet.scenelog import Lane, Road

    def road(y: float) -> Road:
        return Road([Lane(i, np.array([[0.0, y + 4.0 * i], [300.0, y + 4.0 * i]]), 4.0) for i in range(2)])

    a, b, c = road_geometry(road(0.0)), road_geometry(road(0.0)), road_geometry(road(1e-9))
    assert a is b and c is not a
    assert c.project(np.array([[10.0, 1e-9]]))["lateral"][0] == 0.0


def test_split_writer_files_hold_what_assignment_into_arrays_gives(tmp_path):
    from drivebet.sample_writer import SplitWriter

    shapes = {"ego_history": (4, 4), "command": (), "gt_agents": (3,), "gt_step": (), "lanes_ahead": (3, 2, 2)}
    n, rng = 11, np.random.default_rng(5)
    w = SplitWriter(tmp_path, "train", n, shapes)
    ref = {k: np.zeros((n, *shape), dtype=w.spec[k][0]) for k, shape in shapes.items()}
    done = 0
    for m in (4, 0, 7):
        batch = {"ego_history": rng.normal(size=(m, 4, 4)),                  # float64 -> float32
                 "command": rng.integers(0, 3, m),                             # int64 -> stored dtype
                 "gt_agents": rng.integers(-1, 40, (m, 3)).astype(np.int32)[:, ::-1],  # not contiguous
                 "gt_step": np.full(m, 7, np.int64),
                 "lanes_ahead": rng.normal(size=(m, 1, 2, 2)).astype(np.float32)}  # broadcast over rows
        w.append(batch)
        for k in shapes:
            ref[k][done:done + m] = batch[k]
        done += m
    arrays = w.close()
    for k in shapes:
        assert isinstance(arrays[k], np.memmap) and arrays[k].dtype == ref[k].dtype
        assert np.array_equal(arrays[k], ref[k]) and np.array_equal(np.load(tmp_path / "train" / f"{k}.npy"), ref[k])
    with pytest.raises(DataError, match="12 samples written, 11 allocated"):
        SplitWriter(tmp_path, "val", 11, shapes).append({k: np.zeros((12, *s)) for k, s in shapes.items()})
    short = SplitWriter(tmp_path, "test", 3, shapes)
    short.append({k: np.zeros((2, *s)) for k, s in shapes.items()})
    with pytest.raises(DataError, match="2 samples written, 3 allocated"):
        short.close()
    empty = SplitWriter(tmp_path, "none", 0, shapes).close()
    assert {k: (v.shape, v.dtype) for k, v in empty.items()} == {k: (r[:0].shape, r.dtype) for k, r in ref.items()}


def test_dense_scene_rows_and_positions_are_numpy_indexing():
    from data_tools.build.scene import DenseScene

    rng = np.random.default_rng(9)
    F, N = 40, 13
    state = rng.normal(size=(F, N, 8))
    dense = DenseScene(np.arange(N), state, np.zeros((F, N), np.int8), np.zeros((F, N), np.int32), np.ones((F, N), bool))
    frame, col = rng.integers(0, F, (50, 1)), rng.integers(0, N, (50, 7))
    assert np.array_equal(dense.rows(frame, col), state[frame, col])
    assert np.array_equal(dense.xy(frame, col), state[frame, col, 0:2])
    assert dense.xy(frame[:, 0], col[:, 0]).shape == (50, 2)
