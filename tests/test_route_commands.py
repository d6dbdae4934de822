"""Route commands (``eval.closed_loop.route``, ``--planner NAME+route``): the lane graph ahead on a highway-env
road, the logged ego's lane sequence in replay, and the driver handing them to a command-conditioned run."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from command_runs import known_samples, tiny_vqbet
from synthetic import AgentSpec, scene_from_specs, write_log

from drivebet import Planner
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.model.config import FREE_COMMAND
from drivebet.scenelog import read_scene_log
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.evaluate import DriverSpec, make_driver
from eval.closed_loop.harness import run_episode
from eval.closed_loop.route import (
    KEEP,
    LEFT,
    RIGHT,
    DrawnCommands,
    LaneCommitment,
    RouteConfig,
    logged_route_command,
    route_command,
)
from eval.closed_loop.world import HighwaySource
from eval.planner_spec import parse_planner_spec
from eval.replay.episodes import ReplayConfig, load_scene, replay_episodes
from eval.replay.idm import IDMConfig
from eval.replay.world import ReplaySource, ReplayWorld

LANE_DROP = "drivebet-lane-drop-v0"
TINY_CL = default_config_path("tiny/closed_loop.yaml")


def put(world, lane: tuple, s: float) -> None:
    """Move the highway-env ego onto ``lane`` at ``s`` m along it (the route reads the ego's position only)."""
    world.ego.position = np.asarray(world.env.road.network.get_lane(lane).position(s, 0.0), dtype=np.float64)


def test_lane_drop_route_is_left_before_the_end_and_keep_beside_it_in_the_lane_that_goes_on():
    """highway-env counts lanes from the left: lane 2 (the ego's, the right one) ends at x = 300 m, 200 m
    ahead of the ego's start; lanes 0 and 1 go on."""
    world, _, _ = HighwaySource(LANE_DROP, {"drop_distance": [200.0, 200.0], "vehicles_count": 0}).make(0, 0)
    try:
        near, far = RouteConfig(lane_end_m=150.0), RouteConfig(lane_end_m=250.0)
        assert world.ego.lane_index == ("0", "1", 2) and world.ego_state()[0] == pytest.approx(100.0)
        assert route_command(world, far, 6.0) == LEFT                # ends 200 m ahead: within 250 m
        assert route_command(world, near, 6.0) == FREE_COMMAND       # not within 150 m
        put(world, ("0", "1", 2), 160.0)                             # 140 m to the end
        assert route_command(world, near, 6.0) == LEFT
        put(world, ("0", "1", 2), 299.0)                             # 1 m before it
        assert route_command(world, near, 6.0) == LEFT
        put(world, ("0", "1", 1), 160.0)                             # in the lane that goes on, beside the end: keep
        assert route_command(world, near, 6.0) == KEEP
        assert route_command(world, dataclasses.replace(near, beside_end="free"), 6.0) == FREE_COMMAND
        put(world, ("0", "1", 1), 120.0)                             # the end beside 180 m ahead: not within 150 m
        assert route_command(world, near, 6.0) == FREE_COMMAND
        put(world, ("0", "1", 1), 320.0)                             # past the end
        assert route_command(world, far, 6.0) == FREE_COMMAND
    finally:
        world.close()


def test_merge_route_is_free_on_the_main_road_and_left_in_the_acceleration_lane():
    """merge-v0: the acceleration lane ("b", "c", 2) runs 80 m from x = 230 m, right of lane 1, and ends at 310 m;
    the main road runs to 460 m."""
    world, _, _ = HighwaySource("merge-v0").make(0, 0)
    try:
        cfg, free = RouteConfig(), RouteConfig(beside_end="free")
        assert world.ego.lane_index == ("a", "b", 1) and route_command(world, cfg, 6.0) == FREE_COMMAND
        put(world, ("b", "c", 2), 20.0)                              # 60 m before its end
        assert route_command(world, cfg, 6.0) == LEFT and route_command(world, free, 6.0) == LEFT
        # beside it on the main road: keep (the lane on the right ends 60 m ahead; under beside_end: free, free)
        put(world, ("b", "c", 1), 20.0)
        assert route_command(world, cfg, 6.0) == KEEP and route_command(world, free, 6.0) == FREE_COMMAND
        put(world, ("b", "c", 0), 20.0)                              # two lanes away: nothing beside ends
        assert route_command(world, cfg, 6.0) == FREE_COMMAND
        put(world, ("c", "d", 1), 20.0)                              # past the ramp's end: free again
        assert route_command(world, cfg, 6.0) == FREE_COMMAND
        # otherwise: keep turns only the route's silence into keep; its left stays left
        keep = RouteConfig(otherwise="keep")
        assert route_command(world, keep, 6.0) == KEEP
        put(world, ("b", "c", 2), 20.0)
        assert route_command(world, keep, 6.0) == LEFT
    finally:
        world.close()


def test_route_beside_end_and_otherwise_are_checked():
    with pytest.raises(ConfigError, match="route.beside_end"):
        RouteConfig(beside_end="left")
    with pytest.raises(ConfigError, match="route.otherwise"):
        RouteConfig(otherwise="right")


def write_route_log(folder):
    """Agent 0 drives in lane 1 at 25 m/s and changes right to lane 0 over frames 50-90 (across the lane line at
    frame 70); agent 1 keeps lane 2 80 m ahead; 20 s on the synthetic 3-lane road (lane 0 the rightmost)."""
    specs = [AgentSpec(lane=1, x0=50.0, speed=25.0, change_frame=50, change_to=0),
             AgentSpec(lane=2, x0=130.0, speed=25.0)]
    return write_log(folder / "route", [scene_from_specs("route", specs, 200)])


@pytest.fixture(scope="module")
def route_log(tmp_path_factory):
    return write_route_log(tmp_path_factory.mktemp("route"))


def replay_world(log, ego: int, frame: int) -> ReplayWorld:
    return ReplayWorld(load_scene(str(log), "route"), ego, frame, "non-reactive", 15.0, IDMConfig())


def test_replay_route_is_the_side_of_the_logged_lane_change_within_the_horizon(route_log):
    cfg = RouteConfig()
    world = replay_world(route_log, 0, 20)
    assert route_command(world, cfg, 6.0) == RIGHT                           # frames 20-80 cross at 70
    assert route_command(world, RouteConfig(horizon_s=3.0), 6.0) == FREE_COMMAND    # frames 20-50: not yet
    assert route_command(replay_world(route_log, 1, 20), cfg, 6.0) == FREE_COMMAND  # agent 1 keeps its lane
    keep = RouteConfig(otherwise="keep")
    assert route_command(replay_world(route_log, 1, 20), keep, 6.0) == KEEP
    assert route_command(world, keep, 6.0) == RIGHT
    world.replay_log()
    while world.frame < 75:          # the logged ego is across: the change is behind it
        world.step()
    assert route_command(world, cfg, 6.0) == FREE_COMMAND


def test_replay_route_is_free_once_the_ego_is_in_the_lane_the_log_moves_to(route_log):
    world = replay_world(route_log, 0, 20)
    logged = world.logged_future(np.arange(61) * 0.1)                      # (61, 3) frames 20-80
    x = logged[0, 0]
    assert logged_route_command(world.geometry, logged, np.array([x, 3.5, 0.0])) == RIGHT      # with the log
    assert logged_route_command(world.geometry, logged, np.array([x + 20.0, 7.0, 0.0])) == RIGHT  # left of it
    assert logged_route_command(world.geometry, logged, np.array([x + 5.0, 0.0, 0.0])) == FREE_COMMAND  # there
    keeps = replay_world(route_log, 1, 20).logged_future(np.arange(61) * 0.1)
    assert logged_route_command(world.geometry, keeps, np.array([keeps[0, 0], 3.5, 0.0])) == FREE_COMMAND


@pytest.fixture(scope="module")
def cmd_run(tmp_path_factory, known_log):
    """A tiny command-conditioned VQ-BeT (free, keep, left, right) on the known scene's samples."""
    root = tmp_path_factory.mktemp("route_run")
    known_samples(known_log, root / "samples")
    return tiny_vqbet(root / "samples", root / "cmd", 30, "encoder.use_command=true")


@pytest.fixture
def commands_seen(monkeypatch):
    """Every command array ``Planner.plan`` is handed, in call order."""
    seen: list[np.ndarray] = []
    real = Planner.plan

    def spy(self, obs, *args, **kwargs):
        seen.append(np.asarray(obs["command"]).copy())
        return real(self, obs, *args, **kwargs)

    monkeypatch.setattr(Planner, "plan", spy)
    return seen


def test_the_driver_hands_the_route_command_to_the_planner(cmd_run, route_log, commands_seen):
    cfg = dataclasses.replace(load_config(TINY_CL, ClosedLoopConfig), duration_s=2.0)
    drop = HighwaySource(LANE_DROP, {"drop_distance": [100.0, 100.0]})          # ends 100 m ahead: within 150
    route = make_driver(DriverSpec("vqbet", str(cmd_run), name="cmd", route=True), cfg)
    assert route.name == "vqbet+route"
    run_episode(route, drop, 0, 0, cfg)
    assert len(commands_seen) == 4 and commands_seen[0].tolist() == [LEFT]
    assert {int(c[0]) for c in commands_seen} <= {LEFT, FREE_COMMAND}
    commands_seen.clear()
    run_episode(make_driver(DriverSpec("vqbet", str(cmd_run), name="cmd"), cfg), drop, 0, 0, cfg)
    assert len(commands_seen) == 4 and all(c.tolist() == [FREE_COMMAND] for c in commands_seen)
    commands_seen.clear()
    rcfg = ReplayConfig(horizon_s=2.0)
    replay = ReplaySource(tuple(replay_episodes([str(route_log)], None, rcfg)), "non-reactive", rcfg)
    assert replay.episodes[0].frame == 20 and replay.episodes[0].ego == 0
    run_episode(route, replay, 0, 0, cfg)
    assert len(commands_seen) == 4 and commands_seen[0].tolist() == [RIGHT]


def test_replay_cli_drives_a_route_row_beside_the_free_one(cmd_run, route_log, tmp_path, commands_seen):
    out = tmp_path / "replay"
    assert main(["eval", "replay", "--logs", str(route_log), "--planner", f"cmd+route={cmd_run}",
                 "--planner", f"cmd={cmd_run}", "--horizon-s", "1.0", "--episodes", "1", "--config",
                 str(TINY_CL), "--out", str(out)]) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["order"][:2] == ["cmd+route", "cmd"]
    # in order: the route row's 2 replans (the log changes right within 6 s), then the free row's
    assert [int(c[0]) for c in commands_seen] == [RIGHT, RIGHT, FREE_COMMAND, FREE_COMMAND]


def test_route_is_a_closed_loop_option_of_a_command_conditioned_run(cmd_run, pipeline, tmp_path, capsys):
    spec = parse_planner_spec(f"v+route+select2={cmd_run}", select=True)
    assert (spec.label, spec.route, spec.select_k) == ("v+select2+route", True, 2)
    assert DriverSpec.of(spec).route and DriverSpec.of(spec).label == "v+select2+route"
    with pytest.raises(ConfigError, match=r"\+route is a closed-loop option"):
        parse_planner_spec(f"v+route={cmd_run}")                      # open loop, probes: nothing drives
    with pytest.raises(ConfigError, match=r"\+route hands a command-conditioned run .*; cv reads none"):
        parse_planner_spec("c+route=cv", select=True)
    mlp = pipeline / "run"                                             # the tiny MLP: use_command false
    assert main(["eval", "closed-loop", "--planner", f"m+route={mlp}", "--episodes", "1", "--config",
                 str(TINY_CL), "--out", str(tmp_path / "cl")]) == 2
    assert "--planner m+route: +route hands the planner the route's commands, but it reads none" \
        in capsys.readouterr().err
    assert not (tmp_path / "cl").exists()


class _Clocked:
    """The draws read a world's clock, ego pose and road: a highway world's road and ego, a clock set here."""

    def __init__(self, world):
        self.world, self.geometry, self.time = world, world.geometry, 0.0

    def ego_state(self):
        return self.world.ego_state()


def _first_draw(draws, clock, step=0.1, limit=200):
    for _ in range(limit):
        clock.time += step
        side = draws(clock)
        if side != FREE_COMMAND:
            return side
    raise AssertionError("nothing drawn")


def test_drawn_commands_take_a_side_with_a_lane_hold_it_until_the_ego_is_there_and_repeat_by_seed():
    """highway-fast-v0, no traffic: lane 0 is the leftmost, so only right may be drawn there; from the middle lane
    both sides are; a drawn side holds while the ego stays, ends once the ego is a lane to that side or after
    draw_hold_s, and the same episode seed draws the same sequence."""
    world, _, _ = HighwaySource("highway-fast-v0", {"vehicles_count": 0, "lanes_count": 3}).make(0, 0)
    try:
        road = world.ego.lane_index[:2]
        cfg = RouteConfig(draw_rate=2.0, draw_hold_s=3.0)
        with pytest.raises(ConfigError, match="route: draw_rate"):
            RouteConfig(draw_rate=-1.0)
        assert route_command(world, RouteConfig(), 6.0, DrawnCommands(RouteConfig(), 0)) == FREE_COMMAND
        put(world, road + (0,), 50.0)
        clock = _Clocked(world)
        sides = []
        for seed in range(12):
            draws, clock.time = DrawnCommands(cfg, seed), 0.0
            assert draws(clock) == FREE_COMMAND                      # no time elapsed: nothing drawn yet
            sides.append(_first_draw(draws, clock))
        assert set(sides) == {RIGHT}
        put(world, road + (1,), 50.0)
        sides, times = [], []
        for seed in range(12):
            draws, clock.time = DrawnCommands(cfg, seed), 0.0
            sides.append(_first_draw(draws, clock))
            times.append(clock.time)
        assert set(sides) == {LEFT, RIGHT}
        again = DrawnCommands(cfg, 3)
        clock.time = 0.0
        assert _first_draw(again, clock) == sides[3] and clock.time == times[3]
        # held while the ego stays (2.9 s on), over after draw_hold_s (nothing new within the same instant)
        told = clock.time
        clock.time = told + 2.9
        assert again(clock) == sides[3]
        clock.time, again.rate = told + 3.05, 0.0                    # rate 0: no new draw after it
        assert again(clock) == FREE_COMMAND and again.side is None
        # ends once the ego is a lane to the drawn side: lane 0 is left of lane 1, lane 2 right of it
        for seed, side in enumerate(sides):
            draws, clock.time = DrawnCommands(cfg, seed), 0.0
            put(world, road + (1,), 50.0)
            assert _first_draw(draws, clock) == side
            put(world, road + ((0,) if side == LEFT else (2,)), 60.0)
            assert draws(clock) == FREE_COMMAND and draws.side is None  # same instant: no new draw
        # otherwise: keep applies where nothing is drawn; a drawn side is handed over as it is
        keep = dataclasses.replace(cfg, otherwise="keep")
        draws, clock.time = DrawnCommands(keep, 0), 0.0
        put(world, road + (1,), 50.0)
        assert route_command(clock, keep, 6.0, draws) == KEEP
        commands = set()
        for _ in range(100):
            clock.time += 0.1
            commands.add(route_command(clock, keep, 6.0, draws))
        assert KEEP in commands and commands & {LEFT, RIGHT} and FREE_COMMAND not in commands
    finally:
        world.close()


def test_dagger_with_drawn_commands_tells_the_planner_a_side_and_its_labeller_wishes_it(cmd_run, commands_seen,
                                                                                         tmp_path, capsys):
    out = tmp_path / "drawn"
    args = ["data", "dagger", "--planner", f"cmd+route={cmd_run}", "--config", str(TINY_CL), "--episodes", "2",
            "--seed", "3", "--label-every-s", "0.5", "--set", "duration_s=6.0", "--no-progress"]
    assert main([*args, "--out", str(out), "--set", "route.draw_rate=1.0"]) == 0
    told = [int(c[0]) for c in commands_seen]
    assert {LEFT, RIGHT} & set(told) and FREE_COMMAND in told
    metas, _ = read_scene_log(out)
    wishes = [m.extra.get("wish", 0) for m in metas]
    assert {-1, 1} & set(wishes) and set(wishes) <= {-1, 0, 1}   # the expert's LEFT (-1) / RIGHT (+1), or none
    commands_seen.clear()
    assert main([*args, "--out", str(tmp_path / "plain")]) == 0     # no draws: free throughout, no wishes
    assert {int(c[0]) for c in commands_seen} == {FREE_COMMAND}
    assert all("wish" not in m.extra for m in read_scene_log(tmp_path / "plain")[0])
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "k"), "--set", "route.draw_rate=1.0", "--keep-lane"]) == 2
    assert "--keep-lane with route.draw_rate 1.0" in capsys.readouterr().err
    assert main(["data", "dagger", "--planner", f"cmd={cmd_run}", *args[4:], "--out", str(tmp_path / "n"),
                 "--set", "route.draw_rate=1.0"]) == 2
    assert "route.draw_rate: 1.0 draws commands for a +route planner" in capsys.readouterr().err
    assert not (tmp_path / "k").exists() and not (tmp_path / "n").exists()


def test_a_lane_change_planned_under_free_is_held_until_the_ego_is_there_or_the_planner_refuses():
    """highway-fast-v0, no traffic, the ego in the middle lane (lane 0 is left of lane 1): a plan ending in lane 0
    made under free holds left; the hold ends once the ego is in lane 0, after hold_s, when a plan made told left
    keeps its lane, or when the route says something else."""
    world, _, _ = HighwaySource("highway-fast-v0", {"vehicles_count": 0, "lanes_count": 3}).make(0, 0)
    try:
        road, net = world.ego.lane_index[:2], world.env.road.network
        put(world, road + (1,), 50.0)
        clock, pose = _Clocked(world), np.asarray(world.ego_state()[:3], dtype=np.float64)

        def plan_to(lane):
            end = net.get_lane(road + (lane,)).position(200.0, 0.0)      # highway-env's y points right:
            return np.array([[pose[0] + 20.0, pose[1], 0.0], [end[0], -end[1], 0.0]])   # the world's left

        hold = LaneCommitment(4.0)
        assert hold.command(clock, FREE_COMMAND) == FREE_COMMAND
        hold.planned(clock, plan_to(1), pose, FREE_COMMAND)          # keeps its lane: nothing held
        assert hold.side is None
        hold.planned(clock, plan_to(0), pose, FREE_COMMAND)
        assert hold.side == LEFT
        for clock.time in (0.5, 3.9):
            assert hold.command(clock, FREE_COMMAND) == LEFT
        hold.planned(clock, plan_to(0), pose, LEFT)                  # still changing: held
        assert hold.command(clock, FREE_COMMAND) == LEFT
        clock.time = 4.05                                                          # hold_s after the plan
        assert hold.command(clock, FREE_COMMAND) == FREE_COMMAND and hold.side is None
        hold.planned(clock, plan_to(2), pose, FREE_COMMAND)
        assert hold.side == RIGHT and hold.command(clock, FREE_COMMAND) == RIGHT
        hold.planned(clock, plan_to(1), pose, RIGHT)                 # told right, keeps: refused
        assert hold.side is None and hold.command(clock, FREE_COMMAND) == FREE_COMMAND
        hold.planned(clock, plan_to(0), pose, FREE_COMMAND)
        assert hold.command(clock, KEEP) == KEEP and hold.side is None   # the route's own command
        hold.planned(clock, plan_to(0), pose, FREE_COMMAND)
        put(world, road + (0,), 60.0)                                              # there: the hold ends
        assert hold.command(clock, FREE_COMMAND) == FREE_COMMAND and hold.side is None
        with pytest.raises(ConfigError, match="planner.commit_s"):
            load_config(TINY_CL, ClosedLoopConfig, ["planner.commit_s=-1"])
    finally:
        world.close()


def test_the_driver_tells_the_planner_the_side_its_own_lane_change_took(cmd_run, monkeypatch):
    """Every plan the tiny run makes is replaced by one ending 4 m to its side: with planner.commit_s the replans
    after the first are told that side; without it, free throughout; a run under sample-and-select holds none."""
    seen: list[int] = []
    real = Planner.plan

    def sideways(self, obs, *args, **kwargs):
        seen.append(int(np.asarray(obs["command"])[0]))
        plan = real(self, obs, *args, **kwargs)
        traj = plan.trajectories.copy()
        traj[..., 1] = np.linspace(0.0, 4.0, traj.shape[2], dtype=np.float32)
        return dataclasses.replace(plan, trajectories=traj)

    monkeypatch.setattr(Planner, "plan", sideways)
    base = dataclasses.replace(load_config(TINY_CL, ClosedLoopConfig), duration_s=2.0)
    held = dataclasses.replace(base, planner=dataclasses.replace(base.planner, commit_s=4.0))
    source = HighwaySource("highway-fast-v0", {"vehicles_count": 0, "lanes_count": 3})
    run_episode(make_driver(DriverSpec("vqbet", str(cmd_run), name="cmd"), held), source, 0, 0, held)
    assert len(seen) == 4 and seen[0] == FREE_COMMAND and seen[1] in (LEFT, RIGHT) and len(set(seen[1:])) == 1
    first = list(seen)
    seen.clear()
    run_episode(make_driver(DriverSpec("vqbet", str(cmd_run), name="cmd"), base), source, 0, 0, base)
    assert seen == [FREE_COMMAND] * 4
    assert make_driver(DriverSpec("vqbet", str(cmd_run), name="cmd", select_k=2), held).commit is None
    # +commitS (the spec's commit_s) sets it for one planner: on, over a config without it, as held; off (0) over one
    seen.clear()
    spec = DriverSpec("vqbet", str(cmd_run), name="cmd", commit_s=4.0)
    driver = make_driver(spec, base)
    assert spec.label == "cmd+commit4" and driver.name.endswith("+commit4") and driver.commit.hold_s == 4.0
    run_episode(driver, source, 0, 0, base)
    assert seen == first
    seen.clear()
    run_episode(make_driver(DriverSpec("vqbet", str(cmd_run), name="cmd", commit_s=0.0), held), source, 0, 0, held)
    assert seen == [FREE_COMMAND] * 4
