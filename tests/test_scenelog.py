import numpy as np
import pytest

from drivebet.errors import DataError
from drivebet.scenelog import (
    Lane,
    Road,
    SceneMeta,
    agents_frame,
    read_scene_log,
    write_scene_agents,
    write_scenes_index,
)


def _columns(n_frames=3, n_agents=2):
    f, a = np.meshgrid(np.arange(n_frames), np.arange(n_agents), indexing="ij")
    f, a = f.ravel(), a.ravel()
    return {
        "frame": f, "t": f * 0.1, "agent_id": a, "x": f * 2.5 + a * 20.0, "y": a * -4.0, "yaw": np.zeros(f.size),
        "speed": np.full(f.size, 25.0), "vx": np.full(f.size, 25.0), "vy": np.zeros(f.size),
        "length": np.full(f.size, 5.0), "width": np.full(f.size, 2.0), "agent_type": np.zeros(f.size),
        "lane_id": a,
    }


def _write(folder, cols):
    road = Road([Lane(0, np.array([[0.0, 0.0], [100.0, 0.0]]), 4.0), Lane(1, np.array([[0.0, -4.0], [100.0, -4.0]]), 4.0)])
    df = agents_frame(cols, "s0")
    write_scene_agents(folder, "s0", df)
    write_scenes_index(folder, [SceneMeta("s0", "test", 0.1, 3, road, [0, 1])])


def test_round_trip_keeps_values_and_road(tmp_path):
    _write(tmp_path, _columns())
    scenes, agents = read_scene_log(tmp_path)
    assert scenes[0].scene_id == "s0" and scenes[0].road.lanes[1].centerline[1].tolist() == [100.0, -4.0]
    df = agents["s0"]
    assert len(df) == 6 and df["x"].iloc[-1] == pytest.approx(2 * 2.5 + 20.0)
    assert df["agent_type"].dtype == np.int8


def test_missing_column_is_named(tmp_path):
    cols = _columns()
    _write(tmp_path, cols)
    import pyarrow.parquet as pq

    path = tmp_path / "agents" / "s0.parquet"
    pq.write_table(pq.read_table(path).drop(["yaw"]), path)
    with pytest.raises(DataError, match=r"s0\.parquet: missing column 'yaw'"):
        read_scene_log(tmp_path)


def test_nan_names_column_and_first_bad_row(tmp_path):
    cols = _columns()
    cols["speed"] = cols["speed"].copy()
    cols["speed"][4] = np.nan
    _write(tmp_path, cols)
    with pytest.raises(DataError, match=r"column 'speed' row 4"):
        read_scene_log(tmp_path)


def test_truncated_parquet_and_unfinished_folder_are_errors(tmp_path):
    _write(tmp_path, _columns())
    path = tmp_path / "agents" / "s0.parquet"
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(DataError, match="truncated or corrupt"):
        read_scene_log(tmp_path)
    (tmp_path / "scenes.json").unlink()
    with pytest.raises(DataError, match="scenes.json: missing"):
        read_scene_log(tmp_path)
