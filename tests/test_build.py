import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from synthetic import known_scene, write_known_log, write_log

from data_tools.build.config import BuildConfig, SplitConfig
from data_tools.build.pipeline import build_samples
from data_tools.build.split import kept_splits, split_scenes, train_only
from drivebet.cli import main
from drivebet.config import default_config_path
from drivebet.errors import DataError
from drivebet.samples import GT_TABLE, OPTIONAL_ARRAYS, SPLITS, STORED, GtView, load_samples, read_manifest

TINY = str(default_config_path("tiny/samples.yaml"))


def _build(logs, out, *extra):
    return main(["data", "build", "--config", TINY, "--logs", *map(str, logs), "--out", str(out), "--no-progress",
                 *extra])


def test_build_cli_splits_by_scene_with_manifest(known_log, tmp_path):
    out = tmp_path / "samples"
    assert _build([known_log], out) == 0
    m = read_manifest(out)
    scene_sets = [set(m["splits"][s]["scenes"]) for s in SPLITS]
    assert all(scene_sets) and set.union(*scene_sets) == {f"known-{i:03d}" for i in range(4)}
    assert sum(len(s) for s in scene_sets) == 4  # no scene in two splits
    ids = [s["scene_id"] for s in m["scenes"]]
    assert all(Path(s["log_dir"]).is_absolute() and Path(s["log_dir"]) == known_log.resolve() for s in m["scenes"])
    for split in SPLITS:
        a = load_samples(out, split)
        assert {ids[i] for i in np.unique(a["scene_index"])} == set(m["splits"][split]["scenes"])
        n_scenes = len(m["splits"][split]["scenes"])
        # 6 agents x 48 anchors (frames 0..235 have a full 6 s future in 300 frames) per scene
        assert len(a["command"]) == m["splits"][split]["n"] == 288 * n_scenes
        assert m["splits"][split]["commands"] == {"keep": 264 * n_scenes, "left": 12 * n_scenes,
                                                  "right": 12 * n_scenes}
        for key in ("ego_history", "ego_state", "objects", "target", "gt_boxes", "anchor_pose"):
            assert len(m["features"][key]) == a[key].shape[-1], key
    st = m["stats"]
    assert len(st["ego_state"]["mean"]) == 11 and len(st["objects"]["std"]) == 10
    assert np.array(st["target"]["mean"]).shape == (12, 3) and min(np.ravel(st["target"]["std"])) >= 1e-3
    assert m["config"]["observation"]["max_objects"] == 16


def test_same_seed_gives_identical_files(known_log, tmp_path):
    assert _build([known_log], tmp_path / "a") == 0
    assert _build([known_log], tmp_path / "b") == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert len(files) == 2 + 3 * (len(STORED) + len(OPTIONAL_ARRAYS) + len(GT_TABLE))   # + manifest, file list
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f


def test_split_scenes_is_deterministic_disjoint_and_fills_every_split():
    ids = [f"s{i:02d}" for i in range(20)]
    a = split_scenes(ids, SplitConfig(), seed=3)
    assert a == split_scenes(list(reversed(ids)), SplitConfig(), seed=3)
    assert [len(a[s]) for s in SPLITS] == [16, 2, 2]
    assert sorted(sum(a.values(), [])) == ids
    assert a != split_scenes(ids, SplitConfig(), seed=4)
    three = split_scenes(ids[:3], SplitConfig(), seed=0)
    assert [len(three[s]) for s in SPLITS] == [1, 1, 1]
    assert split_scenes(ids[:1], SplitConfig(), seed=0) == {"train": ["s00"], "val": [], "test": []}
    two = split_scenes(ids[:2], SplitConfig(train=0.5, val=0.5, test=0.0), seed=0)
    assert [len(two[s]) for s in SPLITS] == [1, 1, 0]


def test_kept_splits_keep_old_scenes_where_they_were(tmp_path):
    old = [f"s{i:02d}" for i in range(20)]
    a = split_scenes(old, SplitConfig(), seed=0)
    grown = old + [f"n{i:02d}" for i in range(30)]
    moved = split_scenes(grown, SplitConfig(), seed=0)          # ranks shift with n: old test scenes move
    assert any(s not in moved["test"] for s in a["test"]) or any(s not in moved["val"] for s in a["val"])
    (tmp_path / "manifest.json").write_text(json.dumps({"splits": {s: {"scenes": a[s]} for s in SPLITS}}))
    kept = split_scenes(grown, SplitConfig(), seed=0, fixed=kept_splits(tmp_path))
    for s in SPLITS:
        assert [x for x in kept[s] if x.startswith("s")] == a[s]
    new = split_scenes([f"n{i:02d}" for i in range(30)], SplitConfig(), seed=0)   # the new ones among themselves
    assert [[x for x in kept[s] if x.startswith("n")] for s in SPLITS] == [new[s] for s in SPLITS]
    assert [len(kept[s]) for s in SPLITS] == [16 + 24, 2 + 3, 2 + 3]
    (tmp_path / "bad.json").write_text(json.dumps({"splits": {"test": {"scenes": "s00"}}}))
    with pytest.raises(DataError, match=r"bad.json.*'splits.test.scenes'"):
        kept_splits(tmp_path / "bad.json")
    with pytest.raises(DataError, match=r"nothere.*missing"):
        kept_splits(tmp_path / "nothere")


def test_build_keep_splits_stores_the_key_only_when_set(known_log, tmp_path):
    build_samples([known_log], tmp_path / "a", BuildConfig(), progress=False)
    first = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert "keep_splits" not in first["config"]
    ids = sorted(sum((first["splits"][s]["scenes"] for s in SPLITS), []))
    assert split_scenes(ids, SplitConfig(), seed=5) != split_scenes(ids, SplitConfig(), seed=0)
    cfg = BuildConfig(keep_splits=str(tmp_path / "a"), seed=5)      # seed 5 alone splits otherwise
    build_samples([known_log], tmp_path / "b", cfg, progress=False)
    second = json.loads((tmp_path / "b" / "manifest.json").read_text())
    assert second["config"]["keep_splits"] == str(tmp_path / "a")
    assert {s: second["splits"][s]["scenes"] for s in SPLITS} == {s: first["splits"][s]["scenes"] for s in SPLITS}


def test_partial_futures_are_kept_masked_when_allowed(known_log, tmp_path):
    cfg = BuildConfig(min_future_s=3.0, splits=SplitConfig(1.0, 0.0, 0.0))
    full = BuildConfig(splits=SplitConfig(1.0, 0.0, 0.0))
    build_samples([known_log], tmp_path / "p", cfg, progress=False)
    build_samples([known_log], tmp_path / "f", full, progress=False)
    p, f = load_samples(tmp_path / "p"), load_samples(tmp_path / "f")
    assert f["target_mask"].all()
    n_valid = p["target_mask"].sum(axis=1)
    # anchors at frames 240..265 keep 11..6 valid waypoints (frame 299 is the last)
    assert len(p["command"]) == len(f["command"]) + 4 * 6 * 6 and n_valid.min() == 6
    partial = n_valid < 12
    assert np.all(p["target"][partial][~p["target_mask"][partial]] == 0)


def test_crashed_ego_future_is_excluded(tmp_path):
    meta, df = known_scene("crash-000")
    meta.crashed, meta.crash_frame, meta.recorded_ego = True, 150, 0
    write_log(tmp_path / "logs", [(meta, df)])
    build_samples([tmp_path / "logs"], tmp_path / "s", BuildConfig(), progress=False)
    a = load_samples(tmp_path / "s")
    t0 = a["anchor_t"][a["ego_id"] == 0]
    assert len(t0) and t0.max() == pytest.approx(8.5)  # the last anchor whose 6 s future ends before frame 150
    assert (a["anchor_t"][a["ego_id"] == 1]).max() == pytest.approx(23.5)


def test_anchor_caps(known_log, tmp_path):
    cfg = BuildConfig(max_anchors_per_ego=5, splits=SplitConfig(1.0, 0.0, 0.0))
    build_samples([known_log], tmp_path / "a", cfg, progress=False)
    a = load_samples(tmp_path / "a")
    assert len(a["command"]) == 4 * 6 * 5
    cfg = BuildConfig(max_anchors_per_scene=7, splits=SplitConfig(1.0, 0.0, 0.0))
    build_samples([known_log], tmp_path / "b", cfg, progress=False)
    assert np.bincount(load_samples(tmp_path / "b")["scene_index"]).tolist() == [7, 7, 7, 7]


def test_duplicate_scene_ids_across_logs_are_rejected(known_log, tmp_path):
    other = write_known_log(tmp_path / "other", n_scenes=1)
    with pytest.raises(DataError, match=r"scene id 'known-000' also appears"):
        build_samples([known_log, other], tmp_path / "s", BuildConfig(), progress=False)


def _corrupt(folder: Path, how: str) -> str:
    """Damage a known log; return the message expected on stderr (a regex)."""
    path = folder / "agents" / "known-001.parquet"
    if how == "missing column":
        pq.write_table(pq.read_table(path).drop(["speed"]), path)
        return r"known-001\.parquet: missing column 'speed'"
    if how == "nan":
        t = pq.read_table(path).to_pandas()
        t.loc[7, "yaw"] = np.nan
        pq.write_table(pa.Table.from_pandas(t, preserve_index=False), path)
        return r"known-001\.parquet: column 'yaw' row 7"
    if how == "truncated":
        data = path.read_bytes()
        path.write_bytes(data[: len(data) // 2])
        return r"known-001\.parquet: unreadable Parquet"
    if how == "bad dt":
        index = json.loads((folder / "scenes.json").read_text())
        index["scenes"][1]["dt"] = 0.04
        (folder / "scenes.json").write_text(json.dumps(index))
        (folder / "files.json").unlink()   # a sound index written by another tool: the build's own check tells
        return r"known-001 field 'dt' is 0.04"
    raise AssertionError(how)


@pytest.mark.parametrize("how", ["missing column", "nan", "truncated", "bad dt"])
def test_bad_input_fails_cleanly(tmp_path, capsys, how):
    logs = write_known_log(tmp_path / "logs", n_scenes=3)
    pattern = _corrupt(logs, how)
    out = tmp_path / "out" / "samples"
    assert _build([logs], out) == 2
    err = capsys.readouterr().err
    assert err.startswith("drivebet: error: ") and re.search(pattern, err), err
    assert not out.exists()
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())


def test_empty_folder_fails_cleanly(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert _build([tmp_path / "empty"], tmp_path / "samples") == 2
    assert "empty/scenes.json: missing" in capsys.readouterr().err
    assert not (tmp_path / "samples").exists()


def test_no_training_samples_is_an_error(tmp_path, capsys):
    write_known_log(tmp_path / "logs", n_scenes=1, n_frames=40)  # 4 s: no anchor has a 6 s future
    assert _build([tmp_path / "logs"], tmp_path / "samples") == 2
    assert "no training samples" in capsys.readouterr().err
    assert not (tmp_path / "samples").exists()


def test_gt_boxes_are_stored_once_per_scene_and_read_back_dense(known_log, tmp_path):
    out = tmp_path / "samples"
    assert _build([known_log], out) == 0
    m = read_manifest(out)
    assert m["version"] == 2 and "gt_table" in m["gt_layout"]
    for split in SPLITS:
        n_scenes = len(m["splits"][split]["scenes"])
        # per scene 6 agents x 60 steps of 5 frames (up to the last anchor's last waypoint, 235 + 60 = 295)
        assert m["splits"][split]["gt_rows"] == 6 * 60 * n_scenes and m["splits"][split]["gt_waypoints"] == 12
        assert np.load(out / split / "gt_table.npy").shape == (360 * n_scenes, 5)
        dense, lazy = load_samples(out, split), load_samples(out, split, mmap=True)
        assert dense["gt_boxes"].shape == (288 * n_scenes, 32, 12, 5) and dense["gt_boxes"].dtype == np.float32
        assert isinstance(lazy["gt_boxes"], GtView) and lazy["gt_boxes"].shape == dense["gt_boxes"].shape
        for key in ("gt_boxes", "gt_boxes_mask"):
            np.testing.assert_array_equal(lazy[key][5:17], dense[key][5:17])
            np.testing.assert_array_equal(lazy[key][7], dense[key][7])
            np.testing.assert_array_equal(lazy[key][[3, 1, 3]], dense[key][[3, 1, 3]])
            np.testing.assert_array_equal(lazy[key][2:9, 1, 4], dense[key][2:9, 1, 4])
            np.testing.assert_array_equal(np.asarray(lazy[key]), dense[key])
        assert not dense["gt_boxes"][~dense["gt_boxes_mask"]].any()
        assert load_samples(out, split, limit=3, keys=("gt_boxes",))["gt_boxes"].shape == (3, 32, 12, 5)
    # the known scene at t = 5 s, ego 0 at (175, 0) heading east: agent 3 drives 24 m/s from 25 m behind
    a = load_samples(out, "train")
    i = np.flatnonzero((a["ego_id"] == 0) & np.isclose(a["anchor_t"], 5.0))[0]
    np.testing.assert_allclose(a["gt_boxes"][i, 0, :, 0], -25.0 + 12.0 * np.arange(1, 13), atol=1e-4)
    assert a["gt_boxes_mask"][i].any(axis=1).tolist() == [True] * 4 + [False] * 28


def test_split_option_builds_every_scene_into_one_split(known_log, tmp_path, capsys):
    out = tmp_path / "samples"
    assert _build([known_log], out, "--split", "test") == 0
    m = read_manifest(out)
    assert m["splits"]["test"]["scenes"] == [f"known-{i:03d}" for i in range(4)]
    assert [m["splits"][s]["n"] for s in SPLITS] == [0, 0, 4 * 288]
    assert m["stats"] is None and m["config"]["splits"] == {"train": 0.0, "val": 0.0, "test": 1.0}
    assert len(load_samples(out, "train")["command"]) == 0
    # the same scenes as in a normal build give the same test samples
    assert _build([known_log], tmp_path / "normal") == 0
    normal = read_manifest(tmp_path / "normal")
    scene = normal["splits"]["test"]["scenes"][0]
    t_all, t_one = load_samples(out, "test"), load_samples(tmp_path / "normal", "test")
    ids = [s["scene_id"] for s in m["scenes"]]
    pick = t_all["scene_index"] == ids.index(scene)
    for key in ("objects", "target", "gt_boxes", "gt_boxes_mask", "command"):
        np.testing.assert_array_equal(t_all[key][pick], t_one[key])
    capsys.readouterr()
    # evaluation needs no train stats; training refuses with a clear error and writes no run
    assert main(["eval", "open-loop", "--data", str(out), "--split", "test", "--planner", "cv", "--out",
                 str(tmp_path / "report"), "--no-progress"]) == 0
    assert json.loads((tmp_path / "report" / "metrics.json").read_text())["n_samples"] == 4 * 288
    capsys.readouterr()
    run = tmp_path / "run"
    assert main(["train", "--config", str(default_config_path("tiny/mlp.yaml")), "--data", str(out),
                 "--out", str(run)]) == 2
    err = capsys.readouterr().err
    assert "manifest.json: field 'stats' is null" in err and "no train split" in err, err
    assert not run.exists()


def test_train_fraction_zero_is_allowed_and_keeps_no_train_scene():
    ids = [f"s{i:02d}" for i in range(10)]
    a = split_scenes(ids, SplitConfig(train=0.0, val=0.3, test=0.7), seed=1)
    assert [len(a[s]) for s in SPLITS] == [0, 3, 7]
    assert split_scenes(ids, SplitConfig(0.0, 0.0, 1.0), seed=1)["test"] == ids
    with pytest.raises(Exception, match="sum to 1"):
        SplitConfig(0.0, 0.0, 0.5)


def test_split_build_of_too_short_logs_says_no_samples(tmp_path, capsys):
    write_known_log(tmp_path / "logs", n_scenes=1, n_frames=40)
    assert _build([tmp_path / "logs"], tmp_path / "samples", "--split", "test") == 2
    assert "no samples (no ego candidate" in capsys.readouterr().err
    assert not (tmp_path / "samples").exists()


def test_gathering_only_agents_within_reach_changes_no_sample(monkeypatch):
    from data_tools.build import sample
    from data_tools.synthetic import random_scene
    from drivebet.observation import ObservationConfig

    meta, df = random_scene("far-000", n_agents=60, n_frames=300, seed=3)   # a 2 km road: many agents out of range
    cfg = BuildConfig(max_anchors_per_ego=20, observation=ObservationConfig(occlusion=True))
    near = sample.scene_samples(meta, df, 0, cfg, "far")
    dropped = sample._near_agents(*_first_batch_inputs(meta, df, cfg), 150.0)[0]
    assert (dropped >= 0).sum(axis=1).max() < 59                              # some agents really are left out
    real = sample._near_agents
    monkeypatch.setattr(sample, "_near_agents", lambda *a: real(*a[:-1], np.inf))
    every = sample.scene_samples(meta, df, 0, cfg, "far")
    assert len(near["command"]) > 100
    for key in near:
        assert near[key].tobytes() == every[key].tobytes(), key


def _first_batch_inputs(meta, df, cfg):
    from data_tools.build.anchors import scene_anchors

    dense, _, (frame, ego, _, _) = scene_anchors(meta, df, cfg, "far/agents/far-000.parquet")
    pose = dense.state[frame, ego, 0:3]
    return dense, dense.alive_columns(), frame, ego, pose


def test_dagger_scenes_go_to_train_and_leave_every_other_split_unchanged():
    ids = [f"s{i:02d}" for i in range(40)]
    dagger = [f"dagger-{i:03d}" for i in range(25)]
    base = split_scenes(ids, SplitConfig(), seed=3)
    mixed = split_scenes(ids + dagger, SplitConfig(), seed=3, train_only=dagger)
    assert mixed["val"] == base["val"] and mixed["test"] == base["test"]
    assert mixed["train"] == sorted(base["train"] + dagger)
    # without train_only the same scenes would reshuffle the base scenes' splits (what this guards against)
    assert split_scenes(ids + dagger, SplitConfig(), seed=3)["test"] != base["test"]


def test_dagger_branches_and_scripted_event_episodes_are_train_only():
    from drivebet.scenelog import Road, SceneMeta

    def meta(source, generator):
        return SceneMeta(scene_id="s", source=source, dt=0.1, n_frames=10, road=Road(lanes=[]), ego_candidates=[0],
                         generator=generator)

    assert train_only(meta("dagger", {}))
    assert train_only(meta("highway-env", {"events_seed": 7, "events": []}))  # recorded with events on, none fired
    assert not train_only(meta("highway-env", {"cut_in_seed": 3, "cutting_in": [2]}))  # MOBIL cut-ins alone: natural
    assert not train_only(meta("sumo", {}))
