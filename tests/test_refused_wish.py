"""Refused lane-change wishes: the recorders' ``refused_wish`` column and the builder's refused-wish commands."""

import dataclasses
import importlib.util
import json
import re
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from highway_env.vehicle.behavior import IDMVehicle
from test_highway_expert import ALWAYS_WISHING, _two_lane_road_with_expert

from data_tools.build.config import BuildConfig, SplitConfig
from data_tools.build.pipeline import build_samples, stored_config
from data_tools.highway.convert import road_agents
from data_tools.highway.env import step_simulation
from data_tools.highway.expert import ExpertConfig
from data_tools.highway.record import refused_wishes
from data_tools.inspect import summarise_samples, summarise_scene_log
from data_tools.sumo import recorder
from data_tools.synthetic import AgentSpec, scene_from_specs, write_log
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.samples import load_samples, read_manifest
from drivebet.scenelog import AGENT_COLUMNS, read_scene_agents, read_scene_log

NONE, LEFT, RIGHT = 0, 1, 2
TINY = default_config_path("tiny")


def _expert_in_right_lane(cfg: ExpertConfig):
    """A 2-lane highway-fast-v0 road (highway-env lane 0 is the left one) with the expert alone in the right lane."""
    return _two_lane_road_with_expert(cfg, lane=1)


def _alongside(road, ego, lane: int, behind: float = 3.0) -> IDMVehicle:
    car = IDMVehicle(road, road.network.get_lane(("0", "1", lane)).position(ego.position[0] - behind, 0.0), speed=25.0)
    car.enable_lane_change = False
    road.vehicles.append(car)
    return car


def test_expert_logs_refused_left_while_the_left_lane_is_blocked_and_0_once_it_changes():
    env, ego, road = _expert_in_right_lane(ALWAYS_WISHING)
    blocker = _alongside(road, ego, lane=0)
    logged = []
    for _ in range(8):
        step_simulation(env)
        blocker.position[0] = ego.position[0] - 3.0  # keep it alongside: the gap never opens
        logged.append(refused_wishes(road_agents(road)).tolist())
    assert ego.lane_index == ego.target_lane_index == ("0", "1", 1)  # it wished left all along and never went
    assert ego.stats["wishes"] >= 1 and ego.stats["discretionary"] == 0
    assert logged == [[LEFT, NONE]] * 8  # the expert refuses left every step; highway-env's own car logs none

    road.vehicles.remove(blocker)
    step_simulation(env)
    assert ego.target_lane_index == ("0", "1", 0)  # the change starts on the first free step
    after = [int(refused_wishes(road_agents(road))[0])]
    ego.cfg = dataclasses.replace(ALWAYS_WISHING, min_interval_s=100.0)  # no wish back once it is there
    for _ in range(50):
        step_simulation(env)
        after.append(int(refused_wishes(road_agents(road))[0]))
    assert ego.stats["discretionary"] == 1 and ego.stats["left"] == 1 and ego.lane_index == ("0", "1", 0)
    assert after == [NONE] * 51  # nothing refused from then on
    env.close()


def test_expert_logs_a_mobil_incentive_into_a_blocked_lane_as_refused():
    cfg = dataclasses.replace(ExpertConfig(), discretionary_rate=(0.0, 0.0), politeness=(0.0, 0.0), min_interval_s=0.0,
                              desired_speed=(30.0, 30.0))
    env, ego, road = _expert_in_right_lane(cfg)
    slow = IDMVehicle(road, road.network.get_lane(("0", "1", 1)).position(ego.position[0] + 25.0, 0.0), speed=15.0,
                      target_speed=15.0)
    slow.enable_lane_change = False
    road.vehicles.append(slow)
    blocker = _alongside(road, ego, lane=0)
    codes = []
    for _ in range(5):
        step_simulation(env)
        blocker.position[0] = ego.position[0] - 3.0
        codes.append(int(refused_wishes(road_agents(road))[0]))
    assert ego.stats["wishes"] == 0 and ego.target_lane_index == ("0", "1", 1)
    assert ego.mobil_gain(("0", "1", 0)) >= cfg.min_acc_gain and not ego.is_safe(("0", "1", 0))
    assert codes == [LEFT] * 5
    road.vehicles.remove(blocker)
    step_simulation(env)
    assert ego.stats["mobil"] == 1 and int(refused_wishes(road_agents(road))[0]) == NONE
    env.close()


def test_highway_recording_writes_the_column_and_it_reads_back(tmp_path):
    from data_tools.highway.record import HighwayRecordConfig, record_highway

    cfg = load_config(TINY / "highway.yaml", HighwayRecordConfig, ["duration_s=3.0"])
    record_highway(cfg, 1, seed=0, out=tmp_path / "hw", progress=False)
    (meta,), tables = read_scene_log(tmp_path / "hw")
    df = tables[meta.scene_id]
    assert list(df.columns) == [*AGENT_COLUMNS, "refused_wish"] and df["refused_wish"].dtype == np.int8
    assert set(df["refused_wish"].unique()) <= {NONE, LEFT, RIGHT}
    assert (df.loc[df["agent_id"] != meta.recorded_ego, "refused_wish"] == 0).all()  # only the expert logs wishes
    assert (df.loc[df["frame"] == 0, "refused_wish"] == 0).all()                    # no decision before a step


# ---- SUMO -----------------------------------------------------------------------------------------------------

def test_sumo_lane_change_bits_are_traci_constants():
    tc = pytest.importorskip("traci.constants")
    assert (recorder.LCA_LEFT, recorder.LCA_RIGHT, recorder.LCA_BLOCKED, recorder.LCA_UNKNOWN) == (
        tc.LCA_LEFT, tc.LCA_RIGHT, tc.LCA_BLOCKED, tc.LCA_UNKNOWN)
    assert recorder.WISH_REASONS == tc.LCA_STRATEGIC | tc.LCA_SPEEDGAIN | tc.LCA_KEEPRIGHT


def test_sumo_refused_wish_decoding():
    tc = pytest.importorskip("traci.constants")
    speed_left = tc.LCA_LEFT | tc.LCA_SPEEDGAIN
    strategic_right = tc.LCA_RIGHT | tc.LCA_STRATEGIC
    keep_right = tc.LCA_RIGHT | tc.LCA_KEEPRIGHT
    cases = [  # (left state, right state) -> code
        (speed_left | tc.LCA_BLOCKED_BY_LEFT_FOLLOWER, 0, LEFT),
        (speed_left, 0, NONE),                                                 # wanted and free: it changes
        (tc.LCA_LEFT | tc.LCA_COOPERATIVE | tc.LCA_BLOCKED_BY_LEFT_LEADER, 0, NONE),  # cooperative: not its wish
        (tc.LCA_STAY | tc.LCA_SPEEDGAIN | tc.LCA_BLOCKED_BY_LEFT_LEADER, 0, NONE),    # no side wanted
        (0, strategic_right | tc.LCA_BLOCKED_BY_RIGHT_LEADER, RIGHT),
        (0, keep_right | tc.LCA_INSUFFICIENT_SPACE, RIGHT),
        (0, tc.LCA_LEFT | tc.LCA_SPEEDGAIN | tc.LCA_BLOCKED, NONE),          # the right state's bits only count right
        (speed_left | tc.LCA_BLOCKED, keep_right | tc.LCA_BLOCKED, LEFT),     # both: left first
        (tc.LCA_UNKNOWN | speed_left | tc.LCA_BLOCKED, -1, NONE),            # not computed this step
    ]
    left, right, want = (np.array(c) for c in zip(*cases, strict=True))
    got = recorder.refused_wish_codes(left, right)
    assert got.dtype == np.int8 and got.tolist() == want.tolist()


@pytest.mark.skipif(importlib.util.find_spec("libsumo") is None, reason="libsumo not installed")
def test_sumo_recording_of_a_tiny_scene_logs_blocked_wishes_on_the_side_a_lane_lies(tmp_path):
    from data_tools.sumo.config import SumoConfig
    from data_tools.sumo.record import record_dataset

    cfg = load_config(TINY / "sumo.yaml", SumoConfig, ["recording.duration_s=15.0"])
    record_dataset(cfg, 1, 0, tmp_path / "sumo", progress=False)      # one fresh process per scene, as record-sumo
    (meta,), tables = read_scene_log(tmp_path / "sumo")
    df, road = tables[meta.scene_id], meta.road
    wish = df["refused_wish"].to_numpy()
    assert df["refused_wish"].dtype == np.int8 and set(np.unique(wish)) <= {NONE, LEFT, RIGHT}
    assert (wish == LEFT).sum() > 0 and (wish == RIGHT).sum() > 0
    # SUMO lane index 0 is the rightmost lane of its edge: a refused left has a lane to its left, a right one to its right
    edge = [ln.name.rsplit("_", 1)[0] for ln in road.lanes]
    index = np.array([int(ln.name.rsplit("_", 1)[1]) for ln in road.lanes])
    top = np.array([max(index[j] for j in range(len(edge)) if edge[j] == edge[i]) for i in range(len(edge))])
    lane = df["lane_id"].to_numpy()
    known = lane >= 0
    assert (index[lane[known & (wish == LEFT)]] < top[lane[known & (wish == LEFT)]]).all()
    assert (index[lane[known & (wish == RIGHT)]] > 0).all()


# ---- the builder ----------------------------------------------------------------------------------------------

N_FRAMES = 201
# agent 0 keeps lane 1 throughout; agent 1 changes from lane 0 to lane 1 over frames 80..120 (crossing near 100)
SPECS = [AgentSpec(lane=1, x0=50.0, speed=25.0), AgentSpec(lane=0, x0=150.0, speed=25.0, change_frame=80, change_to=1)]
# (agent, frame) -> refused_wish in the log
WISHES = {(0, 50): LEFT, (0, 51): LEFT, (0, 52): LEFT, (0, 53): LEFT, (0, 54): LEFT, (0, 120): RIGHT,
          (0, 195): LEFT,                         # too late: no anchor with a 6 s future sees it
          (1, 60): RIGHT,                         # its future holds the change left: stays a hindsight left
          (1, 125): LEFT, (1, 126): LEFT}
# the anchors (agent, frame) a 1 s window labels: wish at frame f -> anchors f - 10 .. f on the 0.5 s grid
EXPECTED = {(0, 40): LEFT, (0, 45): LEFT, (0, 50): LEFT, (0, 110): RIGHT, (0, 115): RIGHT, (0, 120): RIGHT,
            (1, 115): LEFT, (1, 120): LEFT, (1, 125): LEFT}


def _cfg(**kw) -> BuildConfig:
    base = load_config(TINY / "samples.yaml", BuildConfig)
    return dataclasses.replace(base, splits=SplitConfig(1.0, 0.0, 0.0), max_anchors_per_ego=0, **kw)


def _log(folder: Path, wishes: dict | None, value_type=np.int8) -> Path:
    meta, df = scene_from_specs("wish-000", SPECS, N_FRAMES, n_lanes=3)
    if wishes is not None:
        col = np.zeros(len(df), value_type)
        key = {(a, f): i for i, (a, f) in enumerate(zip(df["agent_id"], df["frame"], strict=True))}
        for k, v in wishes.items():
            col[key[k]] = v
        df["refused_wish"] = col
    return write_log(folder, [(meta, df)])


def _arrays(out: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in sorted((out / "train").glob("*.npy"))}


def _manifest_without_paths(out: Path) -> dict:
    m = json.loads((out / "manifest.json").read_text())
    for s in m["scenes"]:
        s.pop("log_dir")
    return m


@pytest.fixture(scope="module")
def builds(tmp_path_factory):
    root = tmp_path_factory.mktemp("wish")
    log, old = _log(root / "log", WISHES), _log(root / "old", None)
    on, off = _cfg(refused_wish_commands=True), _cfg()
    for name, folder, cfg in [("on", log, on), ("off", log, off), ("old_on", old, on), ("old_off", old, off)]:
        build_samples([folder], root / name, cfg, progress=False)
    return root


def test_builder_labels_exactly_the_anchors_with_a_refused_wish_and_a_kept_lane(builds):
    on, off = load_samples(builds / "on", "train"), load_samples(builds / "off", "train")
    assert len(on["command"]) == len(off["command"]) == 2 * 29   # anchors 0, 5, ..., 140 of both agents
    key = [(int(a), round(float(t) * 10)) for a, t in zip(on["ego_id"], on["anchor_t"], strict=True)]
    labelled = {k: int(c) for k, c, c0 in zip(key, on["command"], off["command"], strict=True) if c != c0}
    assert labelled == EXPECTED
    assert all(int(off["command"][key.index(k)]) == 0 for k in EXPECTED)        # each was a hindsight keep
    hindsight_left = {k for k, c in zip(key, off["command"], strict=True) if c == LEFT}
    assert {(1, 50), (1, 55), (1, 60)} <= hindsight_left                      # agent 1's right wish changes nothing
    for k in on:                                                               # targets and everything else: the same
        if k != "command":
            assert np.asarray(on[k]).tobytes() == np.asarray(off[k]).tobytes(), k
    m = read_manifest(builds / "on")
    assert m["splits"]["train"]["refused"] == {"left": 6, "right": 3}
    assert m["splits"]["train"]["commands"]["left"] == sum(off["command"] == LEFT) + 6
    assert m["config"]["refused_wish_commands"] is True and m["config"]["refused_wish_window_s"] == 1.0
    summary = summarise_samples(builds / "on")
    assert summary["splits"]["train"]["refused"] == {"left": 6, "right": 3}
    assert summarise_samples(builds / "off")["splits"]["train"]["refused"] is None


def test_a_shorter_window_labels_only_anchors_at_or_just_before_the_wish(tmp_path):
    log = _log(tmp_path / "log", WISHES)
    build_samples([log], tmp_path / "s", _cfg(refused_wish_commands=True, refused_wish_window_s=0.0), progress=False)
    a = load_samples(tmp_path / "s", "train")
    key = [(int(e), round(float(t) * 10)) for e, t in zip(a["ego_id"], a["anchor_t"], strict=True)]
    assert {k: int(c) for k, c in zip(key, a["command"], strict=True) if k in EXPECTED and c} == {
        (0, 50): LEFT, (0, 120): RIGHT, (1, 125): LEFT}


def test_off_and_logs_without_the_column_build_the_bytes_of_before(builds):
    arrays = _arrays(builds / "off")
    assert _arrays(builds / "old_off") == arrays and _arrays(builds / "old_on") == arrays   # no column: nothing labelled
    assert _manifest_without_paths(builds / "old_off") == _manifest_without_paths(builds / "off")
    m = read_manifest(builds / "off")
    assert "refused" not in m["splits"]["train"] and not any(k.startswith("refused") for k in m["config"])
    assert not any(k.startswith("refused") for k in stored_config(BuildConfig()))
    # a table without the column is written and read as before it existed
    path = builds / "old" / "agents" / "wish-000.parquet"
    assert pq.read_schema(path).names == list(AGENT_COLUMNS)
    assert list(read_scene_agents(builds / "old", "wish-000").columns) == list(AGENT_COLUMNS)
    s = summarise_scene_log(builds / "log")
    assert (s["refused_left"], s["refused_right"], s["refused_logged"]) == (8, 2, 1)
    assert summarise_scene_log(builds / "old")["refused_logged"] == 0


@pytest.mark.parametrize("value, dtype, problem", [(3, np.int8, "outside [0, 2]"), (np.nan, np.float64, "NaN or inf"),
                                                   (1.5, np.float64, "not an integer"), (-1, np.int8, "outside [0, 2]")])
def test_a_bad_value_in_the_column_is_a_data_error_naming_file_and_column(tmp_path, value, dtype, problem):
    log = _log(tmp_path / "log", {**WISHES, (1, 7): value}, value_type=dtype)
    path = log / "agents" / "wish-000.parquet"
    with pytest.raises(DataError, match=rf"{re.escape(str(path))}: column 'refused_wish' row \d+ is .*{re.escape(problem)}"):
        read_scene_agents(log, "wish-000")
    out = tmp_path / "samples"
    rc = main(["data", "build", "--config", str(TINY / "samples.yaml"), "--logs", str(log), "--out", str(out),
               "--set", "refused_wish_commands=true", "--no-progress"])
    assert rc == 2 and not out.exists() and not list(tmp_path.glob(".samples*"))


def test_window_must_be_a_multiple_of_dt_and_not_negative():
    for bad in (-0.1, 0.25):
        with pytest.raises(ConfigError, match="refused_wish_window_s"):
            _cfg(refused_wish_window_s=bad)


def test_shipped_command_samples_config_turns_it_on():
    cfg = load_config(default_config_path("samples-commands.yaml"), BuildConfig)
    base = load_config(default_config_path("samples.yaml"), BuildConfig)
    assert cfg.refused_wish_commands and not base.refused_wish_commands
    assert dataclasses.replace(cfg, refused_wish_commands=False) == base
