"""Log-replay closed loop: kinematics, scripted crashes, the logged driver, reactive IDM agents, the CLI."""

import dataclasses
import json

import numpy as np
import pytest
from highway_env.vehicle.kinematics import Vehicle
from synthetic import AgentSpec, known_scene, scene_from_specs, straight_road, write_log

from data_tools.highway.record import HighwayRecordConfig, record_highway
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.observation import ObservationConfig
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.drivers import ConstantVelocityDriver, Decision
from eval.closed_loop.frames import ego_to_world
from eval.closed_loop.harness import run_episode
from eval.closed_loop.lane_plan import distances_at
from eval.closed_loop.metrics import aggregate, episode_metrics
from eval.closed_loop.tracker import reference_from_plan
from eval.replay.drivers import LogDriver, LoggedPlanDriver
from eval.replay.episodes import ReplayConfig, load_scene, replay_episodes
from eval.replay.evaluate import evaluate_replay
from eval.replay.kinematics import bicycle_step
from eval.replay.world import ReplaySource

CFG = ClosedLoopConfig()
EGO_X0 = 50.0


def source(log, mode, **over) -> ReplaySource:
    cfg = ReplayConfig(**over)
    return ReplaySource(tuple(replay_episodes([str(log)], None, cfg)), mode, cfg)


def deviation(a, b) -> np.ndarray:
    """(F,) distance between two episodes' ego centres at the same steps, m."""
    n = min(len(a.t), len(b.t))
    return np.hypot(*(a.state[:n, :2] - b.state[:n, :2]).T)


class Stopping(ConstantVelocityDriver):
    """Brakes in lane at 6 m/s^2 to a standstill and stays there."""

    name = "stop"

    def decide(self, world, track, replan, seed):
        return Decision(trajectory=world.lane_plan(distances_at(self.times, world.ego_state()[3], 6.0)))


class TrackSpy(ConstantVelocityDriver):
    """Constant velocity, keeping the ego track it was shown at the first replan."""

    name = "spy"

    def decide(self, world, track, replan, seed):
        if replan == 0:
            self.first = track.arrays()
        return super().decide(world, track, replan, seed)


@pytest.fixture(scope="module")
def highway_log(tmp_path_factory):
    """Three 18 s highway-fast-v0 scenes of the tiny recorder config (the expert as recorded ego)."""
    rec = dataclasses.replace(load_config(default_config_path("tiny/highway.yaml"), HighwayRecordConfig),
                              duration_s=18.0)
    out = tmp_path_factory.mktemp("replay") / "highway"
    record_highway(rec, 3, 0, out, progress=False)
    return out


def write_stopped_car_log(folder):
    """A car stands in lane 0 130 m ahead of the ego's start; the logged ego changes to lane 1 from 2 s on."""
    specs = [AgentSpec(lane=0, x0=EGO_X0, speed=25.0, change_frame=20, change_to=1),
             AgentSpec(lane=0, x0=EGO_X0 + 130.0, speed=0.0),
             AgentSpec(lane=2, x0=EGO_X0 + 10.0, speed=24.0)]
    return write_log(folder / "stopped", [scene_from_specs("stopped", specs, 200)])


def write_follower_log(folder):
    """The ego at 25 m/s in lane 0 with a car 40 m behind it at the same speed, 20 s."""
    specs = [AgentSpec(lane=0, x0=EGO_X0, speed=25.0), AgentSpec(lane=0, x0=EGO_X0 - 40.0, speed=25.0)]
    return write_log(folder / "follower", [scene_from_specs("follower", specs, 200)])


@pytest.fixture(scope="module")
def stopped_car_log(tmp_path_factory):
    return write_stopped_car_log(tmp_path_factory.mktemp("replay"))


@pytest.fixture(scope="module")
def follower_log(tmp_path_factory):
    return write_follower_log(tmp_path_factory.mktemp("replay"))


def test_kinematics_match_highway_env_vehicle_step():
    rng = np.random.default_rng(0)
    steering = rng.uniform(-0.3, 0.3, 400)
    accel = rng.uniform(-5.0, 3.0, 400)
    accel[150:200] = 6.0                      # past highway-env's MAX_SPEED of 40 m/s: its speed clip applies
    vehicle = Vehicle(None, np.array([10.0, -3.0]), heading=-0.2, speed=25.0)
    state = np.array([10.0, 3.0, 0.2, 25.0])
    top = 0.0
    for k in range(400):
        vehicle.act({"steering": -float(steering[k]), "acceleration": float(accel[k])})   # env frame: mirrored
        vehicle.step(0.1)
        state = bicycle_step(state, steering[k], accel[k], Vehicle.LENGTH, 0.1)
        world = np.array([vehicle.position[0], -vehicle.position[1], -vehicle.heading, vehicle.speed])
        np.testing.assert_allclose(state, world, rtol=0, atol=1e-9)
        top = max(top, state[3])
    assert top > 40.0 and abs(state[0] - 10.0) > 100.0   # the clip and a long path were exercised


def test_scripted_crash_in_replay_is_counted(stopped_car_log):
    for mode in ("non-reactive", "reactive"):
        src = source(stopped_car_log, mode)
        log = run_episode(ConstantVelocityDriver(ObservationConfig()), src, 0, 0, CFG)
        # anchor at 2 s: the ego (x = 100 m) is 80 m behind the stopped car's centre, 4.5 m of half lengths:
        # contact after (80 - 4.5) / 25 = 3.02 s
        assert log.crashed and log.end == "crash"
        assert log.crash_time == pytest.approx(3.0, abs=0.11)
        assert log.ttc[0] == pytest.approx((80.0 - 4.5) / 25.0, abs=1e-6)
        m = episode_metrics(log, CFG.metrics)
        assert m["collided"] and m["min_ttc_s"] == 0.0
        reference = episode_metrics(run_episode(LogDriver(), src, 0, 0, CFG), CFG.metrics)
        assert not reference["collided"]          # the logged driver changed lanes in time
        agg = aggregate([m], {0: reference["progress_m"]}, CFG.metrics)
        assert agg["collisions"] == 1 and m["score"]["score"] == 0.0


def test_the_replay_ego_ramps_its_first_command_from_the_logged_acceleration(stopped_car_log):
    # the jerk limit starts from the logged ego's acceleration into its start (here constant speed: 0), as the
    # highway-env ego's from its spawn: a plan 5 m/s faster asks for max_accel (2.2) and gets 0 + max_jerk * dt
    world, _, _ = source(stopped_car_log, "non-reactive").make(0, 0)
    world.install_tracker(CFG.tracker)
    pose, v0 = world.ego_state()[:3], float(world.ego_state()[3])
    times = np.arange(1, 13) * 0.5
    plan = ego_to_world(world.lane_plan(distances_at(times, v0 + 5.0, 0.0)), pose)
    world.follow(reference_from_plan(plan, pose, v0, 0.5))
    world.step()
    assert world.ego_state()[3] - v0 == pytest.approx(CFG.tracker.max_jerk * 0.1 * 0.1)


def test_reactive_agents_brake_for_a_stopped_ego(follower_log):
    behind = {}
    for mode in ("non-reactive", "reactive"):
        follower = []

        def seen(world, decision, anchor, plan, follower=follower):
            follower.append(world.agents()[0][0].copy())

        log = run_episode(Stopping(ObservationConfig()), source(follower_log, mode), 0, 0, CFG, on_step=seen)
        behind[mode] = (log, np.array(follower))
    log, _ = behind["non-reactive"]
    assert log.crashed                                                  # the logged follower drives on into it
    log, follower = behind["reactive"]
    assert not log.crashed and log.end == "duration" and len(log.t) == 151
    assert log.state[-1, 3] == pytest.approx(0.0, abs=0.05)
    gap = log.state[-1, 0] - follower[-1, 0] - 4.5                      # bumper to bumper, m
    assert follower[-1, 3] == pytest.approx(0.0, abs=0.05) and 1.0 < gap < 10.0
    assert np.diff(follower[:, 0]).min() >= 0.0                         # it stopped, it did not reverse


def test_non_reactive_logged_plan_reproduces_the_log_over_15s(tmp_path, highway_log):
    known = write_log(tmp_path / "known", [known_scene("known", 300)])
    src = source(known, "non-reactive")
    log = run_episode(LogDriver(), src, 0, 0, CFG)
    tracked = run_episode(LoggedPlanDriver(), src, 0, 0, CFG)
    assert len(log.t) == len(tracked.t) == 151                                   # 15 s at 10 Hz
    assert deviation(log, tracked).max() < 0.1      # lane change of the known scene (4 s) included
    # highway-env's expert: within 0.1 m where it keeps its lane; its 1-2 s lane changes are cut by the
    # tracker's pure pursuit (lookahead max(6 m, 0.45 s x speed), 11 m at 25 m/s) by up to 0.63 m
    src = source(highway_log, "non-reactive")
    devs = []
    for ep in range(len(src.episodes)):
        log, tracked = run_episode(LogDriver(), src, 0, ep, CFG), run_episode(LoggedPlanDriver(), src, 0, ep, CFG)
        changes = episode_metrics(log, CFG.metrics)["lane_changes"]
        devs.append((changes, deviation(log, tracked).max()))
        assert len(log.t) == 151 and not tracked.crashed
    assert all(d < 0.1 for c, d in devs if c == 0) and any(c == 0 for c, _ in devs)
    assert all(d < 0.7 for c, d in devs if c > 0)


def test_log_reference_replays_the_log_exactly_and_scores_one(highway_log):
    src = source(highway_log, "non-reactive")
    result = evaluate_replay([], src, len(src.episodes), 0, CFG, progress=False)
    a = result["drivers"]["log"]["aggregate"]
    assert a["collisions"] == 0 and a["mean_progress_ratio"] == 1.0 and a["off_road_rate"] == 0.0
    assert a["score"] == 1.0
    assert result["drivers"]["log-tracked"]["aggregate"]["collisions"] == 0
    key = src.episodes[0]
    scene = load_scene(key.log, key.scene_id)
    logged = scene.dense.state[key.frame:key.frame + 151, scene.dense.columns_of([key.ego])[0], :4]
    log = run_episode(LogDriver(), src, 0, 0, CFG)
    np.testing.assert_array_equal(log.state[:, :2], logged[:, :2])
    np.testing.assert_array_equal(log.state[:, 3], logged[:, 3])
    reactive = evaluate_replay([], source(highway_log, "reactive"), len(src.episodes), 0, CFG, progress=False)
    assert reactive["drivers"]["log"]["aggregate"]["collisions"] == 0


def test_ego_track_starts_with_the_logged_past_and_episodes_repeat(highway_log):
    src = source(highway_log, "reactive")
    spy = TrackSpy(ObservationConfig())
    first = run_episode(spy, src, 0, 1, CFG)
    states, mask = spy.first
    key = src.episodes[1]
    scene = load_scene(key.log, key.scene_id)
    col = scene.dense.columns_of([key.ego])[0]
    assert mask.all() and len(states) == 21
    np.testing.assert_array_equal(states[:-1], scene.dense.state[key.frame - 20:key.frame, col, :4])
    again = run_episode(TrackSpy(ObservationConfig()), src, 0, 1, CFG)
    np.testing.assert_array_equal(first.state, again.state)


def test_cli_writes_one_report_with_the_log_rows(tmp_path, highway_log):
    out = tmp_path / "report"
    rc = main(["eval", "replay", "--logs", str(highway_log), "--planner", "cv", "--mode", "reactive",
               "--horizon-s", "10", "--episodes", "2", "--out", str(out)])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["order"] == ["cv", "log-tracked", "log"] and metrics["mode"] == "reactive"
    assert [len(metrics["drivers"][k]["episodes"]) for k in metrics["order"]] == [2, 2, 2]
    assert max(m["duration_s"] for m in metrics["drivers"]["log"]["episodes"]) == 10.0
    assert "| cv |" in (out / "report.md").read_text()


def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, highway_log, capsys):
    off_road = tmp_path / "off_road"
    meta, df = scene_from_specs("off", [AgentSpec(lane=0, x0=EGO_X0, speed=25.0)], 100)
    meta.road = straight_road()
    meta.road.lanes = [dataclasses.replace(ln, centerline=ln.centerline + [0.0, 100.0]) for ln in meta.road.lanes]
    write_log(off_road, [(meta, df)])
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.json").write_text(json.dumps({"model": "mlp", "observation": {"lanes_ahead": True}}))
    slow = tmp_path / "slow"
    slow.mkdir()
    (slow / "config.json").write_text(json.dumps({"model": "mlp", "observation": {"dt": 0.25}}))
    cases = [
        (["--logs", str(highway_log), "--scenes", "nope", "--planner", "cv"], "nope"),
        (["--logs", str(highway_log), "--planner", "cv", "--mode", "sideways"], "sideways"),
        (["--logs", str(off_road), "--planner", f"mlp={run}"], "lane geometry"),
        (["--logs", str(highway_log), "--planner", f"mlp={slow}"], "observation.dt is 0.25 s"),
        (["--logs", str(highway_log), "--planner", "expert"], "expert"),
        (["--logs", str(highway_log), "--planner", "cv", "--episodes", "9"], "9 asked"),
    ]
    for args, named in cases:
        out = tmp_path / "out"
        assert main(["eval", "replay", *args, "--out", str(out)]) == 2
        assert named in capsys.readouterr().err
        assert not out.exists() and not list(tmp_path.glob(".out*"))


def test_a_learned_planner_drives_replay_through_the_cli(tmp_path, pipeline):
    out = tmp_path / "report"
    rc = main(["eval", "replay", "--logs", str(pipeline / "logs"), "--scenes", "known-000", "--planner",
               f"mlp={pipeline / 'run'}", "--mode", "reactive", "--episodes", "1", "--out", str(out)])
    assert rc == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["order"] == ["mlp", "log-tracked", "log"]
    (ep,) = metrics["drivers"]["mlp"]["episodes"]
    assert ep["replans"] == 30 and ep["fallbacks"] == 0 and ep["duration_s"] == 15.0   # 15 s at 2 Hz, usable plans
    assert metrics["episode_keys"] == [{"log": str(pipeline / "logs"), "scene_id": "known-000", "ego": 0, "frame": 20}]


def test_replay_of_a_highd_import_on_both_carriageways(tmp_path):
    from data_tools.highd.fixture import write_highd_fixture
    from data_tools.highd.importer import import_highd

    write_highd_fixture(*known_scene(), tmp_path / "highd", 1)
    import_highd(tmp_path / "highd", tmp_path / "logs", progress=False)
    src = source(tmp_path / "logs", "reactive", egos="candidates")
    scene = load_scene(src.episodes[0].log, src.episodes[0].scene_id)
    heading = {round(abs(float(scene.dense.state[k.frame, scene.dense.columns_of([k.ego])[0], 2])))
               for k in src.episodes}
    assert heading == {0, 3}                           # egos eastbound and westbound (yaw ~ pi)
    assert len(src.episodes) == 24                     # 12 tracks, anchors at 2 s and 17 s
    for ep in (0, 9, 12, 21):                          # eastbound and westbound, a lane change on each
        log, tracked = run_episode(LogDriver(), src, 0, ep, CFG), run_episode(LoggedPlanDriver(), src, 0, ep, CFG)
        assert not log.crashed and not tracked.crashed and deviation(log, tracked).max() < 0.1
        assert episode_metrics(log, CFG.metrics)["progress_m"] > 0.0    # along its own carriageway's lanes


def test_split_replays_only_the_scenes_of_that_split_of_the_samples(tmp_path, pipeline, capsys):
    splits = json.loads((pipeline / "samples" / "manifest.json").read_text())["splits"]
    out = tmp_path / "report"
    rc = main(["eval", "replay", "--logs", str(pipeline / "logs"), "--data", str(pipeline / "samples"), "--split",
               "test", "--planner", "cv", "--out", str(out)])
    assert rc == 0
    keys = json.loads((out / "metrics.json").read_text())["episode_keys"]
    assert keys and {k["scene_id"] for k in keys} == set(splits["test"]["scenes"])
    assert main(["eval", "replay", "--logs", str(pipeline / "logs"), "--split", "test", "--planner", "cv",
                 "--out", str(tmp_path / "no")]) == 2
    assert "--data" in capsys.readouterr().err and not (tmp_path / "no").exists()
    assert main(["eval", "replay", "--logs", str(pipeline / "logs"), "--data", str(pipeline / "samples"),
                 "--split", "holdout", "--planner", "cv", "--out", str(tmp_path / "no")]) == 2
    assert "holdout" in capsys.readouterr().err and not (tmp_path / "no").exists()


def test_episodes_are_spread_over_the_selection_first_and_last_included():
    from eval.replay.cli import spread

    items = list(range(10))
    assert spread(items, None) == items and spread(items, 1) == [0] and spread(items, 10) == items
    assert spread(items, 4) == [0, 3, 6, 9] and spread(items, 2) == [0, 9]
    with pytest.raises(ConfigError, match="11 asked, the selection holds 10"):
        spread(items, 11)


def test_the_leader_search_box_keeps_every_leader(highway_log, follower_log, monkeypatch):
    """Reactive replay with the ego braking to a standstill (its followers must find it, and the cars behind them
    their leaders): testing only the pairs inside each agent's path box gives every agent the very states of
    testing every pair, step for step."""
    import eval.replay.idm as idm

    def agents_of(log, episode, mode="reactive"):
        states = []
        run_episode(Stopping(ObservationConfig()), source(log, mode), 0, episode, CFG,
                    on_step=lambda world, *_: states.append(world.agents()[0].copy()))
        return np.array(states)

    episodes = ((highway_log, 0), (highway_log, 1), (highway_log, 2), (follower_log, 0))
    runs = {}
    for box in (True, False):
        monkeypatch.setattr(idm, "LEADER_BOX", box)
        runs[box] = [agents_of(log, episode) for log, episode in episodes]
    for (log, episode), fast, every in zip(episodes, runs[True], runs[False], strict=True):
        assert np.array_equal(fast, every)
        logged = agents_of(log, episode, "non-reactive")
        n = min(len(fast), len(logged))
        assert not np.array_equal(fast[:n], logged[:n])   # some agent left its log: leaders were found, braked for
