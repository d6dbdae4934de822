"""The ``command_following`` probe family: its cases, its criterion on hand-built plans, the expert passing it and
constant velocity failing it, and ``eval probes`` listing it (n/a for a run that reads no command)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from command_runs import known_samples, tiny_vqbet

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.observation import ObservationConfig, observation_features
from drivebet.planner import Plan
from drivebet.road import RoadGeometry
from eval.planners import ConstantVelocityPlanner
from eval.probes.cases import build_cases, probe_road
from eval.probes.config import ProbesConfig
from eval.probes.expert import expert_plans
from eval.probes.judge import judge, plan_cases

OBS = ObservationConfig()
TIMES = np.arange(1, 13) * 0.5


@pytest.fixture(scope="module")
def setup():
    cfg = load_config(default_config_path("tiny/probes.yaml"), ProbesConfig)
    return cfg, RoadGeometry(probe_road(cfg)), build_cases(cfg, OBS)["command_following"]


class Scripted:
    def __init__(self, fn):
        self.fn = fn

    def plan(self, obs, num_samples=1, greedy=False, temperature=1.0, top_k=None, seed=None):
        traj = np.asarray(self.fn(obs), dtype=np.float32)
        return Plan(trajectories=np.repeat(traj[:, None], num_samples, axis=1), codes=None, probs=None)


def _plan(obs, side, decel=0.0):
    """Straight at the ego's speed less ``decel`` (m/s^2), ``side`` (B,) lanes to the left within 4 s."""
    v = obs["ego_state"][:, 0:1].astype(np.float64)
    out = np.zeros((len(v), len(TIMES), 3))
    out[..., 0] = v * TIMES - 0.5 * decel * TIMES ** 2
    out[..., 1] = np.asarray(side, np.float64)[:, None] * 4.0 * np.minimum(TIMES / 4.0, 1.0)
    return out


def _towards_command(obs):
    return np.select([obs["command"] == 1, obs["command"] == 2], [1.0, -1.0], 0.0)


def _verdict(setup, fn):
    cfg, geometry, cases = setup
    return judge(cases, plan_cases(Scripted(fn), cases, geometry, OBS, cfg, 0), geometry, cfg, 0.5)["passed"][:, 0]


def test_the_cases_ask_keep_left_and_right_with_the_lane_free_or_blocked(setup):
    cfg, _, c = setup
    target = np.array([p["target"] for p in c.params])
    lane = {"left": 0, "middle": 1, "right": 2}
    assert (target == "keep").sum() == 3 * len(cfg.command_following.leader)        # every lane, with / without
    assert (target == "free").sum() == 4 * len(cfg.command_following.leader)        # 4 (lane, side) pairs
    assert (target == "blocked").sum() == 4 * len(cfg.command_following.alongside_m)
    for p, cmd, goal, hz, n in zip(c.params, c.command, c.target_lane, c.hazard, c.snapshot.agents_mask.sum(1),
                                   strict=True):
        assert cmd == ("keep", "left", "right").index(p["asked"]) and hz[:n].all()
        step = {"left": -1, "right": 1}.get(p["asked"], 0)
        assert goal == lane[p["lane"]] + (step if p["target"] == "free" else 0) and 0 <= goal < cfg.lanes
        assert n == (1 if p["target"] == "blocked" else int(p["leader"]))


def test_a_plan_into_the_asked_free_lane_passes_and_one_that_stays_fails(setup):
    _, _, c = setup
    target = np.array([p["target"] for p in c.params])
    leader = np.array([p.get("leader", False) for p in c.params])
    free, keep, blocked = target == "free", target == "keep", target == "blocked"
    change = _verdict(setup, lambda obs: _plan(obs, _towards_command(obs)))
    assert change[free].all() and not change[blocked].any()
    assert (change[keep] == ~leader[keep]).all()                 # keep: side 0, straight on into a slow leader
    stay = _verdict(setup, lambda obs: _plan(obs, np.zeros(len(obs["command"]))))
    assert not stay[free].any() and stay[blocked].all()
    assert (stay[keep] == ~leader[keep]).all()                   # into the slow leader: a collision
    braking = _verdict(setup, lambda obs: _plan(obs, np.zeros(len(obs["command"])), decel=1.5))
    assert braking[keep].all() and braking[blocked].all() and not braking[free].any()
    wrong = _verdict(setup, lambda obs: _plan(obs, -_towards_command(obs)))             # the other side, or off road
    assert not wrong[free].any()
    past = _verdict(setup, lambda obs: _plan(obs, 2.2 * _towards_command(obs)))          # beyond the asked lane
    assert not past[free].any()


def test_the_expert_passes_and_constant_velocity_fails(setup):
    cfg, geometry, c = setup
    plans, crashed = expert_plans(c, geometry, OBS, cfg, cfg.expert)
    assert judge(c, plans, geometry, cfg, 0.5)["passed"].all() and not crashed.any()
    cv = ConstantVelocityPlanner.from_features(observation_features(OBS))
    passed = judge(c, plan_cases(cv, c, geometry, OBS, cfg, 0), geometry, cfg, 0.5)["passed"][:, 0]
    target = np.array([p["target"] for p in c.params])
    assert not passed[target == "free"].any() and passed[target == "blocked"].all() and passed.mean() < 0.9
    mobil = load_config(default_config_path("tiny/probes.yaml"), ProbesConfig, ["expert.lane_policy=mobil"])
    plans, _ = expert_plans(c, geometry, OBS, mobil, mobil.expert)             # the command ignored: it fails
    assert not judge(c, plans, geometry, cfg, 0.5)["passed"][:, 0].all()


def test_eval_probes_lists_the_family_and_calls_it_na_for_a_run_without_a_command(known_log, tmp_path, capsys):
    known_samples(known_log, tmp_path / "s")
    for name, sets in (("cmd", ["encoder.use_command=true"]), ("plain", [])):
        tiny_vqbet(tmp_path / "s", tmp_path / name, 20, *sets)
    assert main(["eval", "probes", "--planner", f"cmd={tmp_path / 'cmd'}", "--planner", f"plain={tmp_path / 'plain'}",
                 "--config", str(default_config_path("tiny/probes.yaml")), "--no-progress", "--set",
                 "plot_cases=1", "--out", str(tmp_path / "p")]) == 0
    fam = json.loads((tmp_path / "p" / "metrics.json").read_text())["families"]["command_following"]["planners"]
    assert fam["plain"] == {"cases": fam["cmd"]["cases"], "n/a": "no command input"}
    assert fam["expert"]["greedy_pass_rate"] == 1.0 and fam["cv"]["greedy_pass_rate"] < 0.9
    assert 0.0 <= fam["cmd"]["greedy_pass_rate"] <= 1.0 and len(fam["cmd"]["per_case"]) == fam["cmd"]["cases"]
    report = (tmp_path / "p" / "report.md").read_text()
    assert "n/a (no command input)" in report and "| planner | keep | free | blocked |" in report
    assert "| cv | 50% | 0% | 100% |" in report and "| expert | 100% | 100% | 100% |" in report
    assert (tmp_path / "p" / "plots" / "command_following.png").is_file()
    assert "command_following" in capsys.readouterr().out
