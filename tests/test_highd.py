"""highD import: frame conventions by hand, 25 -> 10 Hz resampling, the round trip scene -> highD CSVs ->
scene log on both carriageways, scene windows, and the pipeline on imported logs."""

import json

import numpy as np
import pandas as pd
import pytest
from synthetic import AgentSpec, known_scene, scene_from_specs

from data_tools.highd.convert import HighDImportConfig, resample_plan
from data_tools.highd.fixture import write_highd_fixture
from data_tools.highd.format import recording_paths
from data_tools.highd.importer import import_highd
from data_tools.highway.record import HighwayRecordConfig, record_episode
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.road import RoadGeometry, wrap_angle
from drivebet.scenelog import read_scene_log

TINY = default_config_path("tiny")


def _imported(folder):
    """All rows of an imported folder with absolute recording time, and its scenes."""
    scenes, tables = read_scene_log(folder)
    parts = []
    for m in scenes:
        df = tables[m.scene_id].copy()
        df["t_rec"] = np.round(m.generator["t0_s"] + df["frame"] * 0.1, 6)
        parts.append(df)
    return scenes, pd.concat(parts, ignore_index=True)


def _round_trip(meta, agents, tmp_path):
    """Write the scene as highD recording 1, import it; return (fixture, scenes, imported rows)."""
    fx = write_highd_fixture(meta, agents, tmp_path / "highd", 1)
    import_highd(tmp_path / "highd", tmp_path / "logs", progress=False)
    scenes, rows = _imported(tmp_path / "logs")
    return fx, scenes, rows


def _check_round_trip(meta, agents, fx, scenes, rows):
    src_geom, geom = RoadGeometry(meta.road), RoadGeometry(scenes[0].road)
    n_tracks = agents["agent_id"].nunique()
    for direction in (1, 2):
        src = agents.assign(id=fx.track_id(direction, agents["agent_id"]), t_rec=np.round(agents["t"], 6))
        got = rows[rows["agent_id"].isin(src["id"])]
        both = src.merge(got, left_on=["id", "t_rec"], right_on=["agent_id", "t_rec"], suffixes=("_s", ""))
        # only the first / last 10 Hz frame of a track may fall outside its 25 Hz samples
        assert len(src) - 2 * n_tracks <= len(both) == len(got) <= len(src)
        x, y, yaw = fx.world(direction, both["x_s"], both["y_s"], both["yaw_s"])
        assert np.abs(both["x"] - x).max() < 0.01 and np.abs(both["y"] - y).max() < 0.01
        assert np.abs(wrap_angle(both["yaw"] - yaw)).max() < 0.01
        assert (both["length"] == both["length_s"]).all() and (both["width"] == both["width_s"]).all()
        assert (both["agent_type"] == both["agent_type_s"]).all()
        assert np.abs(both["speed"] - both["speed_s"]).max() < 0.01
        # the same lane index (0 = rightmost in the direction of travel) on both roads, every row whose centre
        # is not on a marking (there either lane is right); the lane column is the lane under the centre
        p_src = src_geom.project(both[["x_s", "y_s"]].to_numpy(), both["yaw_s"].to_numpy())
        p_got = geom.project(both[["x", "y"]].to_numpy(), both["yaw"].to_numpy())
        clear = np.abs(p_src["lateral"]) < 0.5 * p_src["width"] - 1e-3
        assert clear.mean() > 0.99 and (p_got["n_lanes"] == p_src["n_lanes"]).all()
        assert (p_got["lane_index"] == p_src["lane_index"])[clear].all()
        assert (both["lane_id"].to_numpy() == p_got["lane_id"])[clear].all()


def test_round_trip_of_the_known_scene_on_both_carriageways(tmp_path):
    meta, agents = known_scene()
    fx, scenes, rows = _round_trip(meta, agents, tmp_path)
    assert [m.scene_id for m in scenes] == ["highd-01-000"] and scenes[0].source == "highd"
    assert scenes[0].ego_candidates == list(range(1, 13))    # every track of both carriageways
    _check_round_trip(meta, agents, fx, scenes, rows)
    # the ego's left change (lane 0 -> 1) is a left change on the upper carriageway too: laneId 2 -> 3
    tm = pd.read_csv(fx.paths["tracks"])
    assert tm.loc[tm["id"] == 1, "laneId"].iloc[[0, -1]].tolist() == [8, 7]     # lower: bottom lane first
    assert tm.loc[tm["id"] == 7, "laneId"].iloc[[0, -1]].tolist() == [2, 3]     # upper: top lane first


def _through_25hz(agents):
    """What linear 10 -> 25 -> 10 Hz resampling makes of 10 Hz tracks: even frames unchanged, an odd frame
    k the mean of the 25 Hz samples 0.02 s around it = 0.1 p[k-1] + 0.8 p[k] + 0.1 p[k+1]."""
    df = agents.sort_values(["agent_id", "frame"]).copy()
    odd = (df["frame"] % 2 == 1).to_numpy()
    for c in ("x", "y", "vx", "vy"):
        g = df.groupby("agent_id")[c]
        mixed = 0.1 * g.shift(1) + 0.8 * df[c] + 0.1 * g.shift(-1)
        df[c] = np.where(odd, mixed, df[c])
    df["yaw"], df["speed"] = np.arctan2(df["vy"], df["vx"]), np.hypot(df["vx"], df["vy"])
    return df.dropna(subset=["x"])


def test_round_trip_of_a_highway_env_episode(tmp_path):
    cfg = load_config(TINY / "highway.yaml", HighwayRecordConfig)
    meta, agents = record_episode(cfg, 0, 0)
    fx, scenes, rows = _round_trip(meta, agents, tmp_path)
    # highway-env starts a lane change with a 0.17 rad yaw step within one 0.1 s frame: a kink that no 25 Hz
    # curve through the 10 Hz points can hand back within 1 cm (here 4.2 cm), so the 10 Hz source is compared
    # with what exact linear resampling makes of it (smooth motion, as in the known scene, stays within 1 cm)
    _check_round_trip(meta, _through_25hz(agents), fx, scenes, rows)


def test_fixture_writes_highd_column_layout_and_units(tmp_path):
    meta, agents = known_scene()
    fx = write_highd_fixture(meta, agents, tmp_path, 7)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["07_recordingMeta.csv", "07_tracks.csv",
                                                          "07_tracksMeta.csv"]
    rec = pd.read_csv(fx.paths["recording_meta"])
    assert list(rec.columns[-2:]) == ["upperLaneMarkings", "lowerLaneMarkings"] and rec["frameRate"][0] == 25
    assert rec["upperLaneMarkings"][0] == "8.000;11.500;15.000;18.500"          # 3 lanes of 3.5 m from TOP
    assert rec["lowerLaneMarkings"][0] == "21.500;25.000;28.500;32.000"         # 3 m median below
    tracks = pd.read_csv(fx.paths["tracks"])
    assert list(tracks.columns[:8]) == ["frame", "id", "x", "y", "width", "height", "xVelocity", "yVelocity"]
    assert set(tracks["laneId"]) == {2, 3, 4, 6, 7, 8} and tracks["frame"].min() == 1   # no lane 1 or 5 (median)
    ego = tracks[tracks["id"] == 1].iloc[0]   # agent 0 at t = 0: centre (50, 0) world, 4.5 x 1.9 m, 25 m/s east
    x0 = fx.x0
    assert ego["x"] == pytest.approx(50.0 - x0 - 2.25) and ego["y"] == pytest.approx(30.25 - 0.95)
    assert (ego["width"], ego["height"], ego["xVelocity"], ego["precedingId"]) == (4.5, 1.9, 25.0, 2)
    assert ego["dhw"] == pytest.approx(30.0 - 4.5)                               # bumper to bumper
    twin = tracks[tracks["id"] == 7].iloc[0]  # its rotated copy drives towards -x on the upper carriageway
    assert twin["xVelocity"] == -25.0 and twin["laneId"] == 2


def _write_csvs(root, tracks, tracks_meta, upper="8.0;11.5;15.0", lower="18.0;21.5;25.0", rate=25):
    root.mkdir(parents=True, exist_ok=True)
    p = recording_paths(root, 1)
    pd.DataFrame([{"id": 1, "frameRate": rate, "locationId": 3, "speedLimit": -1, "upperLaneMarkings": upper,
                   "lowerLaneMarkings": lower}]).to_csv(p["recording_meta"], index=False)
    pd.DataFrame(tracks_meta).to_csv(p["tracks_meta"], index=False)
    pd.DataFrame(tracks).to_csv(p["tracks"], index=False)
    return p


def _track(tid, frames, x, y, w, h, vx, vy, lane):
    return [{"frame": f, "id": tid, "x": x[i], "y": y[i], "width": w, "height": h, "xVelocity": vx[i],
             "yVelocity": vy[i], "laneId": lane[i] if isinstance(lane, list) else lane} for i, f in enumerate(frames)]


def _meta(tid, frames, w, h, direction, cls="Car"):
    return {"id": tid, "width": w, "height": h, "initialFrame": frames[0], "finalFrame": frames[-1],
            "numFrames": len(frames), "class": cls, "drivingDirection": direction}


def test_frame_conventions_and_resampling_against_hand_computed_rows(tmp_path):
    # track 1, lower carriageway (towards +x), frames 1..6 = t 0 .. 0.2 s; track 2, upper (towards -x), a truck
    f = [1, 2, 3, 4, 5, 6]
    t1 = _track(1, f, [10.0, 11.0, 12.0, 13.0, 14.0, 15.0], [19.0, 19.1, 19.2, 19.3, 19.4, 19.5], 4.0, 2.0,
                [25.0] * 6, [2.5] * 6, [5, 5, 5, 6, 6, 6])
    t2 = _track(2, f, [300.0 - 2 * i for i in range(6)], [9.0] * 6, 12.0, 2.5, [-50.0] * 6, [-1.0] * 6, 2)
    _write_csvs(tmp_path / "in", t1 + t2, [_meta(1, f, 4.0, 2.0, 2), _meta(2, f, 12.0, 2.5, 1, "Truck")])
    import_highd(tmp_path / "in", tmp_path / "out", progress=False)
    (meta,), tables = read_scene_log(tmp_path / "out")
    df = tables[meta.scene_id]
    a = df[df["agent_id"] == 1].reset_index(drop=True)
    # 10 Hz frames 0, 1, 2 = highD frame 1, the midpoint of frames 3 and 4, frame 6
    assert a["frame"].tolist() == [0, 1, 2] and a["t"].tolist() == [0.0, 0.1, 0.2]
    assert a["x"].tolist() == pytest.approx([12.0, 14.5, 17.0])          # corner x + width / 2
    assert a["y"].tolist() == pytest.approx([-20.0, -20.25, -20.5])      # -(corner y + height / 2)
    assert a["vy"].tolist() == pytest.approx([-2.5] * 3) and a["vx"].tolist() == pytest.approx([25.0] * 3)
    assert a["yaw"].tolist() == pytest.approx([np.arctan2(-2.5, 25.0)] * 3)
    assert a["speed"].tolist() == pytest.approx([np.hypot(25.0, 2.5)] * 3)
    assert (a["length"].tolist(), a["width"].tolist(), a["agent_type"].tolist()) == ([4.0] * 3, [2.0] * 3, [0] * 3)
    # laneIds 5, 6 are the lower carriageway's lanes (road lane ids 2, 3); between frames 3 (lane 5) and 4 (lane 6)
    # the lane is the one holding the interpolated centre (image y 20.25: lane 5, above the marking at 21.5)
    assert a["lane_id"].tolist() == [2, 2, 3]
    b = df[df["agent_id"] == 2].reset_index(drop=True)
    assert b["x"].tolist() == pytest.approx([306.0, 301.0, 296.0]) and b["y"].tolist() == pytest.approx([-10.25] * 3)
    assert b["yaw"].tolist() == pytest.approx([np.arctan2(1.0, -50.0)] * 3)    # towards -x, drifting up (north)
    assert (b["agent_type"].tolist(), b["lane_id"].tolist()) == ([1] * 3, [0] * 3)
    lanes = meta.road.lanes
    assert [ln.name.split()[2] for ln in lanes] == ["2", "3", "5", "6"]
    assert lanes[0].centerline[0, 0] > lanes[0].centerline[-1, 0] and lanes[0].centerline[0, 1] == -9.75
    assert lanes[3].centerline[0, 0] < lanes[3].centerline[-1, 0] and lanes[3].width == 3.5
    # lanes run on 250 m (road_margin) beyond the recorded boxes, x 10 .. 312 m: plans leaving the section stay on it
    assert lanes[3].centerline[:, 0].tolist() == [-240.0, 562.0] and lanes[0].centerline[:, 0].tolist() == [562.0, -240.0]
    geom = RoadGeometry(meta.road)
    # lane index 0 = rightmost in the direction of travel: the top lane (laneId 2) of the upper carriageway,
    # the bottom lane (laneId 6) of the lower
    p = geom.project(np.array([[150.0, -9.75], [150.0, -13.25], [150.0, -19.75], [150.0, -23.25]]),
                     np.array([np.pi, np.pi, 0.0, 0.0]))
    assert p["lane_index"].tolist() == [0, 1, 1, 0] and p["n_lanes"].tolist() == [2, 2, 2, 2]


def test_resample_plan_puts_every_10hz_frame_on_the_exact_time_grid():
    track, k, lo, hi, w = resample_plan(np.array([0, 3]), np.array([11, 5]), 25, 10)
    # track 0: frames 0..10 = 0 .. 0.4 s -> k 0..4; track 1: frames 3..7 = 0.12 .. 0.28 s -> k 2
    assert track.tolist() == [0, 0, 0, 0, 0, 1] and k.tolist() == [0, 1, 2, 3, 4, 2]
    assert lo.tolist() == [0, 2, 5, 7, 10, 13] and w.tolist() == [0.0, 0.5, 0.0, 0.5, 0.0, 0.0]
    assert hi.tolist() == [1, 3, 6, 8, 10, 14]
    up = resample_plan(np.array([0]), np.array([3]), 10, 25)      # 0, 0.1, 0.2 s -> 0, 0.04, ..., 0.2 s
    assert up[1].tolist() == [0, 1, 2, 3, 4, 5] and up[4].tolist() == pytest.approx([0, 0.4, 0.8, 0.2, 0.6, 0])


def test_tracks_become_egos_once_in_the_window_where_they_appear(tmp_path):
    specs = [AgentSpec(lane=i % 3, x0=20.0 * i, speed=25.0, first_frame=60 * i, last_frame=60 * i + 150)
             for i in range(8)]
    meta, agents = scene_from_specs("spread", specs, 600)
    write_highd_fixture(meta, agents, tmp_path / "in", 1, both_directions=False)
    cfg = HighDImportConfig(scene_s=12.0)
    scenes, rows = _imported_with(tmp_path, cfg)
    egos = [m.ego_candidates for m in scenes]
    assert sorted(sum(egos, [])) == list(range(1, 9))                # each track is an ego exactly once
    # first appearances at 0, 6, 12, ... s: windows of 12 s hold tracks {1, 2}, {3, 4}, {5, 6}, {7, 8}
    assert egos == [[1, 2], [3, 4], [5, 6], [7, 8]]
    for m in scenes:
        sub = rows[rows["scene_id"] == m.scene_id]
        t0, t1 = m.generator["t0_s"], m.generator["t0_s"] + (m.n_frames - 1) * 0.1
        # every state of any track inside the scene's span is in the scene
        inside = agents[(agents["t"] >= t0 - 1e-9) & (agents["t"] <= t1 + 1e-9)]
        expect = {(int(a) + 1, round(t, 6)) for a, t in zip(inside["agent_id"], inside["t"], strict=True)}
        have = set(zip(sub["agent_id"], sub["t_rec"], strict=True))
        assert have <= expect and len(expect - have) <= 2 * len(specs)


def _imported_with(tmp_path, cfg):
    import_highd(tmp_path / "in", tmp_path / "out", cfg=cfg, progress=False)
    return _imported(tmp_path / "out")


def _good_files(root):
    f = list(range(1, 31))
    t1 = _track(1, f, [10.0 + i for i in range(30)], [19.0] * 30, 4.0, 2.0, [25.0] * 30, [0.0] * 30, 5)
    return _write_csvs(root, t1, [_meta(1, f, 4.0, 2.0, 2)])


def _edit(path, line, column, value):
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    cells = lines[line - 1].split(",")
    cells[header.index(column)] = value
    lines[line - 1] = ",".join(cells)
    path.write_text("\n".join(lines) + "\n")


BAD_FILES = [
    ("tracks", 7, "x", "abc", "01_tracks.csv: line 7, column 'x': 'abc' is not a finite number"),
    ("tracks", 5, "y", "inf", "01_tracks.csv: line 5, column 'y'"),
    ("tracks", 4, "laneId", "2", "01_tracks.csv: line 4, column 'laneId': 2 is no lane of the track's carriageway"),
    ("tracks", 9, "frame", "7", "01_tracks.csv: line 9, column 'frame': 7 repeats"),
    ("tracks", 9, "frame", "70", "01_tracks.csv: line 10, column 'frame': 9 leaves a gap"),
    ("tracks", 3, "width", "5.5", "01_tracks.csv: line 3, column 'width': 5.5 differs from the track's width"),
    ("tracks", 3, "id", "2", "01_tracks.csv: line 3, column 'id': 2 is not listed in 01_tracksMeta.csv"),
    ("tracks_meta", 2, "class", "Bus", "01_tracksMeta.csv: line 2, column 'class': 'Bus' is not one of"),
    ("tracks_meta", 2, "drivingDirection", "3", "01_tracksMeta.csv: line 2, column 'drivingDirection': 3 is not 1"),
    ("tracks_meta", 2, "drivingDirection", "1", "01_tracksMeta.csv: line 2, column 'drivingDirection'"),
    ("tracks_meta", 2, "numFrames", "29", "01_tracksMeta.csv: line 2, column 'numFrames': 29 disagrees"),
    ("tracks_meta", 2, "initialFrame", "0", "01_tracksMeta.csv: line 2, column 'initialFrame': 0 disagrees"),
    ("recording_meta", 2, "lowerLaneMarkings", "25.0;21.5", "01_recordingMeta.csv: line 2, column "
     "'lowerLaneMarkings': '25.0;21.5' must hold at least 2 finite, strictly increasing"),
    ("recording_meta", 2, "frameRate", "25.5", "01_recordingMeta.csv: line 2, column 'frameRate': 25.5 is not an "
     "integer"),
    ("recording_meta", 2, "id", "4", "01_recordingMeta.csv: line 2, column 'id': is 4, but the file name says 1"),
]


@pytest.mark.parametrize("file,line,column,value,message", BAD_FILES, ids=[f"{b[2]}={b[3]}" for b in BAD_FILES])
def test_bad_highd_files_give_one_line_errors_naming_file_line_and_column(tmp_path, capsys, file, line, column,
                                                                          value, message):
    paths = _good_files(tmp_path / "in")
    _edit(paths[file], line, column, value)
    out = tmp_path / "out"
    assert main(["data", "import-highd", "--root", str(tmp_path / "in"), "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists() and not list(tmp_path.glob(".out*"))      # nothing written


@pytest.mark.parametrize("damage", ["empty", "header only", "missing column", "missing file"])
def test_empty_incomplete_or_missing_files_are_refused(tmp_path, capsys, damage):
    paths = _good_files(tmp_path / "in")
    text = paths["tracks"].read_text()
    if damage == "empty":
        paths["tracks"].write_text("")
    elif damage == "header only":
        paths["tracks"].write_text(text.splitlines()[0] + "\n")
    elif damage == "missing column":
        paths["tracks"].write_text(text.replace("laneId", "lane"))
    else:
        paths["tracks"].unlink()
    assert main(["data", "import-highd", "--root", str(tmp_path / "in"), "--out", str(tmp_path / "out"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "01_tracks.csv" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_cli_imports_chosen_recordings_with_workers_into_the_same_bytes(tmp_path, capsys):
    for n, seed in ((1, 0), (2, 1), (3, 2)):
        meta, agents = known_scene(f"k{seed}")
        write_highd_fixture(meta, agents, tmp_path / "highD" / "data", n)   # highD's own layout: <root>/data
    args = ["data", "import-highd", "--root", str(tmp_path / "highD"), "--recordings", "1,3"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert "imported 2 highD recording(s) into 2 scenes (24 tracks" in capsys.readouterr().out
    assert main([*args, "--out", str(tmp_path / "b"), "--workers", "2"]) == 0
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert [str(f) for f in files] == ["agents/highd-01-000.parquet", "agents/highd-03-000.parquet", "files.json",
                                      "scenes.json"]
    for f in files:
        assert (tmp_path / "a" / f).read_bytes() == (tmp_path / "b" / f).read_bytes(), f
    index = json.loads((tmp_path / "a" / "scenes.json").read_text())
    assert [s["generator"]["recording"] for s in index["scenes"]] == [1, 3]


def test_imported_logs_build_train_and_evaluate_open_loop_on_a_held_out_recording(tmp_path):
    for n in (1, 2, 3, 4):
        meta, agents = known_scene(f"k{n}")
        write_highd_fixture(meta, agents, tmp_path / "highd", n)
    logs, samples, run = tmp_path / "logs", tmp_path / "samples", tmp_path / "run"
    imp = ["data", "import-highd", "--root", str(tmp_path / "highd"), "--no-progress"]
    assert main([*imp, "--recordings", "1,2,3", "--out", str(logs)]) == 0
    assert main([*imp, "--recordings", "4", "--out", str(tmp_path / "logs4")]) == 0
    build = ["data", "build", "--config", str(TINY / "samples.yaml"), "--no-progress"]
    assert main([*build, "--logs", str(logs), "--out", str(samples)]) == 0
    manifest = json.loads((samples / "manifest.json").read_text())
    assert {s["source"] for s in manifest["scenes"]} == {"highd"}
    assert all(manifest["splits"][s]["n"] > 0 for s in ("train", "val", "test"))
    # both carriageways' egos hold left and right lane changes (the ego's left change and the truck's right one)
    assert manifest["splits"]["train"]["commands"]["left"] > 0 and manifest["splits"]["train"]["commands"]["right"] > 0
    assert main(["train", "--config", str(TINY / "mlp.yaml"), "--data", str(samples), "--out", str(run),
                 "--set", "train.steps=40"]) == 0
    # the held-out recording, every scene in the test split, scored with the run trained on the others
    assert main([*build, "--logs", str(tmp_path / "logs4"), "--out", str(tmp_path / "held_out"), "--split", "test"]) == 0
    held = json.loads((tmp_path / "held_out" / "manifest.json").read_text())["splits"]
    assert held["test"]["scenes"] == ["highd-04-000"] and held["test"]["n"] == manifest["splits"]["train"]["n"]
    report = tmp_path / "report"
    assert main(["eval", "open-loop", "--data", str(tmp_path / "held_out"), "--split", "test", "--out", str(report),
                 "--config", str(TINY / "eval.yaml"), "--planner", f"mlp={run}", "--planner", "cv"]) == 0
    metrics = json.loads((report / "metrics.json").read_text())
    assert metrics["n_samples"] == held["test"]["n"] and (report / "report.md").is_file()
    assert 0 < metrics["planners"]["mlp"]["l2_m"]["at_t"]["6s"] < 10
