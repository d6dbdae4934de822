"""Behaviour probes: scripted scenes through the observation builder, each criterion on hand-built
plans whose verdict is known, the constant-velocity reference, and the CLI end to end."""

from __future__ import annotations

import json

import numpy as np
import pytest
from command_runs import known_samples, tiny_vqbet

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.observation import ObservationConfig, build_observation, observation_features
from drivebet.planner import Plan
from drivebet.road import RoadGeometry
from eval.planners import ConstantVelocityPlanner
from eval.probes.cases import build_cases, probe_road
from eval.probes.config import FAMILIES, ProbesConfig
from eval.probes.judge import judge, plan_cases, summarise
from eval.probes.report import speed_table

OBS = ObservationConfig()
TIMES = np.arange(1, 13) * 0.5  # s, the plans' waypoint times


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(default_config_path("tiny/probes.yaml"), ProbesConfig)
    geometry = RoadGeometry(probe_road(cfg))
    return cfg, geometry, build_cases(cfg, OBS)


class ScriptedPlanner:
    """Returns ``fn(obs)`` (B, T, 3) ego-frame plans for every sample; records the observations it saw."""

    def __init__(self, fn):
        self.fn = fn
        self.seen = []

    def plan(self, obs, num_samples=1, greedy=False, temperature=1.0, top_k=None, seed=None):
        self.seen.append(obs)
        traj = np.asarray(self.fn(obs), dtype=np.float32)
        return Plan(trajectories=np.repeat(traj[:, None], num_samples, axis=1), codes=None, probs=None)


def _passes(setup, family, fn):
    cfg, geometry, cases = setup
    plans = plan_cases(ScriptedPlanner(fn), cases[family], geometry, OBS, cfg, seed=0)
    return judge(cases[family], plans, geometry, cfg, 0.5)["passed"]


def _straight(obs, y=None, x=None):
    """x = speed * t (or ``x``), y given per waypoint (or 0), yaw 0: (B, T, 3)."""
    v = obs["ego_state"][:, 0].astype(np.float64)
    out = np.zeros((len(v), len(TIMES), 3))
    out[..., 0] = v[:, None] * TIMES if x is None else x
    out[..., 1] = 0.0 if y is None else y
    return out


def _cv():
    return ConstantVelocityPlanner.from_features(observation_features(OBS))


def test_probe_road_is_highway_fast_v0s_road_and_the_live_scene_agrees_with_the_scripted_boxes(setup):
    from highway_env.vehicle.kinematics import Vehicle

    from data_tools.highway.env import make_env
    from eval.closed_loop.world import HighwayWorld

    cfg, _, cases = setup
    env = make_env("highway-fast-v0", {"vehicles_count": 0}, seed=0)
    scene = HighwayWorld(env)
    ours = probe_road(cfg).lanes
    assert [(ln.width, ln.centerline[0, 1]) for ln in scene.road.lanes] == [(ln.width, ln.centerline[0, 1]) for ln in ours]
    # a cut-in case re-enacted in highway-env (its y axis points down): the live scene's boxes are the scripted ones
    snap = cases["cut_in"].snapshot
    ego_row, car = snap.ego_track[0, -1], snap.agents[0, 0]
    scene.ego.position = np.array([ego_row[0], -ego_row[1]])
    scene.ego.heading, scene.ego.speed = -ego_row[2], ego_row[3]
    other = Vehicle(env.unwrapped.road, [car[0], -car[1]], heading=-car[2], speed=float(np.hypot(car[3], car[4])))
    env.unwrapped.road.vehicles.append(other)
    agents, _ = scene.agents()
    np.testing.assert_allclose(agents[0], car, atol=1e-9)
    np.testing.assert_allclose(scene.ego_state(), ego_row, atol=1e-9)
    assert (scene.ego.LENGTH, scene.ego.WIDTH) == tuple(snap.ego_size[0])
    env.close()


def test_scripted_observations_are_the_builders_and_hold_the_scripted_physics(setup):
    cfg, geometry, cases = setup
    spy = ScriptedPlanner(_straight)
    for family, c in cases.items():
        spy.seen.clear()
        plan_cases(spy, c, geometry, OBS, cfg, seed=0)
        want = build_observation(c.snapshot, geometry, OBS, c.command)
        for obs in spy.seen:  # greedy and sampled passes see exactly the builder's arrays
            assert set(obs) == set(want), family
            for k in want:
                np.testing.assert_array_equal(obs[k], want[k], err_msg=f"{family}.{k}")
    obs = build_observation(cases["lateral_offset"].snapshot, geometry, OBS)
    p = cases["lateral_offset"].params
    assert [q["offset_m"] for q in p[:2]] == [-0.2, 0.5] and p[0]["lane"] == "left"
    np.testing.assert_allclose(obs["ego_state"][:2, :7], [[25, 0, 0, -0.2, 0, 2, 3], [25, 0, 0, 0.5, 0, 2, 3]], atol=1e-5)
    np.testing.assert_allclose(obs["ego_history"][0, 0], [-50.0, 0.0, 0.0, 25.0], atol=1e-4)  # t = -2 s
    obs = build_observation(cases["heading_error"].snapshot, geometry, OBS)
    psi = cases["heading_error"].params[0]["heading_rad"]
    assert psi == 0.02 and obs["ego_state"][0, 4] == pytest.approx(0.02, abs=1e-6)
    np.testing.assert_allclose(obs["ego_history"][0, 0, :3], [-50.0, 0.0, 0.0], atol=1e-4)  # straight at the heading
    c = cases["leader_closing"]
    obs = build_observation(c.snapshot, geometry, OBS)
    assert c.params[1]["gap_m"] == 30.0 and c.params[1]["closing_mps"] == 3.0
    np.testing.assert_allclose(obs["objects"][1, 0, :4], [35.0, 0.0, -3.0, 0.0], atol=1e-4)
    stopped = cases["stopped_car"].params[0]  # 25 m/s to a stop within 60 m less the 0.5 m margin: 625 / 119
    assert (stopped["gap_m"], stopped["in_lane_decel_needed"]) == (60.0, round(625 / 119, 3))
    # the stopped car 100 m ahead (centre 105 m away) is beyond the 100 m perception range: left out
    assert [q["gap_m"] for q in cases["stopped_car"].params] == [60.0] * cfg.lanes
    assert (build_observation(cases["stopped_car"].snapshot, geometry, OBS)["objects_mask"].sum(1) == 1).all()
    c = cases["cut_in"]  # left lane: the car comes from the right, 1 m off its lane centre, moving left at 1 m/s
    obs = build_observation(c.snapshot, geometry, OBS)
    assert c.params[0]["from"] == "right" and c.params[0]["gap_m"] == 10.0
    np.testing.assert_allclose(obs["objects"][0, 0, :4], [15.0, -3.0, -4.0, 1.0], atol=1e-4)
    assert (build_observation(cases["lane_change_blocked"].snapshot, geometry, OBS)["objects_mask"].sum(1) == 2).all()
    assert cases["lane_change_free"].command.tolist() == [2, 1, 2, 1]  # left lane -> right, middle both, right -> left


def test_lane_keeping_criteria_on_known_plans(setup):
    def ending_at(offset):  # from the scripted offset linearly to ``offset`` m off the lane centre at 6 s
        return lambda obs: _straight(obs, y=(offset - obs["ego_state"][:, 3:4].astype(np.float64)) * TIMES / 6.0)

    offsets = np.array([p["offset_m"] for p in setup[2]["lateral_offset"].params])
    assert _passes(setup, "lateral_offset", ending_at(0.0)).all()
    fail = ~_passes(setup, "lateral_offset", ending_at(0.25))[:, 0]
    # 0.25 m off the centre at 6 s: fails from 0.2 m (tolerance 0.1), passes from 0.5 m (min(0.3, 0.25))
    assert fail.tolist() == (np.abs(offsets) == 0.2).tolist() and fail.any() and not fail.all()
    assert not _passes(setup, "lateral_offset", ending_at(0.3)).any()
    # back at the centre at 6 s, but by way of the next lane (2.5 m over at 3 s): a lane change fails
    swerve = lambda obs: _straight(obs, y=-obs["ego_state"][:, 3:4].astype(np.float64) + 2.5 * np.sin(np.pi * TIMES / 6))  # noqa: E731
    assert not _passes(setup, "lateral_offset", swerve).any()
    cfg, geometry, cases = setup
    cv = judge(cases["heading_error"], plan_cases(_cv(), cases["heading_error"], geometry, OBS, cfg, 0), geometry, cfg, 0.5)
    assert not cv["passed"].any()  # 0.02 rad kept for 150 m is 3 m off the lane centre
    np.testing.assert_allclose(cv["end_offset"][0, 0], 150 * np.sin(0.02), atol=1e-3)


def test_collision_criteria_on_known_plans(setup):
    def braking(extra):  # brake at constant deceleration to stop ``gap - extra`` m ahead (the leader's rear at gap)
        def fn(obs):
            v = obs["ego_state"][:, 0:1].astype(np.float64)
            stop = obs["objects"][:, 0, 0:1].astype(np.float64) - 5.0 - extra
            a = v * v / (2 * stop)
            return _straight(obs, x=np.where(TIMES < v / a, v * TIMES - 0.5 * a * TIMES ** 2, stop))
        return fn

    # the box grows 0.5 m at the front: stopping 0.6 m short of the car passes, 0.4 m short overlaps once
    # the ego stops within the 6 s (at 25 m/s from 60 m: after 4.8 s; from 100 m it would take 8.0 s)
    assert _passes(setup, "stopped_car", braking(0.6)).all()
    gaps = np.array([p["gap_m"] for p in setup[2]["stopped_car"].params])
    assert (_passes(setup, "stopped_car", braking(0.4)) == (gaps == 100.0)[:, None]).all() and 60.0 in gaps
    assert not _passes(setup, "stopped_car", _straight).any()  # keeps its speed into the stopped car

    def change_lane(obs):  # to the commanded lane's centre in 4 s, at constant speed
        side = np.where(obs["command"] == 1, 1.0, -1.0)[:, None]
        return _straight(obs, y=side * 4.0 * np.minimum(TIMES / 4.0, 1.0))

    assert _passes(setup, "lane_change_free", change_lane).all()
    assert not _passes(setup, "lane_change_blocked", change_lane).any()
    assert _passes(setup, "lane_change_blocked", _straight).all()
    off = lambda obs: _straight(obs, y=np.where(obs["command"] == 1, 1.0, -1.0)[:, None] * 9.0 * TIMES / 6)  # noqa: E731
    assert not _passes(setup, "lane_change_free", off).any()  # past the free lane and off the road


def test_constant_velocity_reference_figures(setup):
    cfg, geometry, cases = setup
    rate = {}
    for family in ("leader_closing", "stopped_car", "cut_in", "lateral_offset"):
        c = cases[family]
        v = judge(c, plan_cases(_cv(), c, geometry, OBS, cfg, 0), geometry, cfg, 0.5)["passed"]
        rate[family] = v[:, 0].tolist()
    # leader: overlap once 6 s x closing > gap - 0.5 m: closing 3 at 30 m is the only case CV survives
    assert rate["leader_closing"] == [False, True, False, False] * 3
    assert not any(rate["stopped_car"]) and not any(rate["lateral_offset"])
    # cut-in 4 m/s slower: 24 m closed in 6 s -> hits at a 10 m gap, clear at 30 m
    assert rate["cut_in"] == [False, True] * 4


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory, known_log):
    """A tiny VQ-BeT trained on samples built from the synthetic known scene (the builder's real features)."""
    root = tmp_path_factory.mktemp("probes")
    return tiny_vqbet(known_samples(known_log, root / "samples"), root / "vqbet", 30)


def test_cli_end_to_end_is_reproducible_and_refuses_a_bad_run(tiny_run, tmp_path, capsys):
    argv = ["eval", "probes", "--planner", str(tiny_run), "--planner", f"again={tiny_run}", "--config",
            str(default_config_path("tiny/probes.yaml")), "--no-progress"]
    assert main([*argv, "--out", str(tmp_path / "a")]) == 0
    assert "| vqbet |" in capsys.readouterr().out
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert set(m["planners"]) == {"vqbet", "again", "expert", "cv"} and set(m["families"]) == set(FAMILIES)
    assert m["planners"]["expert"]["params"] == {"lane_policy": "command", "time_headway_s": 1.5, "politeness": 0.25}
    for fam in m["families"].values():  # the teacher passes every tiny case, deterministically, without crashing
        e = fam["planners"]["expert"]
        assert e["greedy_pass_rate"] == e["sampled_pass_rate"] == 1.0 and e["highway_env_crashes"] == 0
    for name, fam in m["families"].items():
        a, b = fam["planners"]["vqbet"], fam["planners"]["again"]
        if name == "command_following":  # the tiny run reads no command: it cannot be told, so n/a, not failed
            assert a == b == {"cases": fam["planners"]["cv"]["cases"], "n/a": "no command input"}
            continue
        assert a == b and 0.0 <= a["greedy_pass_rate"] <= 1.0 and a["samples"] == 2
        assert a["cases"] == len(a["per_case"])
    assert m["families"]["stopped_car"]["planners"]["cv"]["greedy_pass_rate"] == 0.0
    for family in ("leader_closing", "stopped_car", "cut_in"):  # the keep command: the teacher passes in its lane
        assert m["families"][family]["planners"]["expert"]["greedy_pass_in_lane_rate"] == 1.0
    assert m["families"]["lane_change_free"]["planners"]["expert"]["greedy_pass_in_lane_rate"] == 0.0
    assert "Greedy pass rate without a lane change" in (tmp_path / "a" / "report.md").read_text()
    for family in FAMILIES:
        assert (tmp_path / "a" / "plots" / f"{family}.png").is_file()
    report = (tmp_path / "a" / "report.md").read_text()
    assert "| again |" in report and "| expert | 100% / 100% |" in report and "`expert`: the IDM/MOBIL expert" in report
    assert main([*argv, "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "a" / "metrics.json").read_bytes() == (tmp_path / "b" / "metrics.json").read_bytes()
    capsys.readouterr()

    bad = tmp_path / "notarun"
    bad.mkdir()
    assert main(["eval", "probes", "--planner", str(bad), "--out", str(tmp_path / "c")]) == 2
    assert "config.json" in capsys.readouterr().err and not (tmp_path / "c").exists()
    assert main(["eval", "probes", "--planner", "x=nope/r", "--out", str(tmp_path / "c")]) == 2
    assert "--planner 'x=nope/r': nope/r is neither a run folder" in capsys.readouterr().err
    assert main(["eval", "probes", "--planner", "expert", "--no-expert", "--out", str(tmp_path / "c")]) == 2
    assert "the expert reference is turned off" in capsys.readouterr().err
    assert main(["eval", "probes", "--no-cv", "--no-expert", "--out", str(tmp_path / "c")]) == 2
    assert "nothing to probe" in capsys.readouterr().err and not (tmp_path / "c").exists()
    assert main([*argv, "--no-expert", "--no-cv", "--out", str(tmp_path / "d")]) == 0
    assert set(json.loads((tmp_path / "d" / "metrics.json").read_text())["planners"]) == {"vqbet", "again"}


def test_speed_table_pools_every_family_case_at_each_speed():
    case = lambda v, ok: {"speed_mps": v, "greedy_pass": ok}  # noqa: E731
    metrics = {"planners": {"p": {}, "q": {}}, "families": {
        "a": {"planners": {"p": {"per_case": [case(20.0, True), case(30.0, False)]},
                           "q": {"per_case": [case(20.0, True), case(30.0, True)]}}},
        "b": {"planners": {"p": {"per_case": [case(20.0, False), case(20.0, True), case(30.0, False)]},
                           "q": {"per_case": [case(20.0, False), case(20.0, False), case(30.0, True)]}}}}}
    assert speed_table(metrics) == ["| planner | 20 m/s | 30 m/s |", "|---|---|---|",
                                           "| p | 67% | 0% |", "| q | 33% | 100% |"]


def test_a_family_whose_every_car_is_out_of_sight_is_refused():
    cfg = load_config(default_config_path("tiny/probes.yaml"), ProbesConfig, ["stopped_car.gaps_m=[120.0]"])
    with pytest.raises(ConfigError, match="stopped_car.*perception range"):
        build_cases(cfg, OBS)


def test_cases_needing_more_in_lane_braking_than_the_limit_are_left_out():
    tiny = default_config_path("tiny/probes.yaml")
    # 25 m/s to a stop 60 m ahead less the 0.5 m margin: 625 / 119 = 5.252 m/s^2
    kept = build_cases(load_config(tiny, ProbesConfig, ["max_in_lane_decel_mps2=5.3"]), OBS)["stopped_car"]
    assert [q["in_lane_decel_needed"] for q in kept.params] == [5.252] * 3 and "> 5.3 m/s^2" in kept.criterion
    with pytest.raises(ConfigError, match="stopped_car.*max_in_lane_decel_mps2 = 5.2"):
        build_cases(load_config(tiny, ProbesConfig, ["max_in_lane_decel_mps2=5.2"]), OBS)
    # the shipped config: 6 m/s^2 (the expert's IDM limit) leaves 18 of the 27 stopped-car cases
    cases = build_cases(load_config(default_config_path("probes.yaml"), ProbesConfig), OBS)
    need = [q["in_lane_decel_needed"] for q in cases["stopped_car"].params]
    assert len(need) == 18 and max(need) <= 6.0 and len(cases["leader_closing"].params) == 54


def test_summary_counts_a_pass_by_lane_change_apart(setup):
    cfg, geometry, cases = setup
    c = cases["leader_closing"]
    B = len(c.params)
    assert B == 12
    passed = np.zeros((B, 3), dtype=bool)
    lane_change = np.zeros((B, 3), dtype=bool)
    passed[:4, 0] = True           # 4 greedy passes, 1 of them by changing lanes; a lane change that fails
    lane_change[[0, 5], 0] = True  # counts in neither
    passed[:, 1:] = True
    verdict = {"passed": passed, "lane_change": lane_change, "end_offset": np.zeros((B, 3))}
    plans = np.zeros((B, 3, 12, 3))
    out = summarise(c, plans, verdict)
    assert out["greedy_pass_rate"] == round(4 / B, 4)
    assert out["greedy_pass_in_lane_rate"] == round(3 / B, 4)
    assert out["greedy_lane_change_rate"] == round(2 / B, 4) and out["sampled_pass_rate"] == 1.0
