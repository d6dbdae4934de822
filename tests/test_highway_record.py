"""``drivebet data record-highway``: schema, 10 Hz timing, lane changes, determinism, crashes, bad input."""

from pathlib import Path

import numpy as np
import pytest
from shapely.geometry import Polygon

import data_tools.highway.cut_ins as cut_ins
import data_tools.highway.record as record
from data_tools.highway.expert import ExpertVehicle
from drivebet.cli import main
from drivebet.config import load_config
from drivebet.errors import ConfigError, DataError
from drivebet.scenelog import AGENT_COLUMNS, read_scene_log

TINY = Path(__file__).resolve().parent.parent / "configs" / "tiny" / "highway.yaml"
EPISODES = 3


@pytest.fixture(scope="module")
def tiny_cfg():
    return load_config(TINY, record.HighwayRecordConfig)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory, tiny_cfg):
    out = tmp_path_factory.mktemp("hw") / "logs"
    record.record_highway(tiny_cfg, EPISODES, seed=0, out=out, workers=1, progress=False)
    metas, tables = read_scene_log(out)
    return out, metas, tables


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_recorded_scene_log_reads_back_with_the_full_schema(recorded, tiny_cfg):
    out, metas, tables = recorded
    assert [m.scene_id for m in metas] == [f"hw-highway-fast-v0-0-{e:04d}" for e in range(EPISODES)]
    n_vehicles = tiny_cfg.env_config["vehicles_count"] + 1
    for m in metas:
        df = tables[m.scene_id]
        assert list(df.columns) == [*AGENT_COLUMNS, "refused_wish"]  # the expert logs its refused lane changes
        assert m.source == "highway-env" and m.dt == pytest.approx(0.1)
        assert m.n_frames == df["frame"].max() + 1 == round(tiny_cfg.duration_s * 10) + 1
        assert len(df) == m.n_frames * n_vehicles  # every vehicle in every frame
        assert m.recorded_ego == 0 and not m.crashed and m.crash_frame == -1
        # 12 s episodes, 8 s needed: every vehicle is a candidate.
        assert m.ego_candidates == list(range(n_vehicles))
        assert [ln.lane_id for ln in m.road.lanes] == [0, 1, 2]
        assert set(df["lane_id"].unique()) <= {0, 1, 2}
        np.testing.assert_allclose(df["t"], df["frame"] * 0.1)
        assert m.extra["end"] == "duration"


def test_one_frame_is_one_0p1_s_simulation_step(recorded):
    _, metas, tables = recorded
    df = tables[metas[0].scene_id].sort_values(["agent_id", "frame"])
    for _, track in df.groupby("agent_id"):
        # highway-env's bicycle model moves a car by exactly its pre-step speed x dt.
        moved = np.hypot(np.diff(track["x"].to_numpy()), np.diff(track["y"].to_numpy()))
        np.testing.assert_allclose(moved, track["speed"].to_numpy()[:-1] * 0.1, rtol=0, atol=1e-9)
        assert moved.min() > 1.0  # highway speeds: > 10 m/s


def test_expert_changes_lanes_both_left_and_right(recorded):
    _, metas, tables = recorded
    left = right = 0
    for m in metas:
        df = tables[m.scene_id]
        lanes = df[df["agent_id"] == m.recorded_ego].sort_values("frame")["lane_id"].to_numpy()
        steps = np.diff(lanes)
        assert np.abs(steps).max() <= 1  # one lane at a time
        # Lane 0 is the leftmost in highway-env's indexing (kept as lane_id): a decrease is a left change.
        left += int((steps < 0).sum())
        right += int((steps > 0).sum())
        assert (int((steps < 0).sum()), int((steps > 0).sum())) == (
            m.extra["expert_lane_changes"]["left"], m.extra["expert_lane_changes"]["right"])
    assert left >= 1 and right >= 1


def test_same_seed_gives_identical_bytes_for_any_worker_count(recorded, tiny_cfg, tmp_path):
    out, _, _ = recorded
    again = tmp_path / "again"
    record.record_highway(tiny_cfg, EPISODES, seed=0, out=again, workers=2, progress=False)
    assert _files(again) == _files(out)
    other = tmp_path / "other"
    record.record_highway(tiny_cfg, 1, seed=1, out=other, workers=1, progress=False)
    assert (other / "agents" / "hw-highway-fast-v0-1-0000.parquet").read_bytes() != (
        out / "agents" / "hw-highway-fast-v0-0-0000.parquet").read_bytes()


def test_expert_crash_is_recorded_and_ends_the_episode(tiny_cfg, tmp_path, monkeypatch):
    idm = ExpertVehicle.acceleration

    def flat_out(self, ego_vehicle, front_vehicle=None, rear_vehicle=None):
        return self.ACC_MAX if ego_vehicle is self else idm(self, ego_vehicle, front_vehicle, rear_vehicle)

    monkeypatch.setattr(ExpertVehicle, "acceleration", flat_out)
    out = tmp_path / "crash"
    record.record_highway(tiny_cfg, 1, seed=0, out=out, progress=False)
    (meta,), tables = read_scene_log(out)
    df = tables[meta.scene_id]
    assert meta.crashed and meta.extra["end"] == "crash"
    assert 0 < meta.crash_frame == meta.n_frames - 1 == df["frame"].max() < 120
    assert meta.recorded_ego in meta.ego_candidates

    def box(r):
        c, s = np.cos(r.yaw), np.sin(r.yaw)
        corners = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [r.length / 2, r.width / 2]
        return Polygon(corners @ [[c, s], [-s, c]] + [r.x, r.y])

    # highway-env flags a crash when boxes would overlap within the step and pushes them apart: in contact.
    last = df[df["frame"] == meta.crash_frame]
    ego = box(last[last["agent_id"] == meta.recorded_ego].iloc[0])
    gap, hit = min((ego.distance(box(r)), r.agent_id) for r in last[last["agent_id"] != meta.recorded_ego].itertuples())
    assert gap < 0.05
    assert hit not in meta.ego_candidates  # the car that was hit crashed too: no example of driving
    before = df[df["frame"] == meta.crash_frame - 5]
    ego_before = box(before[before["agent_id"] == meta.recorded_ego].iloc[0])
    assert min(ego_before.distance(box(r)) for r in before[before["agent_id"] != meta.recorded_ego].itertuples()) > 1.0


def test_unknown_env_id_exits_2_and_leaves_no_folder(tmp_path, capsys):
    out = tmp_path / "logs"
    rc = main(["data", "record-highway", "--config", str(TINY), "--set", "env_id=nope-v0", "--episodes", "1",
               "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert "env_id" in err and "'nope-v0'" in err and "highway-fast-v0" in err
    assert list(tmp_path.iterdir()) == []


def test_interrupted_recording_leaves_nothing_that_looks_finished(tiny_cfg, tmp_path, monkeypatch):
    real = record.record_episode

    def dies_on_second(cfg, run_seed, episode):
        if episode == 1:
            raise KeyboardInterrupt
        return real(cfg, run_seed, episode)

    monkeypatch.setattr(record, "record_episode", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        record.record_highway(tiny_cfg, 3, seed=0, out=tmp_path / "logs", progress=False)
    assert list(tmp_path.iterdir()) == []


def test_refuses_to_replace_a_folder_that_is_not_a_scene_log(tiny_cfg, tmp_path):
    precious = tmp_path / "notes"
    precious.mkdir()
    (precious / "thesis.txt").write_text("keep me")
    with pytest.raises(DataError, match="not a scene-log folder"):
        record.record_highway(tiny_cfg, 1, seed=0, out=precious, progress=False)
    assert (precious / "thesis.txt").read_text() == "keep me"


def test_traffic_speed_sets_every_other_vehicles_speed_and_keeps_the_default_traffic_otherwise(recorded, tmp_path):
    _, metas, tables = recorded
    fast_cfg = load_config(TINY, record.HighwayRecordConfig, ["traffic_speed=[27.0, 29.0]"])
    out = tmp_path / "fast"
    record.record_highway(fast_cfg, 1, seed=0, out=out, workers=1, progress=False)
    (meta,), fast = read_scene_log(out)
    df = fast[meta.scene_id]
    first = df[df["frame"] == 0]
    others = first[first["agent_id"] != meta.recorded_ego]
    # frame 0 is the reset state: every other vehicle at its drawn speed, the ego at the env's own
    assert len(others) >= 3 and others["speed"].between(27.0, 29.0).all()
    base = tables[metas[0].scene_id]
    base_first = base[base["frame"] == 0]
    assert not base_first[base_first["agent_id"] != metas[0].recorded_ego]["speed"].between(27.0, 29.0).all()
    # the same poses at reset (only speeds change), and the ego's start is untouched
    np.testing.assert_array_equal(first[["x", "y"]].to_numpy(), base_first[["x", "y"]].to_numpy())
    ego = first["agent_id"] == meta.recorded_ego
    assert first[ego]["speed"].item() == base_first[base_first["agent_id"] == metas[0].recorded_ego]["speed"].item()
    assert meta.generator["traffic_seed"] == record.traffic_seed(0, 0)
    later = df[df["frame"] == df["frame"].max()]
    assert later[later["agent_id"] != meta.recorded_ego]["speed"].mean() > 25.0  # IDM keeps them fast
    with pytest.raises(ConfigError, match="traffic_speed"):
        load_config(TINY, record.HighwayRecordConfig, ["traffic_speed=[29.0, 27.0]"])


def test_a_cutting_in_vehicle_takes_a_gap_that_highway_envs_mobil_refuses():
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    def scene():
        road = Road(network=RoadNetwork.straight_road_network(lanes=2, length=1000.0))
        lanes = road.network.lanes_list()
        # a slow leader ahead in lane 0, the lane-1 follower 45 m behind at the same speed (IDM: 47.5 m wanted)
        me = IDMVehicle(road, lanes[0].position(100.0, 0.0), speed=25.0, target_speed=25.0)
        slow = IDMVehicle(road, lanes[0].position(125.0, 0.0), speed=15.0, target_speed=15.0)
        follower = IDMVehicle(road, lanes[1].position(55.0, 0.0), speed=25.0, target_speed=25.0)
        road.vehicles += [me, slow, follower]
        return me, follower, ("0", "1", 1)

    me, follower, target = scene()
    imposed = me.acceleration(ego_vehicle=follower, front_vehicle=me)
    assert -6.0 < imposed < -2.0  # the follower would have to brake 2-6 m/s^2
    assert not me.mobil(target)  # highway-env's default: at most 2 m/s^2 imposed
    cfg = cut_ins.CutInConfig(fraction=1.0)
    assert cut_ins.make_cutting_in([me], cfg, np.random.default_rng(0)) == [me]
    assert me.mobil(target)
    assert IDMVehicle.LANE_CHANGE_MAX_BRAKING_IMPOSED == 2.0  # class constant untouched: other vehicles keep it
    other, _, _ = scene()
    assert not other.mobil(target)
    drawn = cut_ins.make_cutting_in([other, follower], cut_ins.CutInConfig(fraction=0.0), np.random.default_rng(0))
    assert drawn == [] and not other.mobil(target)


def test_cut_in_traffic_is_never_an_ego_candidate_and_off_keeps_the_bytes(recorded, tmp_path):
    out0, metas, tables = recorded
    cfg = load_config(TINY, record.HighwayRecordConfig, ["cut_in.fraction=1.0"])
    record.record_highway(cfg, 1, seed=0, out=tmp_path / "cut", workers=1, progress=False)
    (meta,), cut = read_scene_log(tmp_path / "cut")
    others = sorted(set(cut[meta.scene_id]["agent_id"].unique()) - {meta.recorded_ego})
    assert meta.generator["cutting_in"] == [int(a) for a in others]
    assert meta.ego_candidates == [meta.recorded_ego] and len(metas[0].ego_candidates) > 1
    assert meta.generator["cut_in_seed"] == record.cut_in_seed(0, 0)
    off = load_config(TINY, record.HighwayRecordConfig, ["cut_in.fraction=0.0"])
    record.record_highway(off, 1, seed=0, out=tmp_path / "off", workers=1, progress=False)
    scene = f"{metas[0].scene_id}.parquet"
    assert next((tmp_path / "off").rglob(scene)).read_bytes() == next(out0.rglob(scene)).read_bytes()
    with pytest.raises(ConfigError, match="cut_in.fraction"):
        load_config(TINY, record.HighwayRecordConfig, ["cut_in.fraction=1.5"])


def _events_scene(gap: float):
    """Two straight lanes: a cutting-in car in lane 0 ``gap`` m (bumper) ahead of a lane-1 follower, both 25 m/s."""
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.behavior import IDMVehicle

    road = Road(network=RoadNetwork.straight_road_network(lanes=2, length=2000.0))
    lanes = road.network.lanes_list()
    cutter = IDMVehicle(road, lanes[0].position(100.0 + gap + 5.0, 0.0), speed=25.0, target_speed=25.0,
                        enable_lane_change=False)
    follower = IDMVehicle(road, lanes[1].position(100.0, 0.0), speed=25.0, target_speed=25.0, enable_lane_change=False)
    road.vehicles += [cutter, follower]
    return road, cutter, follower


def test_a_forced_cut_in_crosses_in_front_of_the_follower_which_brakes_hard():
    road, cutter, follower = _events_scene(gap=12.0)
    cfg = cut_ins.CutInConfig(fraction=1.0, forced_per_min=600.0, forced_gap_m=(8.0, 30.0), forced_slower_mps=(4.0, 4.0))
    ev = cut_ins.CutInEvents(cfg, [cutter], np.random.default_rng(0))
    fired = 0
    while not ev.log:  # 600 / min at 10 Hz: p = 1 per step
        ev.step(road, 1, {id(cutter): 0, id(follower): 1})
        fired += 1
    assert fired == 1
    (e,) = ev.log
    assert e == {"frame": 1, "kind": "cut_in", "agent": 0, "follower": 1, "gap_m": 12.0, "target_speed": 21.0}
    assert cutter.target_lane_index == follower.lane_index and cutter.target_speed == 21.0
    speeds, lateral = [], []
    for _ in range(40):  # 4 s at 10 Hz
        road.act()
        road.step(0.1)
        speeds.append(follower.speed)
        lateral.append(cutter.position[1])
    assert cutter.lane_index == follower.lane_index and abs(lateral[-1] - 4.0) < 0.3  # now in the follower's lane
    assert min(np.diff(speeds)) / 0.1 <= -5.9  # the follower's IDM brakes at its 6 m/s^2 limit
    assert not follower.crashed and not cutter.crashed
    # done: the follower is now behind it in its own lane, the side lane holds no follower - no cut-in left
    assert ev._options(road, True, (8.0, 30.0)) == []


def test_a_slow_forced_cut_in_moves_across_as_the_drawn_lateral_time_constant_says():
    road, cutter, follower = _events_scene(gap=20.0)
    cfg = cut_ins.CutInConfig(fraction=1.0, forced_per_min=600.0, forced_slower_mps=(4.0, 4.0),
                             forced_lateral_tau_s=(3.0, 3.0 + 1e-9))
    ev = cut_ins.CutInEvents(cfg, [cutter], np.random.default_rng(0))
    ev.step(road, 1, {id(cutter): 0, id(follower): 1})
    (e,) = ev.log
    assert e["lateral_tau_s"] == 3.0 and cutter.KP_LATERAL == pytest.approx(1.0 / 3.0)
    assert "KP_LATERAL" not in vars(follower)        # the class's gain everywhere else
    ys, t_cross = [], None
    for k in range(100):  # 10 s
        road.act()
        road.step(0.1)
        ys.append(cutter.position[1])
        if t_cross is None and cutter.lane_index == follower.lane_index:
            t_cross = (k + 1) * 0.1
    ys = np.array(ys)
    one_m = int(np.argmax(ys >= 1.0))                    # 1 m off its lane centre (lane 0 at y = 0, lane 1 at 4)
    across = (ys[one_m + 1] - ys[one_m - 1]) / 0.2
    assert 0.6 <= across <= 1.4                          # ~(4 - 1) / 3 = 1 m/s, as the cut_in probe's car
    assert t_cross == pytest.approx(3.0 * np.log(2.0), abs=0.4)   # 4 m -> 2 m from its new lane's centre: tau ln 2
    assert abs(ys[-1] - 4.0) < 0.5 and not follower.crashed and not cutter.crashed
    # equal ends draw nothing: the event stream and the cutter's gain stay those of before the key
    road2, cutter2, follower2 = _events_scene(gap=20.0)
    ev2 = cut_ins.CutInEvents(cut_ins.CutInConfig(fraction=1.0, forced_per_min=600.0), [cutter2], np.random.default_rng(0))
    ev2.step(road2, 1, {id(cutter2): 0, id(follower2): 1})
    assert "lateral_tau_s" not in ev2.log[0] and "KP_LATERAL" not in vars(cutter2)
    t_default = None
    for k in range(30):
        road2.act()
        road2.step(0.1)
        if t_default is None and cutter2.lane_index == follower2.lane_index:
            t_default = (k + 1) * 0.1
    assert t_default is not None and t_default < 1.5     # highway-env's own 0.6 s crosses in under 1.5 s
    with pytest.raises(ConfigError, match="forced_lateral_tau_s"):
        cut_ins.CutInConfig(fraction=1.0, forced_lateral_tau_s=(0.0, 1.0))


def test_with_anticipate_s_followers_brake_for_a_cut_in_before_it_crosses():
    """A slow cut-in (tau 3 s) 20 m ahead of a follower at equal speed: highway-env's rule takes the cutter as the
    follower's leader only once its centre is within 3 m of the lane centre (3 ln(4/3) = 0.86 s in); with
    ``anticipate_cut_ins(road, 1.5)`` as soon as its offset moved on 1.5 s at its speed across lies in the lane,
    and the follower brakes then."""
    speeds, leader = {}, {}
    for horizon in (0.0, 1.5):
        road, cutter, follower = _events_scene(gap=20.0)
        if horizon:
            cut_ins.anticipate_cut_ins(road, horizon)
        assert road.neighbour_vehicles(follower) == (None, None)   # keeping its lane, the cutter is nobody's leader
        cutter.target_lane_index, cutter.target_speed, cutter.KP_LATERAL = follower.lane_index, 21.0, 1.0 / 3.0
        v, lead = [], []
        for _ in range(8):
            road.act()
            road.step(0.1)
            v.append(follower.speed)
            lead.append(road.neighbour_vehicles(follower)[0] is cutter)
        assert abs(cutter.position[1] - 4.0) > 3.0   # 0.8 s in: still outside highway-env's 3 m
        speeds[horizon], leader[horizon] = np.array(v), lead
    assert np.all(speeds[0.0] == 25.0) and not any(leader[0.0])    # no reaction in the first 0.8 s
    first = leader[1.5].index(True)
    assert first <= 3 and all(leader[1.5][first:])                 # the leader within 0.4 s, and from then on
    assert speeds[1.5][-1] < 24.0 and np.all(np.diff(speeds[1.5][first + 1:]) < 0)   # braking


def test_anticipate_s_counts_what_an_observer_sees_a_drift_towards_the_lane_but_not_away():
    from highway_env.vehicle.kinematics import Vehicle

    road, cutter, follower = _events_scene(gap=20.0)
    cut_ins.anticipate_cut_ins(road, 1.5)
    drifter = Vehicle(road, np.array([140.0, 0.5]), heading=float(np.arcsin(1.2 / 25.0)), speed=25.0)
    road.vehicles.append(drifter)              # 3.5 m from the follower's lane centre, 1.2 m/s across towards it
    assert road.neighbour_vehicles(follower)[0] is drifter                     # 3.5 - 1.5 x 1.2 = 1.7 <= 2
    drifter.heading = -drifter.heading                                          # the same drift away from it
    assert road.neighbour_vehicles(follower)[0] is None
    drifter.heading, drifter.position = float(np.arcsin(1.2 / 25.0)), np.array([140.0, -0.5])
    assert road.neighbour_vehicles(follower)[0] is None                        # 4.5 - 1.8 = 2.7 > 2
    with pytest.raises(ConfigError, match="anticipate_s"):
        load_config(TINY, record.HighwayRecordConfig, ["anticipate_s=-1"])


def test_forced_cut_ins_can_be_limited_to_followers_closing_in():
    road, cutter, follower = _events_scene(gap=20.0)          # both at 25 m/s: closing 0
    cfg = cut_ins.CutInConfig(fraction=1.0, forced_per_min=600.0, forced_closing_mps=(1.0, 6.0))
    ev = cut_ins.CutInEvents(cfg, [cutter], np.random.default_rng(0))
    ev.step(road, 1, {id(cutter): 0, id(follower): 1})
    assert ev.log == [] and cutter.target_lane_index == cutter.lane_index
    cutter.speed = 21.0                                         # now 4 m/s slower than its follower
    ev.step(road, 2, {id(cutter): 0, id(follower): 1})
    assert [e["kind"] for e in ev.log] == ["cut_in"] and cutter.target_lane_index == follower.lane_index
    with pytest.raises(ConfigError, match="forced_closing_mps"):
        cut_ins.CutInConfig(fraction=1.0, forced_closing_mps=(3.0, 1.0))


def test_events_pick_only_gaps_in_range_and_slowdowns_lower_the_target_speed():
    road, cutter, follower = _events_scene(gap=40.0)
    cfg = cut_ins.CutInConfig(fraction=1.0, forced_per_min=600.0, brake_per_min=600.0, brake_gap_m=(5.0, 10.0),
                             brake_drop_mps=(6.0, 6.0))
    ev = cut_ins.CutInEvents(cfg, [cutter], np.random.default_rng(0))
    ev.step(road, 3, {id(cutter): 0, id(follower): 1})
    assert ev.log == [] and cutter.target_lane_index == cutter.lane_index  # 40 m: beyond forced_gap_m's 30 m
    road2, cutter2, follower2 = _events_scene(gap=20.0)
    road2.vehicles.remove(follower2)  # a follower in the cutter's own lane, 7 m behind
    from highway_env.vehicle.behavior import IDMVehicle
    rear = IDMVehicle(road2, road2.network.lanes_list()[0].position(100.0 + 20.0 + 5.0 - 12.0, 0.0), speed=25.0)
    road2.vehicles.append(rear)
    ev2 = cut_ins.CutInEvents(cfg, [cutter2], np.random.default_rng(0))
    ev2.step(road2, 3, {id(cutter2): 0, id(rear): 1})
    assert [e["kind"] for e in ev2.log] == ["slowdown"] and ev2.log[0]["gap_m"] == 7.0
    assert cutter2.target_speed == 19.0 and cutter2.target_lane_index == cutter2.lane_index
    # a follower that is itself a cutting-in vehicle is never used
    assert cut_ins.CutInEvents(cfg, [cutter2, rear], np.random.default_rng(0))._options(road2, False, (5.0, 10.0)) == []


def test_scripted_events_are_recorded_seeded_and_need_cut_in_vehicles(tmp_path):
    sets = ["cut_in.fraction=0.5", "cut_in.forced_per_min=60", "cut_in.brake_per_min=60"]
    cfg = load_config(TINY, record.HighwayRecordConfig, sets)
    record.record_highway(cfg, 1, seed=0, out=tmp_path / "a", workers=1, progress=False)
    record.record_highway(cfg, 1, seed=0, out=tmp_path / "b", workers=1, progress=False)
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    (meta,), _ = read_scene_log(tmp_path / "a")
    events = meta.generator["events"]
    assert meta.generator["events_seed"] == record.events_seed(0, 0) and events
    cutting = set(meta.generator["cutting_in"])
    for e in events:  # events are driven by cutting-in vehicles, in front of followers that are not
        assert e["agent"] in cutting and e["follower"] not in cutting
        lo, hi = cfg.cut_in.forced_gap_m if e["kind"] == "cut_in" else cfg.cut_in.brake_gap_m
        assert lo <= e["gap_m"] <= hi
    with pytest.raises(ConfigError, match="cut_in.forced_per_min"):
        load_config(TINY, record.HighwayRecordConfig, ["cut_in.forced_per_min=6"])
    with pytest.raises(ConfigError, match="cut_in.brake_gap_m"):
        load_config(TINY, record.HighwayRecordConfig, ["cut_in.fraction=0.5", "cut_in.brake_gap_m=[10.0, 5.0]"])
