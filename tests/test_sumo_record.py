"""Recording tiny SUMO scenes end to end: format, smoothness, determinism, teleports, bad configs."""

import filecmp

import numpy as np
import pytest

from data_tools.sumo.config import SumoConfig
from data_tools.sumo.record import record_dataset
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.scenelog import read_scene_log

TINY = str(default_config_path("tiny/sumo.yaml"))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp("sumo") / "logs"
    rc = main(["data", "record-sumo", "--config", TINY, "--scenes", "2", "--seed", "0", "--out", str(out)])
    assert rc == 0
    return out


def _steps(df):
    """Consecutive-frame displacement of each agent: (lateral, longitudinal) in its own frame, yaw change."""
    df = df.sort_values(["agent_id", "frame"])
    a, f = df["agent_id"].to_numpy(), df["frame"].to_numpy()
    x, y, yaw = df["x"].to_numpy(), df["y"].to_numpy(), df["yaw"].to_numpy()
    same = a[1:] == a[:-1]
    assert np.all(f[1:][same] == f[:-1][same] + 1), "a track has a gap"
    dx, dy = (x[1:] - x[:-1])[same], (y[1:] - y[:-1])[same]
    c, s = np.cos(yaw[:-1][same]), np.sin(yaw[:-1][same])
    dyaw = np.angle(np.exp(1j * (yaw[1:] - yaw[:-1])))[same]
    return -s * dx + c * dy, c * dx + s * dy, dyaw


def _distance_to_polyline(points, line):
    a, b = line[:-1], line[1:]
    ab = b - a
    t = np.clip(np.einsum("msk,sk->ms", points[:, None, :] - a[None], ab) / np.einsum("sk,sk->s", ab, ab), 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None, :] - nearest, axis=-1), axis=1)


def test_sumo_recorded_scene_reads_back_through_the_scenelog_reader(recorded):
    metas, tables = read_scene_log(recorded)
    assert [m.scene_id for m in metas] == ["sumo-0-0000", "sumo-0-0001"]
    for meta in metas:
        df = tables[meta.scene_id]
        assert meta.source == "sumo" and meta.dt == pytest.approx(0.1) and meta.n_frames == 400
        assert df["frame"].min() == 0 and df["frame"].max() == 399
        np.testing.assert_allclose(df["t"], df["frame"] * 0.1)
        assert len(meta.road.lanes) >= 3 and (df["lane_id"] >= 0).all()
        # every ego candidate is recorded for at least history + future = 8 s (81 frames)
        counts = df.groupby("agent_id").size()
        assert len(meta.ego_candidates) > 20
        assert (counts.loc[meta.ego_candidates] >= 81).all()
        assert set(counts.index[counts >= 81]) == set(meta.ego_candidates)
        assert set(df["agent_type"].unique()) == {0, 1}  # cars and trucks
        assert (df.loc[df["agent_type"] == 1, "length"] >= 10.0).all()
        np.testing.assert_allclose(np.hypot(df["vx"], df["vy"]), df["speed"], rtol=1e-9, atol=1e-9)
        assert meta.extra["lane_changes_left"] > 0 and meta.extra["lane_changes_right"] > 0


def test_sumo_front_bumpers_lie_on_their_recorded_lane(recorded):
    """SUMO places the front bumper on the vehicle's lane: undoing the centre conversion must land there."""
    metas, tables = read_scene_log(recorded)
    meta, df = metas[0], tables[metas[0].scene_id]
    dist = np.empty(len(df))
    half = 0.5 * df["length"].to_numpy()
    xy = df[["x", "y"]].to_numpy() + half[:, None] * np.stack([np.cos(df["yaw"]), np.sin(df["yaw"])], axis=-1)
    lane_id = df["lane_id"].to_numpy()
    for lane in meta.road.lanes:
        m = lane_id == lane.lane_id
        if m.any():
            dist[m] = _distance_to_polyline(xy[m], lane.centerline)
    width = meta.road.lanes[0].width
    # mid-lane-change boxes sit between two lanes; otherwise within the lane
    assert np.mean(dist < 0.5 * width) > 0.9
    assert dist.max() < 1.5 * width


def test_sumo_lane_changes_are_smooth_no_lateral_jump_over_1m_per_step(recorded):
    metas, tables = read_scene_log(recorded)
    for meta in metas:
        lateral, forward, dyaw = _steps(tables[meta.scene_id])
        assert np.abs(lateral).max() < 1.0
        assert np.abs(dyaw).max() < 0.5
        assert forward.min() > -0.5  # nobody is recorded moving backwards


def test_sumo_instant_lane_changes_would_jump_a_lane_width(tmp_path):
    """The smoothness check above can fail: with a lane change lasting one step, boxes jump."""
    cfg = load_config(TINY, SumoConfig, ["recording.lanechange_duration=0.1"])
    record_dataset(cfg, 1, 0, tmp_path, progress=False)
    metas, tables = read_scene_log(tmp_path)
    lateral, _, _ = _steps(tables[metas[0].scene_id])
    assert np.abs(lateral).max() > 2.5


def test_sumo_same_seed_gives_identical_bytes_whatever_the_workers(recorded, tmp_path):
    out = tmp_path / "logs"
    rc = main(["data", "record-sumo", "--config", TINY, "--scenes", "2", "--seed", "0", "--out", str(out),
               "--workers", "2"])
    assert rc == 0
    files = ["scenes.json", "agents/sumo-0-0000.parquet", "agents/sumo-0-0001.parquet"]
    match, mismatch, errors = filecmp.cmpfiles(recorded, out, files, shallow=False)
    assert match == files and not mismatch and not errors
    assert not filecmp.cmp(recorded / files[1], out / files[2], shallow=False)  # scenes differ from each other


def test_sumo_impossible_lane_count_exits_nonzero_and_leaves_nothing(tmp_path, capsys):
    out = tmp_path / "logs"
    rc = main(["data", "record-sumo", "--config", TINY, "--out", str(out), "--set", "network.lanes=[7,7]"])
    assert rc == 2
    assert "network.lanes" in capsys.readouterr().err
    assert not out.exists()


def test_sumo_teleported_vehicles_are_dropped_whole(tmp_path):
    # a dense road where 90 % of the vehicles must squeeze onto the off-ramp jams at the diverge;
    # with a 0.3 s teleport timeout SUMO teleports the vehicles stuck there
    cfg = load_config(TINY, SumoConfig, ["recording.time_to_teleport=0.3", "traffic.density=[40,40]",
                                         "traffic.capacity_per_lane=3000", "traffic.exit_share=[0.9,0.9]"])
    metas, failures = record_dataset(cfg, 1, 0, tmp_path, progress=False)
    assert not failures
    dropped = metas[0].extra["dropped_agents"]
    assert len(dropped) > 0
    _, tables = read_scene_log(tmp_path)
    df = tables[metas[0].scene_id]
    assert not set(dropped) & set(df["agent_id"].unique())
    assert not set(dropped) & set(metas[0].ego_candidates)
    _, forward, _ = _steps(df)  # no track gaps (asserted inside) and no jumps along the road
    assert forward.max() < 0.1 * 40.0
