"""``drivebet data dagger``: a tiny planner drives, the expert labels branches, ``data build`` consumes them."""

import numpy as np
import pytest
from tiny_pipeline import record_and_build

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.samples import load_samples
from drivebet.scenelog import read_scene_log
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec, make_driver
from eval.closed_loop.harness import run_episode
from eval.dagger import since_lane_change

TINY_CL = str(default_config_path("tiny/closed_loop.yaml"))
DRIVE = ["--config", TINY_CL, "--set", "duration_s=4.0", "--episodes", "1", "--seed", "5", "--no-progress"]


@pytest.fixture(scope="module")
def mlp_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("dagger")
    record_and_build(root, 2, "{train: 0.5, val: 0.5, test: 0.0}")
    assert main(["train", "--config", str(default_config_path("tiny/mlp.yaml")), "--data", str(root / "samples"),
                 "--out", str(root / "mlp"), "--set", "train.steps=20"]) == 0
    return root


def test_dagger_labels_the_planners_states_with_the_expert_and_build_takes_one_sample_per_branch(mlp_run, tmp_path):
    out = tmp_path / "dagger"
    assert main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(out), *DRIVE]) == 0
    metas, tables = read_scene_log(out)
    # 4 s driven; a branch every 1 s once 2 s of track (21 frames) are behind the ego: steps 30 and 40
    assert [m.scene_id for m in metas] == ["dagger-highway-fast-v0-5-0000-0030", "dagger-highway-fast-v0-5-0000-0040"]
    cfg = load_config(TINY_CL, ClosedLoopConfig, ["duration_s=4.0"])
    log = run_episode(make_driver(DriverSpec("mlp", str(mlp_run / "mlp")), cfg), "highway-fast-v0", 5, 0, cfg)
    for m in metas:
        ego = m.recorded_ego
        assert m.source == "dagger" and m.ego_candidates == [ego] and m.perturbed == {ego: [[0, 20]]}
        assert m.n_frames == 81 or m.crashed  # 2 s of the planner + 6 s of the expert
        track = tables[m.scene_id].query("agent_id == @ego").sort_values("frame")
        step = m.generator["branch_step"]
        # frames 0..20 are the planner's own closed-loop driving, untouched by the branch's copy
        np.testing.assert_allclose(track[["x", "y", "yaw", "speed"]].to_numpy()[:21], log.state[step - 20:step + 1],
                                   atol=1e-9)
        # the expert's lane-change timer starts where the planner's last change left it (or free: 3 s)
        lanes = track["lane_id"].to_numpy()[:21]
        changed = np.flatnonzero(lanes[1:] != lanes[:-1])
        assert m.extra["since_change_s"] == (pytest.approx((20 - changed[-1] - 1) * 0.1) if len(changed) else cfg.expert.min_interval_s)
        if step < len(log.state) - 1:  # from there the expert drives: not the planner's continuation
            rest = log.state[step + 1:, :2]
            assert np.abs(track[["x", "y"]].to_numpy()[21:21 + len(rest)] - rest).max() > 0.05
    samples = tmp_path / "samples"
    assert main(["data", "build", "--config", str(default_config_path("tiny/samples.yaml")), "--split", "train",
                 "--logs", str(out), "--out", str(samples), "--no-progress"]) == 0
    a = load_samples(samples, "train")
    # only the anchor at the branch (2.0 s): earlier anchors' futures hold the planner's frames
    assert sorted(a["anchor_t"].round(6).tolist()) == [2.0] * sum(not m.crashed for m in metas)
    again = tmp_path / "again"
    assert main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(again), *DRIVE]) == 0
    files = sorted(p.relative_to(out) for p in out.rglob("*") if p.is_file())
    assert all((again / p).read_bytes() == (out / p).read_bytes() for p in files)


def test_the_labelling_experts_lane_change_timer_reads_the_planners_last_change():
    # frames 0.1 s apart, the branch state last; agent 7 is the ego, agent 3 changes lanes too (ignored)
    def rows(ego_lanes, other_lanes):
        return [{"agent_id": np.array([3, 7]), "lane_id": np.array([o, e])} for e, o in zip(ego_lanes, other_lanes, strict=True)]
    assert since_lane_change(rows([1, 1, 1, 2, 2], [0, 0, 0, 0, 0]), 7, 3.0) == pytest.approx(0.1)
    assert since_lane_change(rows([1, 2, 2, 2, 2], [0, 0, 0, 0, 0]), 7, 3.0) == pytest.approx(0.3)
    assert since_lane_change(rows([2, 1, 1, 1, 1], [0, 0, 1, 1, 2]), 7, 3.0) == pytest.approx(0.3)
    assert since_lane_change(rows([1, 1, 1, 1, 1], [0, 1, 2, 1, 0]), 7, 3.0) == 3.0   # kept its lane: free


def test_dagger_rejects_a_label_interval_off_the_simulation_step(mlp_run, tmp_path, capsys):
    rc = main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(tmp_path / "x"), "--label-every-s",
               "0.25", *DRIVE])
    assert rc == 2 and "--label-every-s" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_dagger_labelling_expert_takes_config_overrides(mlp_run, tmp_path):
    # the demo labels with no random lane-change wishes (configs/demo.yaml dagger.label_overrides)
    out = tmp_path / "dagger"
    assert main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(out), *DRIVE,
                 "--set", "expert.discretionary_rate=[0.0, 0.0]"]) == 0
    metas, _ = read_scene_log(out)
    assert len(metas) == 2 and all(m.extra["expert"]["discretionary_rate"] == 0.0 for m in metas)
    assert main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(tmp_path / "default"), *DRIVE]) == 0
    default, _ = read_scene_log(tmp_path / "default")
    assert all(0.05 <= m.extra["expert"]["discretionary_rate"] <= 0.15 for m in default)


def test_an_anticipating_labeller_brakes_for_a_car_drifting_into_its_lane_before_it_arrives():
    # the recordings' teacher counts a car as in its lane once its offset, moved on anticipate_s at its speed
    # across, lies in the lane (record-highway anticipate_s); the labelling branch must drive by the same rule

    from highway_env.vehicle.kinematics import Vehicle

    from data_tools.highway.env import make_env
    from data_tools.highway.expert import ExpertConfig
    from eval.closed_loop.world import HighwayWorld
    from eval.dagger import _Frames, branch_scene

    env = make_env("highway-fast-v0", {"vehicles_count": 1}, seed=3)
    base = env.unwrapped
    ego, road = base.vehicle, base.road
    lane = road.network.get_lane(ego.lane_index)
    side = road.network.get_lane((*ego.lane_index[:2], ego.lane_index[2] + 1 if ego.lane_index[2] < 2 else 1))
    s0 = lane.local_coordinates(ego.position)[0]
    ego.speed = 25.0
    # 30 m ahead in the next lane (4 m off the ego lane's centre) at 20 m/s, drifting towards it at 2 m/s:
    # in the ego lane (offset < 2 m) after 1 s; within 1.5 s' anticipation (4 - 3 = 1 m) at once
    toward = np.sign(lane.local_coordinates(side.position(s0, 0.0))[1])
    drift = -toward * np.arcsin(2.0 / 20.0)
    car = Vehicle(road, side.position(s0 + 30.0, 0.0), lane.heading_at(s0) + drift, 20.0)
    road.vehicles = [ego, car]
    frames = _Frames(road, {})
    history = [frames.rows(road.vehicles)] * 21
    cfg = ExpertConfig(desired_speed=(25.0, 25.0), time_headway=(1.5, 1.5), politeness=(0.0, 0.0),
                       discretionary_rate=(0.0, 0.0))
    speeds = {}
    for anticipate in (0.0, 1.5):
        meta, df = branch_scene(HighwayWorld(env), list(history), frames, cfg, np.random.default_rng(0), 10,
                                f"b{anticipate}", anticipate_s=anticipate)
        assert meta.extra["anticipate_s"] == anticipate
        speeds[anticipate] = df.query("agent_id == 0").sort_values("frame")["speed"].to_numpy()[21:]
    assert road.vehicles == [ego, car] and ego.speed == 25.0            # the branch drove a copy
    # anticipating, the expert brakes at once; without, it keeps its speed until the car is in its lane
    assert speeds[1.5][4] < speeds[0.0][4] - 0.3
    assert abs(speeds[0.0][4] - 25.0) < 0.3
    env.close()


def test_dagger_rejects_a_negative_anticipation(mlp_run, tmp_path, capsys):
    rc = main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(tmp_path / "x"), "--anticipate-s",
               "-1", *DRIVE])
    assert rc == 2 and "--anticipate-s" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def test_dagger_in_a_scenario_labels_under_its_hazard_which_goes_on_acting_in_the_branches(mlp_run, tmp_path):
    # cut-in scenario with the cut-in due at 3.0 s: the branch at 2.0 s (step 20 + history) starts before it;
    # the scripted car must still cut into the ego's lane inside that branch (the hazard is copied with the
    # road and acts there), which highway-env's own traffic (lane changes off for it) never would
    import yaml

    from drivebet.config import default_config_path as shipped
    scenario = yaml.safe_load(open(shipped("scenarios/cut-in.yaml")))
    scenario["cut_in"].update(start_s=[3.0, 3.0], time_gap_s=[0.8, 0.8], lateral_time_s=[0.6, 0.6])
    path = tmp_path / "cut.yaml"
    path.write_text(yaml.safe_dump(scenario))
    out = tmp_path / "dagger"
    assert main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(out), "--scenario", str(path),
                 "--config", TINY_CL, "--set", "duration_s=3.0", "--episodes", "1", "--seed", "5",
                 "--no-progress"]) == 0
    metas, tables = read_scene_log(out)
    assert [m.scene_id for m in metas] == ["dagger-cut-5-0000-0030"]
    m = metas[0]
    assert m.generator["scenario"] == "cut" and m.generator["env_id"] == "highway-fast-v0"
    df = tables[m.scene_id]
    ego = df[df.agent_id == m.recorded_ego].sort_values("frame")
    # the cut-in car: the one vehicle that takes the ego's lane (at the branch) during the expert's future
    at_branch = int(ego["lane_id"].to_numpy()[20])
    others = df[(df.agent_id != m.recorded_ego) & (df.frame > 20)]
    before = df[(df.agent_id != m.recorded_ego) & (df.frame == 20)].set_index("agent_id")["lane_id"]
    movers = {int(a) for a, g in others.groupby("agent_id")
              if a in before.index and before[a] != at_branch and (g["lane_id"] == at_branch).any()}
    assert len(movers) == 1
    # and in the planner's own 2 s before the branch nobody had moved into that lane yet
    hist = df[(df.agent_id.isin(movers)) & (df.frame <= 20)]
    assert (hist["lane_id"] != at_branch).all()


def test_a_keep_lane_labeller_brakes_behind_a_slow_car_the_default_one_passes(mlp_run, tmp_path):
    # 30 m behind a car 10 m/s slower, the lane beside free: the default expert (MOBIL) changes lanes within the
    # 6 s branch; --keep-lane's (ExpertConfig.keeping_lane) stays in its lane and slows to the car's speed
    from highway_env.vehicle.kinematics import Vehicle

    from data_tools.highway.env import make_env
    from data_tools.highway.expert import ExpertConfig
    from eval.closed_loop.world import HighwayWorld
    from eval.dagger import _Frames, branch_scene

    env = make_env("highway-fast-v0", {"vehicles_count": 1}, seed=3)
    base = env.unwrapped
    ego, road = base.vehicle, base.road
    lane = road.network.get_lane(ego.lane_index)
    s0 = lane.local_coordinates(ego.position)[0]
    ego.speed = 25.0
    road.vehicles = [ego, Vehicle(road, lane.position(s0 + 30.0, 0.0), lane.heading_at(s0), 15.0)]
    frames = _Frames(road, {})
    history = [frames.rows(road.vehicles)] * 21
    cfg = ExpertConfig(desired_speed=(25.0, 25.0), time_headway=(1.5, 1.5), politeness=(0.0, 0.0),
                       discretionary_rate=(0.0, 0.0))
    keep = cfg.keeping_lane()
    assert keep.discretionary_rate == (0.0, 0.0) and keep.min_acc_gain == float("inf") and cfg.min_acc_gain == 0.2
    ego_rows = {}
    for name, c in (("default", cfg), ("keep", keep)):
        _, df = branch_scene(HighwayWorld(env), list(history), frames, c, np.random.default_rng(0),
                             60, name)
        ego_rows[name] = df.query("agent_id == 0").sort_values("frame").iloc[21:]
    start_lane = int(ego_rows["keep"]["lane_id"].iloc[0])
    assert (ego_rows["default"]["lane_id"] != start_lane).any()
    assert (ego_rows["keep"]["lane_id"] == start_lane).all()
    assert ego_rows["keep"]["speed"].iloc[-1] < 17.0 < ego_rows["default"]["speed"].iloc[-1]
    env.close()
    # the CLI flag: no wishes in the labels' expert parameters, the run otherwise as without it
    out = tmp_path / "keep"
    assert main(["data", "dagger", "--planner", str(mlp_run / "mlp"), "--out", str(out), *DRIVE, "--keep-lane"]) == 0
    metas, _ = read_scene_log(out)
    assert len(metas) == 2 and all(m.extra["expert"]["discretionary_rate"] == 0.0 for m in metas)


def _middle_lane_branch(others: list[tuple[int, float, float]], wishes: dict[str, int], steps: int = 60,
                        speed: float = 25.0):
    """The expert's branch of a highway-fast-v0 ego in the middle lane (1) at 100 m, ``speed``, with ``others``
    (lane, m ahead, speed) the only other vehicles, ``steps`` long, once per ``wishes`` name -> wish; 21 planner
    frames of the start as its history and an expert of desired speed 25 m/s, no wishes or politeness of its own.
    Returns {name: (meta, the branch's scene-log rows)}."""
    from highway_env.vehicle.kinematics import Vehicle

    from data_tools.highway.env import make_env
    from data_tools.highway.expert import ExpertConfig
    from eval.closed_loop.world import HighwayWorld
    from eval.dagger import _Frames, branch_scene

    env = make_env("highway-fast-v0", {"vehicles_count": 1}, seed=3)
    base = env.unwrapped
    ego, road = base.vehicle, base.road
    ego.lane_index = ego.target_lane_index = ego.lane_index[:2] + (1,)
    lane = road.network.get_lane(ego.lane_index)
    s0 = 100.0
    ego.position, ego.heading, ego.speed = lane.position(s0, 0.0), lane.heading_at(s0), speed
    road.vehicles = [ego]
    for index, ahead, speed in others:
        other = road.network.get_lane(ego.lane_index[:2] + (index,))
        road.vehicles.append(Vehicle(road, other.position(s0 + ahead, 0.0), other.heading_at(s0), speed))
    frames = _Frames(road, {})
    history = [frames.rows(road.vehicles)] * 21
    cfg = ExpertConfig(desired_speed=(25.0, 25.0), time_headway=(1.5, 1.5), politeness=(0.0, 0.0),
                       discretionary_rate=(0.0, 0.0))
    out = {}
    for name, wish in wishes.items():
        out[name] = branch_scene(HighwayWorld(env), list(history), frames, cfg,
                                 np.random.default_rng(0), steps, name, wish=wish)
    assert "frame" not in history[0]  # the caller's rows are not written to
    env.close()
    return out


def test_a_labelling_experts_refused_wish_reaches_the_log_and_the_build_reads_it():
    # middle lane, 20 m behind a car 10 m/s slower, a car alongside in each lane beside at the ego's speed: MOBIL
    # wants out of the lane and may not (until the braking ego falls behind the cars beside), so the expert's
    # frames carry its refused wish, the planner's and the other vehicles' carry 0, and refused_sides - what a
    # build with refused_wish_commands reads - finds it
    from data_tools.build.anchors import refused_sides
    from data_tools.build.scene import dense_scene

    meta, df = _middle_lane_branch([(1, 20.0, 15.0), (0, 0.0, 25.0), (2, 0.0, 25.0)], {"refused": 0}, 30)["refused"]
    wish = df.pivot(index="frame", columns="agent_id", values="refused_wish").to_numpy()
    assert (wish[:21] == 0).all() and (wish[:, 1:] == 0).all()  # the planner's frames; the other vehicles
    refused = np.flatnonzero(wish[:, 0])
    assert len(refused) and set(wish[refused, 0].tolist()) <= {1, 2}
    lanes = df.query("agent_id == 0").sort_values("frame")["lane_id"].to_numpy()
    assert (lanes[:refused[-1] + 1] == lanes[0]).all()  # refused while it stays; it changes once free
    dense = dense_scene(df, meta.n_frames, "refused")
    col = np.array([list(dense.agent_ids).index(0)])
    first = refused[0]
    assert refused_sides(dense, col, np.array([first - 5]), 10)[0] == wish[first, 0]
    assert refused_sides(dense, col, np.array([first - 5]), 4)[0] == 0  # outside the window


def test_a_labelling_expert_told_a_drawn_side_changes_into_a_free_lane_and_refuses_a_blocked_one():
    # middle lane at 25 m/s, nothing ahead, a car alongside in the left lane, the right lane free; an expert
    # without wishes or incentive keeps its lane; wishing right (a drawn right command) it changes right within
    # the 6 s branch; wishing left it refuses (REFUSED_LEFT in its frames) and keeps its lane
    from data_tools.highway.expert import LEFT, RIGHT
    from drivebet.scenelog import REFUSED_LEFT

    out = {}
    for name, (meta, df) in _middle_lane_branch([(0, 0.0, 25.0)], {"none": 0, "right": RIGHT, "left": LEFT}).items():
        rows = df.query("agent_id == 0").sort_values("frame").iloc[21:]
        out[name] = (meta, rows["lane_id"].to_numpy(), rows["refused_wish"].to_numpy())
    start = out["none"][1][0]
    assert (out["none"][1] == start).all() and not out["none"][2].any() and "wish" not in out["none"][0].extra
    assert (out["right"][1] != start).any() and out["right"][0].extra["wish"] == RIGHT
    assert (out["left"][1] == start).all() and out["left"][0].extra["wish"] == LEFT
    assert (out["left"][2][:10] == REFUSED_LEFT).all()            # refused at once, while the car is alongside


def test_an_expert_standing_behind_a_stopped_car_is_no_label_for_a_labeller_that_may_pass():
    # standing 8 m behind a stopped car, the lanes beside free: highway-env's MOBIL does not pull out below
    # 1 m/s, so the expert stands the whole branch - `stands` finds it (the labeller then drops the branch unless
    # it keeps its lane); rolling at 25 m/s behind the same car it changes lanes and does not stand
    from eval.dagger import stands

    standing = _middle_lane_branch([(1, 8.0, 0.0)], {"standing": 0}, speed=0.0)["standing"][1]
    rolling = _middle_lane_branch([(1, 60.0, 0.0)], {"rolling": 0})["rolling"][1]
    assert stands(standing, 0, 21) and not stands(rolling, 0, 21)
    assert standing.query("agent_id == 0 and frame > 20")["speed"].max() < 1.0
    assert rolling.query("agent_id == 0")["lane_id"].nunique() == 2


def test_the_labeller_drops_a_standing_branch_unless_it_keeps_its_lane():
    # the ego stands 8 m behind a stopped car: the default labeller's branch stands (no label), the keep-lane
    # labeller's standing is its answer (one label)
    from dataclasses import replace

    from highway_env.vehicle.kinematics import Vehicle

    from data_tools.highway.env import make_env
    from drivebet.observation import ObservationConfig
    from eval.closed_loop.world import HighwaySource, HighwayWorld
    from eval.dagger import _Labeller

    cfg = load_config(TINY_CL, ClosedLoopConfig)
    obs_cfg = ObservationConfig()
    labels = {}
    for name, c in (("default", cfg), ("keep", replace(cfg, expert=cfg.expert.keeping_lane()))):
        env = make_env("highway-fast-v0", {"vehicles_count": 1}, seed=3)
        ego, road = env.unwrapped.vehicle, env.unwrapped.road
        lane = road.network.get_lane(ego.lane_index)
        ego.position, ego.heading, ego.speed = lane.position(100.0, 0.0), lane.heading_at(100.0), 0.0
        road.vehicles = [ego, Vehicle(road, lane.position(108.0, 0.0), lane.heading_at(100.0), 0.0)]
        labeller = _Labeller(HighwaySource("highway-fast-v0"), 0, 0, c, obs_cfg, obs_cfg.track_len, "standing")
        world = HighwayWorld(env)
        for _ in range(obs_cfg.track_len):
            labeller(world, None, None, None)
        labels[name] = len(labeller.scenes)
        env.close()
    assert labels == {"default": 0, "keep": 1}


def test_a_vehicle_taken_off_the_road_never_lends_its_agent_id_to_a_later_one():
    """DAgger's frames key agents by id(vehicle): a vehicle removed mid-episode (a hazard clearing room) stays held,
    so none placed after it - even at a freed address - takes its agent id (the bug made round-5 labels differ
    between two runs of the same seed)."""
    import gc

    import gymnasium as gym
    from highway_env.vehicle.kinematics import Vehicle

    from eval.dagger import _Frames

    env = gym.make("highway-fast-v0")
    env.reset(seed=0)
    road = env.unwrapped.road
    frames = _Frames(road, {})
    first = frames.rows(road.vehicles)["agent_id"].tolist()
    gone = road.vehicles.pop()                     # off the road and dropped: only the frames could hold it now
    gone_id = first[-1]
    del gone
    gc.collect()
    later = []
    for k in range(200):                           # new vehicles would land on the freed address without the hold
        v = Vehicle(road, [10.0 * k, 0.0], speed=20.0)
        road.vehicles.append(v)
        later += frames.rows([v])["agent_id"].tolist()
        road.vehicles.pop()
        del v
        gc.collect()
    assert gone_id not in later and len(set(later)) == 200 and min(later) == max(first) + 1
    env.close()
