"""The scenario suite: every shipped scenario's hazard happens, episodes repeat, the at-fault rule, the CLI."""

import dataclasses
import json

import numpy as np
import pytest

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.observation import ObservationConfig
from eval.closed_loop.config import ClosedLoopConfig, MetricsConfig
from eval.closed_loop.drivers import ConstantVelocityDriver, ExpertDriver, TrackedExpertDriver
from eval.closed_loop.harness import run_episode
from eval.closed_loop.metrics import collision_at_fault, collision_kind, episode_metrics
from eval.scenarios.alongside import AlongsideHazard
from eval.scenarios.config import load_scenario, load_suite
from eval.scenarios.hazards import TruckVehicle

CFG = load_config(default_config_path("closed_loop.yaml"), ClosedLoopConfig)
SEED = 6000


def drive(name: str, driver=None, duration_s: float | None = None, episode: int = 0, on_step=None):
    """One episode of shipped scenario ``name`` (constant velocity unless told), its log."""
    scenario = load_scenario(name)
    cfg = scenario.closed_loop_config(CFG)
    if duration_s is not None:
        cfg = dataclasses.replace(cfg, duration_s=duration_s)
    driver = driver or ConstantVelocityDriver(ObservationConfig())
    return run_episode(driver, scenario.source(CFG), SEED, episode, cfg, on_step=on_step)


def test_the_hard_suite_lists_every_shipped_scenario_and_each_loads():
    suite, scenarios = load_suite("hard")
    shipped = sorted(p.stem for p in default_config_path("scenarios").glob("*.yaml"))
    assert suite == "hard" and sorted(s.name for s in scenarios) == shipped
    assert len(shipped) == 9


def test_cut_in_car_enters_the_ego_lane_at_the_drawn_time_gap_and_cv_hits_it():
    seen = []

    def watch(world, decision, anchor, plan):
        car = world.events[0].car
        seen.append((world.time, car.lane_index == world.ego.lane_index, float(car.speed)))

    log = drive("cut-in", on_step=watch)
    event = log.events[0]
    assert event["kind"] == "cut_in" and event["fired"]
    assert 0.5 - 0.05 <= event["fired_time_gap_s"] <= 1.2 + 0.05
    assert event["start_s"] <= event["fired_at_s"] <= event["start_s"] + 0.2  # it held its gap until then
    entered = [t for t, same, _ in seen if same]
    assert entered and entered[0] > event["fired_at_s"]                       # it crossed into the ego's lane
    assert log.crashed and log.crash_time > entered[0]                        # and the unreacting ego hit it
    m = episode_metrics(log, CFG.metrics)
    assert m["at_fault"] and m["collision_kind"] == "front"                   # a front hit


def test_hard_brake_leader_brakes_at_the_drawn_rate_to_the_drawn_speed():
    speeds = []
    log = drive("hard-brake", driver=ExpertDriver(CFG.expert, ObservationConfig()),
                on_step=lambda world, *_: speeds.append(float(world.events[0].leader.speed)))
    event = log.events[0]
    assert event["fired"] and 6.0 <= event["decel_mps2"] <= 8.0 and event["final_fraction"] in (0.0, 0.3)
    v = np.array(speeds)
    decel = -np.diff(v) / 0.1
    assert decel.max() == pytest.approx(event["decel_mps2"], abs=5e-4)   # the log rounds to 3 decimals
    final = event["final_fraction"] * event["speed_mps"]
    reached = int(np.flatnonzero(v <= final + 5e-4)[0])
    assert v[reached] == pytest.approx(final, abs=5e-4)        # braked exactly down to it
    assert (v[reached:] <= v[reached] + 1e-9).all()            # and never faster again (slower only for its IDM)
    assert not log.crashed          # the expert brakes in time


def test_stopped_car_stands_beyond_the_perception_range_and_cv_runs_into_it():
    first = {}

    def watch(world, *_):
        if not first:
            ego = world.ego_state()
            agents, _ = world.agents()
            stopped = agents[np.hypot(agents[:, 3], agents[:, 4]) == 0.0]
            first["dist"] = np.hypot(stopped[:, 0] - ego[0], stopped[:, 1] - ego[1])
            first["xy"] = stopped[:, :2]

    log = drive("stopped-car", on_step=watch)
    assert len(first["dist"]) == 1 and first["dist"][0] > ObservationConfig().perception_range
    assert 130.0 <= log.events[0]["ahead_m"] <= 200.0
    # what it hit stands at the broken-down car: that car, or one queued behind it
    assert log.crashed and np.hypot(*(log.partner[:2] - first["xy"][0])) < 30.0 and np.hypot(*log.partner[3:5]) < 2.0


def test_trucks_are_long_slow_and_in_the_two_right_lanes():
    scenario = load_scenario("trucks")
    world, _, _ = scenario.source(CFG).make(SEED, 0)
    world.install_tracker(CFG.tracker)
    world.start()
    trucks = [v for v in world.others() if isinstance(v, TruckVehicle)]
    n = len(world.others())
    assert world.events_log()[0]["trucks"] == len(trucks) and round(0.10 * n) <= len(trucks) <= round(0.15 * n)
    assert all(16.0 <= v.speed <= 20.0 and v.lane_index[2] >= 1 for v in trucks)   # lanes 1, 2 of 0..2
    agents, types = world.agents()
    long = agents[:, 5] == 12.0
    assert long.sum() == len(trucks) and (types[long] == types.max()).all() and types.max() > types.min()
    world.close()


def test_fast_traffic_and_the_ego_start_at_25_to_35_mps():
    world, _, _ = load_scenario("fast").source(CFG).make(SEED, 0)
    world.install_tracker(CFG.tracker)
    world.start()
    speeds = np.array([v.speed for v in world.env.road.vehicles])
    assert ((speeds >= 25.0) & (speeds <= 35.0)).all() and speeds.std() > 1.0
    world.close()


@pytest.mark.parametrize("name, lanes, vehicles, density, env_id",
                         [("dense", 3, 20, 2.0, "highway-fast-v0"), ("highway-v0", 4, 50, 1.0, "highway-v0")])
def test_traffic_scenarios_set_highway_envs_road_and_traffic(name, lanes, vehicles, density, env_id):
    world, _, _ = load_scenario(name).source(CFG).make(SEED, 0)
    c = world.env.config
    assert (world.env.spec.id, c["lanes_count"], c["vehicles_count"], c["vehicles_density"]) == (
        env_id, lanes, vehicles, density)
    assert len(world.others()) == vehicles
    world.close()


def test_merge_scenario_is_merge_v0_with_its_ramp():
    world, _, _ = load_scenario("merge").source(CFG).make(SEED, 0)
    assert world.env.spec.id == "merge-v0" and len(world.road.lanes) > 2
    world.close()


def test_a_scenario_episode_repeats_exactly_and_another_episode_differs():
    a = episode_metrics(drive("cut-in", duration_s=6.0, episode=1), CFG.metrics)
    b = episode_metrics(drive("cut-in", duration_s=6.0, episode=1), CFG.metrics)
    c = episode_metrics(drive("cut-in", duration_s=6.0, episode=2), CFG.metrics)
    for m in (a, b, c):
        for k in ("plan_s", "sim_s", "wall_s"):
            m.pop(k)
    assert a == b and a["events"] != c["events"]


def test_at_fault_rule_a_rear_hit_without_hard_braking_or_a_car_moving_into_its_side_is_not_the_egos_fault():
    cfg = MetricsConfig()
    steady = np.array([[-2.0 * (10 - k), 0.0, 0.0, 20.0] for k in range(11)])          # 1 s at 20 m/s
    behind = np.array([-4.0, 0.0, 0.0, 25.0, 0.0, 5.0, 2.0])
    ahead = np.array([4.5, 0.0, 0.0, 15.0, 0.0, 5.0, 2.0])
    beside = np.array([1.0, 1.8, 0.0, 20.0, 0.0, 5.0, 2.0])
    assert not collision_at_fault(steady, 0.1, 0.0, behind, cfg)        # rear-ended keeping its lane
    assert collision_at_fault(steady, 0.1, 0.0, ahead, cfg)             # ran into the car ahead
    assert collision_at_fault(steady, 0.1, 0.0, beside, cfg)            # a side hit counts
    assert collision_at_fault(steady, 0.1, 0.0, beside, cfg, 5.0)       # ... where the other car keeps its lane
    into = beside.copy()
    into[4] = -1.0                                                       # 1 m/s across to the right: onto the ego
    assert not collision_at_fault(steady, 0.1, 0.0, into, cfg, 5.0)     # it changed lanes into the ego's side
    assert collision_at_fault(steady, 0.1, 0.0, into, cfg)              # (no ego length: the rule is off)
    away = beside.copy()
    away[4] = 1.0
    assert collision_at_fault(steady, 0.1, 0.0, away, cfg, 5.0)         # moving away: the ego swiped it
    ahead_in = into.copy()
    ahead_in[0] = 3.0                                                    # its centre ahead of the ego's front bumper
    assert collision_at_fault(steady, 0.1, 0.0, ahead_in, cfg, 5.0)     # the ego ran into it: a front hit
    right_in = into.copy()
    right_in[1], right_in[4] = -1.8, 1.0                                 # from the right, moving left
    assert not collision_at_fault(steady, 0.1, 0.0, right_in, cfg, 5.0)
    turning = steady.copy()
    turning[:, 2] = 0.05                                                 # 1 m/s across its lane
    assert collision_at_fault(turning, 0.1, 0.0, behind, cfg)           # cut in front of a follower
    assert collision_at_fault(turning, 0.1, 0.0, into, cfg, 5.0)        # both changing lanes: counts
    braking = steady.copy()
    braking[:, 3] = 20.0 - 0.5 * np.arange(11)                           # -5 m/s^2: harder than the -4.05 bound
    assert collision_at_fault(braking, 0.1, 0.0, behind, cfg)           # a brake check
    gentle = steady.copy()
    gentle[:, 3] = 20.0 - 0.3 * np.arange(11)                            # -3 m/s^2
    assert not collision_at_fault(gentle, 0.1, 0.0, behind, cfg)
    assert collision_at_fault(steady, 0.1, 0.0, None, cfg)
    kinds = [collision_kind(st, 0.1, 0.0, p, cfg, 5.0) for st, p in (
        (steady, behind), (braking, behind), (steady, ahead), (steady, beside), (steady, into), (steady, ahead_in),
        (turning, into), (steady, None))]
    assert kinds == ["rear", "rear_braking", "front", "side", "side_in", "front", "lane_change", "unknown"]


def test_cli_writes_one_report_with_a_keep_rule_row_per_scenario(tmp_path, capsys):
    out = tmp_path / "suite"
    rc = main(["eval", "scenarios", "--scenario", "hard-brake", "--scenario", "stopped-car", "--episodes", "1",
               "--seed", str(SEED), "--set", "duration_s=8.0", "--out", str(out), "--no-progress"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "report.md", "suite.png"]
    result = json.loads((out / "metrics.json").read_text())
    assert result["format"] == "drivebet-scenario-suite" and result["order"] == ["hard-brake", "stopped-car"]
    assert result["drivers"] == ["expert", "expert-tracked", "cv"]
    for name in result["order"]:
        sc = result["scenarios"][name]
        assert sc["hazards_fired"] == 1.0 and set(sc["drivers"]) == {"expert", "expert-tracked", "cv"}
    report = (out / "report.md").read_text()
    assert "| hard-brake |" in report and "## stopped-car" in report and "| cv |" in report


def test_cli_refuses_an_unknown_scenario_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "suite"
    assert main(["eval", "scenarios", "--scenario", "icy-road", "--episodes", "1", "--out", str(out)]) == 2
    assert "icy-road" in capsys.readouterr().err and not out.exists()
    assert main(["eval", "scenarios", "--suite", "nope", "--episodes", "1", "--out", str(out)]) == 2
    assert "nope" in capsys.readouterr().err and not out.exists()


def test_tracked_expert_on_an_empty_road_drives_the_experts_own_track():
    cfg = dataclasses.replace(CFG, duration_s=12.0)
    cfg.env = dataclasses.replace(cfg.env, common={"vehicles_count": 0})
    own = run_episode(ExpertDriver(cfg.expert, ObservationConfig()), "highway-fast-v0", SEED, 0, cfg)
    tracked = run_episode(TrackedExpertDriver(cfg.expert, ObservationConfig()), "highway-fast-v0", SEED, 0, cfg)
    assert tracked.driver == "expert-tracked" and not tracked.crashed and tracked.replans == 24
    # along the road it drives the expert's own speed profile (its discretionary lane changes are random
    # wishes of its own generator, drawn afresh at each replan, so the lanes may differ)
    assert np.abs(tracked.state[:, 0] - own.state[:, 0]).max() < 0.5
    assert np.abs(tracked.state[:, 3] - own.state[:, 3]).max() < 0.1


def test_expert_tracked_is_a_reference_where_the_expert_is_and_refused_elsewhere():
    from eval.planner_spec import parse_planner_spec

    spec = parse_planner_spec("expert-tracked", expert=True)
    assert (spec.kind, spec.run, spec.label, spec.is_reference) == ("expert-tracked", None, "expert-tracked", True)
    with pytest.raises(ConfigError, match="cannot drive the highway-env expert"):
        parse_planner_spec("expert-tracked")


def test_the_dagger_only_stopped_approach_loads_by_path_and_is_not_in_the_suite():
    from eval.scenarios.config import load_scenario

    path = default_config_path("dagger/stopped-approach.yaml")
    scenario = load_scenario(str(path))
    cfg = scenario.cfg
    assert cfg.duration_s == 10.0 and tuple(cfg.stopped_car.ahead_m) == (110.0, 170.0)
    assert tuple(cfg.traffic_speed.speed_mps) == (20.0, 32.0) and cfg.traffic_speed.ego
    assert [type(h).__name__ for h in cfg.hazards()] == ["TrafficSpeedHazard", "StoppedCarHazard"]
    assert scenario.name not in {s.name for s in load_suite("hard")[1]}


def test_the_alongside_car_stays_beside_in_its_lane_and_the_expert_waits_behind_the_leader():
    """configs/dagger/alongside.yaml (DAgger-only): the drawn offset, speed and leader at the start; the car keeps its
    lane; the expert, wanting past the slow leader, never enters the car's lane while the boxes overlap along it,
    changes only once it is clear (in some of the episodes) and crashes in none."""
    path = str(default_config_path("dagger/alongside.yaml"))
    assert load_scenario(path).name not in {s.name for s in load_suite("hard")[1]}
    changed = 0
    for episode in range(3):
        rows = []

        def watch(world, *_, rows=rows):
            e, ego = world.events[0], world.ego
            lane = world.env.road.network.get_lane(e.car.lane_index)
            rows.append((ego.lane_index, e.car.lane_index, float(lane.local_coordinates(e.car.position)[0]
                                                                 - lane.local_coordinates(ego.position)[0]),
                         float(e.leader.position[0] - ego.position[0]), float(ego.speed), float(e.leader.speed)))

        log = drive(path, driver=ExpertDriver(CFG.expert, ObservationConfig()), episode=episode, on_step=watch)
        event = log.events[0]
        assert event["kind"] == "alongside" and event["fired"] and not log.crashed
        ego_lane, car_lane, dx, lead_dx, v, v_lead = rows[0]
        assert car_lane[2] == event["side"] and abs(car_lane[2] - ego_lane[2]) == 1
        assert -8.0 <= event["offset_m"] <= 8.0 and abs(dx - event["offset_m"]) < 1.0
        assert 25.0 <= event["leader_gap_m"] <= 45.0 and 4.0 <= event["leader_slower_mps"] <= 8.0
        assert v_lead < v - 3.0 and lead_dx > 25.0
        assert all(r[1] == car_lane for r in rows)                                  # it never changes lanes
        overlap = [r for r in rows if abs(r[2]) < 5.0]                             # the car beside, boxes overlapping
        assert overlap and all(r[0] != car_lane for r in overlap)
        changed += any(r[0] != ego_lane for r in rows)
    assert changed >= 1


def test_alongside_start_s_places_the_car_and_the_leader_late_relative_to_the_ego_then(tmp_path):
    """alongside.start_s: nothing beside the ego before the drawn time; at it the car overlaps the ego along the
    lane at its drawn offset and the leader closes in at its drawn speed difference, relative to the ego's state
    then (DAgger labels only after the 2 s history: the closing, overlapping state must come after it)."""
    text = default_config_path("dagger/alongside.yaml").read_text()
    path = tmp_path / "late.yaml"
    assert "offset_m: [-8.0, 8.0]" in text
    path.write_text(text.replace("offset_m: [-8.0, 8.0]", "offset_m: [-3.0, -3.0]\n  start_s: [2.4, 2.4]"))
    rows = []

    def watch(world, *_):
        e = world.events[0]
        if e.car is None:
            rows.append((world.time, None))
            return
        lane = world.env.road.network.get_lane(e.car.lane_index)
        dx = float(lane.local_coordinates(e.car.position)[0] - lane.local_coordinates(world.ego.position)[0])
        rows.append((world.time, (dx, float(world.ego.speed) - float(e.leader.speed))))

    log = drive(str(path), duration_s=4.0, on_step=watch)
    event = log.events[0]
    assert event["fired"] and event["fired_at_s"] == pytest.approx(2.4, abs=0.11) and event["offset_m"] == -3.0
    before = [r for r in rows if r[0] < 2.35]
    after = [r for r in rows if r[1] is not None]
    assert before and all(r[1] is None for r in before)
    t_first, (dx, closing) = after[0]
    assert t_first == pytest.approx(2.4, abs=0.11) and abs(dx + 3.0) < 1.0       # overlapping, 3 m behind
    assert event["leader_slower_mps"] - 0.5 < closing < event["leader_slower_mps"] + 0.5
    with pytest.raises(ConfigError, match="alongside.start_s"):
        AlongsideHazard(start_s=(3.0, 1.0))
