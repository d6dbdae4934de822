"""Command conditioning: the "free" command, its dropout in training, ``Planner.plan(command=...)``, runs of before
the free command, the ONNX graph and the closed loop handing over "free"."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from command_runs import known_samples, tiny_vqbet

from drivebet import Planner, load_samples
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.model.config import COMMAND_NAMES, FREE_COMMAND
from drivebet.model.vqbet.model import VQBeT
from drivebet.planner import planner_commands
from drivebet.train.sampling import (
    blocked_samples,
    blocked_sides,
    blocked_tells,
    closing_repeats,
    command_drops,
    refused_keeps,
)
from drivebet.train_config import RUN_VERSION, RunConfig, migrate_run, run_config

TINY = default_config_path("tiny/vqbet.yaml")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, known_log):
    """Samples of the known scene; a tiny command-conditioned VQ-BeT and one of the 3 hindsight commands only."""
    root = tmp_path_factory.mktemp("commands")
    known_samples(known_log, root / "samples")
    tiny_vqbet(root / "samples", root / "free", 30, "encoder.use_command=true")
    tiny_vqbet(root / "samples", root / "three", 30, "encoder.use_command=true", "encoder.command_free=false",
               "train.command_dropout=0")
    return root


def _obs(root, n=16):
    val = load_samples(root / "samples", "val")
    return {k: v[:n] for k, v in val.items()}


def _fed_commands(monkeypatch) -> list:
    """The list every training step's commands, as the model gets them, are appended to."""
    seen = []
    real = VQBeT.policy_loss

    def spy(self, obs, *args, **kwargs):
        if self.training:
            seen.append(obs["command"].clone())
        return real(self, obs, *args, **kwargs)

    monkeypatch.setattr(VQBeT, "policy_loss", spy)
    return seen


def test_command_dropout_draws_its_rate_per_seed_and_step():
    drops = np.stack([command_drops(0, step, 256, 0.3) for step in range(400)])        # (steps, batch)
    assert abs(drops.mean() - 0.3) < 0.005 and 0.2 < drops.mean(axis=1).min()
    again = np.stack([command_drops(0, step, 256, 0.3) for step in range(400)])
    assert np.array_equal(drops, again) and not np.array_equal(command_drops(1, 0, 256, 0.3), drops[0])
    assert command_drops(0, 0, 256, 0.0) is None and command_drops(0, 0, 64, 1.0).all()


def test_training_feeds_free_at_the_configured_rate(known_log, tmp_path, monkeypatch):
    """Every stage-2 batch's commands as the model gets them: free at train.command_dropout, the rest the labels."""
    known_samples(known_log, tmp_path / "s")
    seen = _fed_commands(monkeypatch)
    tiny_vqbet(tmp_path / "s", tmp_path / "r", 60, "encoder.use_command=true", "train.command_dropout=0.25")
    got = np.concatenate([s.numpy() for s in seen])
    assert len(seen) == 60 and abs((got == FREE_COMMAND).mean() - 0.25) < 0.03
    labels = load_samples(tmp_path / "s", "train")["command"]
    assert set(np.unique(got[got != FREE_COMMAND])) <= set(np.unique(labels)) and (got == 1).any()


def test_refused_keep_draws_keep_for_refused_samples_only():
    refused = np.arange(256) % 3 == 0
    keeps = np.stack([refused_keeps(0, step, refused, 0.4) for step in range(300)])
    assert not keeps[:, ~refused].any() and abs(keeps[:, refused].mean() - 0.4) < 0.01
    assert np.array_equal(keeps, np.stack([refused_keeps(0, step, refused, 0.4) for step in range(300)]))
    assert not np.array_equal(refused_keeps(1, 0, refused, 0.4), keeps[0])
    assert refused_keeps(0, 0, refused, 0.0) is None and np.array_equal(refused_keeps(0, 0, refused, 1.0), refused)
    with pytest.raises(ConfigError, match="refused_keep"):
        load_config(TINY, RunConfig, ["encoder.use_command=true", "train.refused_keep=1.5"])
    with pytest.raises(ConfigError, match="train.refused_keep.*reads no command"):
        load_config(TINY, RunConfig, ["train.refused_keep=0.5"])


def test_training_feeds_keep_to_refused_samples(known_log, tmp_path, monkeypatch):
    """train.refused_keep reaches the model: with every sample taken as refused and no dropout, refused_keep 1
    feeds keep everywhere; 0 feeds the labels (some of them left / right)."""
    known_samples(known_log, tmp_path / "s")
    seen = _fed_commands(monkeypatch)
    monkeypatch.setattr("drivebet.train.run.refused_samples",
                        lambda arrays, where, option: np.ones(len(arrays["command"]), bool))
    tiny_vqbet(tmp_path / "s", tmp_path / "all", 20, "encoder.use_command=true", "train.command_dropout=0",
               "train.refused_keep=1.0")
    assert len(seen) == 20 and all((s == COMMAND_NAMES.index("keep")).all() for s in seen)
    seen.clear()
    tiny_vqbet(tmp_path / "s", tmp_path / "none", 20, "encoder.use_command=true", "train.command_dropout=0")
    assert len(seen) == 20 and any((s != COMMAND_NAMES.index("keep")).any() for s in seen)


def _blocked_arrays(rows):
    """Samples on a straight lane along x (lanes_ahead slot 0 at y = 0), one per row (command, target's 6 s lateral
    offset, {slot: (gap, closing)} of observed neighbours)."""
    B = len(rows)
    ahead = np.zeros((B, 3, 20, 2), np.float32)
    ahead[:, :, :, 0] = 10.0 * np.arange(1, 21)
    target = np.zeros((B, 12, 3), np.float32)
    target[:, :, 0] = 12.5 * np.arange(1, 13)
    nb, nm = np.zeros((B, 6, 2), np.float32), np.zeros((B, 6), bool)
    slots = ("ego_ahead", "ego_behind", "left_ahead", "left_behind", "right_ahead", "right_behind")
    for b, (_, lateral, cars) in enumerate(rows):
        target[b, :, 1] = lateral * np.arange(1, 13) / 12
        for name, (gap, closing) in cars.items():
            nb[b, slots.index(name)], nm[b, slots.index(name)] = (gap, closing), True
    return {"command": np.array([r[0] for r in rows], np.int64), "target": target,
            "target_mask": np.ones((B, 12), bool), "lanes_ahead": ahead, "lanes_ahead_mask": np.ones((B, 3, 20), bool),
            "neighbours": nb, "neighbours_mask": nm}


def test_blocked_sides_are_keep_samples_with_a_car_staying_alongside():
    """Hand-made cases: a car alongside (bumper gap < 2 m, ahead or behind) closing < 1 m/s blocks its side; one
    passing at 2 m/s, one 5 m ahead, a told sample, a target that changed lanes and a 6 s end 1.6 m off do not."""
    rows = [(0, 0.0, {"left_ahead": (-1.0, 0.3)}),                             # overlapping, moving with the ego
            (0, 0.2, {"right_behind": (1.5, -0.5)}),                           # just behind on the right
            (0, 0.0, {"left_behind": (-3.0, 0.0), "right_ahead": (0.5, 0.9)}),  # both sides
            (0, 0.0, {"left_ahead": (1.0, 2.0)}),                              # passing: clears within seconds
            (0, 0.0, {"left_ahead": (5.0, 0.0), "ego_ahead": (-1.0, 0.0)}),     # 5 m ahead; an ego-lane slot
            (0, 0.0, {"left_ahead": (2.0, 0.0)}),                              # exactly 2 m: not below the gap
            (1, 0.0, {"left_ahead": (-1.0, 0.0)}),                             # told already (refused-wish)
            (0, 3.8, {"left_ahead": (-1.0, 0.0)}),                             # its target changed lanes
            (0, 1.6, {"right_ahead": (-1.0, 0.0)}),                            # 1.6 m off at 6 s: not kept
            (0, 1.4, {"right_ahead": (-1.0, 0.0)})]                            # 1.4 m: kept
    assert blocked_sides(_blocked_arrays(rows)).tolist() == [1, 2, 3, 0, 0, 0, 0, 0, 0, 2]
    arrays = _blocked_arrays(rows)
    del arrays["neighbours"]
    with pytest.raises(ConfigError, match="train.blocked_told: S has no neighbours array"):
        blocked_samples(arrays, "S", "train.blocked_told")


def test_closing_kept_repeats_only_the_closing_leaders_the_expert_braked_behind():
    """train.closing_kept: of the closing-leader samples (20 m ahead closing at 5 m/s) only those told keep whose
    target keeps the lane are repeated; the hindsight change away from the leader, a told one and a sample
    without a closing leader are drawn once."""
    rows = [(0, 0.0, {"ego_ahead": (20.0, 5.0)}),     # keep, braked in lane: repeated
            (0, 3.8, {"ego_ahead": (20.0, 5.0)}),     # keep command but the target changed lanes
            (1, 3.8, {"ego_ahead": (20.0, 5.0)}),     # told left, changed
            (1, 0.0, {"ego_ahead": (20.0, 5.0)}),     # told left, kept (a refused wish): not a keep sample
            (0, 0.0, {"ego_ahead": (50.0, 1.0)}),     # a leader far ahead: no closing leader
            (0, 1.4, {"ego_ahead": (10.0, 4.0)})]     # 1.4 m off at 6 s: kept
    arrays = _blocked_arrays(rows)
    assert closing_repeats(arrays, 4, 6.0, "S").tolist() == [4, 4, 4, 4, 1, 4]
    assert closing_repeats(arrays, 4, 6.0, "S", kept=True).tolist() == [4, 1, 1, 1, 1, 4]
    assert closing_repeats(arrays, 1, 6.0, "S", kept=True) is None
    del arrays["lanes_ahead"]
    with pytest.raises(ConfigError, match="train.repeat_closing: S has no lanes_ahead array"):
        closing_repeats(arrays, 4, 6.0, "S", kept=True)
    assert closing_repeats(arrays, 4, 6.0, "S").tolist() == [4, 4, 4, 4, 1, 4]   # without kept: neighbours only
    with pytest.raises(ConfigError, match="closing_kept.*repeat_closing > 1"):
        load_config(TINY, RunConfig, ["train.closing_kept=true"])
    assert load_config(TINY, RunConfig, ["train.closing_kept=true", "train.repeat_closing=3"]).train.closing_kept


def test_blocked_tells_draw_the_blocked_side_at_their_rate():
    sides = np.array([0, 1, 2, 3] * 64, np.int8)
    tells = np.stack([blocked_tells(0, step, sides, 0.4) for step in range(400)])     # (steps, batch)
    assert not tells[:, sides == 0].any()
    assert set(np.unique(tells[:, sides == 1])) == {0, 1} and set(np.unique(tells[:, sides == 2])) == {0, 2}
    assert abs((tells[:, sides > 0] > 0).mean() - 0.4) < 0.01
    both = tells[:, sides == 3]
    assert abs((both == 1).sum() / (both > 0).sum() - 0.5) < 0.03                   # either side, evenly
    assert np.array_equal(tells, np.stack([blocked_tells(0, step, sides, 0.4) for step in range(400)]))
    assert not np.array_equal(blocked_tells(1, 0, sides, 0.4), tells[0])
    assert blocked_tells(0, 0, sides, 0.0) is None and (blocked_tells(0, 0, sides, 1.0)[sides > 0] > 0).all()
    with pytest.raises(ConfigError, match="blocked_told"):
        load_config(TINY, RunConfig, ["encoder.use_command=true", "train.blocked_told=1.5"])
    with pytest.raises(ConfigError, match="train.blocked_told.*reads no command"):
        load_config(TINY, RunConfig, ["train.blocked_told=0.5"])


def test_training_feeds_the_blocked_side_to_blocked_keep_samples(known_log, tmp_path, monkeypatch):
    """train.blocked_told reaches the model: with every sample taken as blocked on the right and no dropout,
    blocked_told 1 feeds "right" everywhere; the known scene's own blocked samples get theirs at rate 0.5."""
    known_samples(known_log, tmp_path / "s")
    real = blocked_samples
    found = []
    monkeypatch.setattr("drivebet.train.run.blocked_samples", lambda arrays, where, option: found.append(real(arrays, where, option))
                        or np.full(len(arrays["command"]), 2, np.int8))
    seen = _fed_commands(monkeypatch)
    tiny_vqbet(tmp_path / "s", tmp_path / "all", 20, "encoder.use_command=true", "train.command_dropout=0",
               "train.blocked_told=1.0")
    assert len(seen) == 20 and all((s == COMMAND_NAMES.index("right")).all() for s in seen)
    labels = load_samples(tmp_path / "s", "train")["command"]
    assert len(found) == 1 and len(found[0]) == len(labels) and (found[0][labels != 0] == 0).all()


def test_repeat_blocked_draws_the_blocked_keep_samples_that_many_times(known_log, tmp_path):
    from drivebet.train.run import read_samples, train_pool

    data = known_samples(known_log, tmp_path / "s")
    samples = read_samples(data, 64)
    n = len(samples.train["command"])
    sides = np.zeros(n, np.int8)
    sides[::3] = [1, 2, 3] * (len(sides[::3]) // 3) + [1, 2, 3][:len(sides[::3]) % 3]
    cfg = load_config(TINY, RunConfig, ["encoder.use_command=true", "train.repeat_blocked=3"])
    pool = train_pool(cfg, samples, data, 1, blocked=sides)
    assert np.array_equal(np.bincount(pool, minlength=n), np.where(sides > 0, 3, 1))
    found = blocked_sides(samples.train)            # computed when the caller has none: the known scene's own
    assert np.array_equal(np.bincount(train_pool(cfg, samples, data, 1), minlength=n), np.where(found > 0, 3, 1))
    with pytest.raises(ConfigError, match="repeat_blocked"):
        load_config(TINY, RunConfig, ["train.repeat_blocked=0"])


def test_a_command_conditioned_run_reloads_to_identical_plans_that_follow_the_command(runs):
    obs = _obs(runs)
    planner = Planner.load(runs / "free")
    assert planner.commands == COMMAND_NAMES and planner_commands(planner) == COMMAND_NAMES
    cfg = json.loads((runs / "free" / "config.json").read_text())
    assert cfg["version"] == RUN_VERSION and cfg["run"]["encoder"]["command_free"] is True
    plans = {c: planner.plan(obs, greedy=True, command=c).trajectories for c in COMMAND_NAMES}
    again = Planner.load(runs / "free")
    for c in COMMAND_NAMES:                  # reloaded: bit for bit; the id and the name are the same command
        assert np.array_equal(again.plan(obs, greedy=True, command=c).trajectories, plans[c])
        assert np.array_equal(planner.plan(obs, greedy=True, command=COMMAND_NAMES.index(c)).trajectories, plans[c])
    for a in COMMAND_NAMES:                  # the command reaches the plan: every command plans differently
        for b in COMMAND_NAMES[COMMAND_NAMES.index(a) + 1:]:
            assert not np.allclose(plans[a], plans[b], atol=1e-6), (a, b)
    hindsight = planner.plan(obs, greedy=True).trajectories     # None: the observation's own (hindsight) command
    per_row = planner.plan(obs, greedy=True, command=obs["command"]).trajectories
    assert np.array_equal(hindsight, per_row)
    with pytest.raises(ConfigError, match="'exit' is not one command"):
        planner.plan(obs, command="exit")
    with pytest.raises(ConfigError, match="or 16 of them"):
        planner.plan(obs, command=[0, 1])


def test_a_run_of_before_the_free_command_loads_unchanged(runs, tmp_path):
    """A version-2 run with use_command on (an nn.Embedding(3, D)) lacks the new keys: it loads as it was trained."""
    old = tmp_path / "old"
    shutil.copytree(runs / "three", old)
    obs = _obs(runs)
    want = Planner.load(old).plan(obs, num_samples=3, seed=2).trajectories
    header = json.loads((old / "config.json").read_text())
    del header["run"]["encoder"]["command_free"], header["run"]["train"]["command_dropout"]
    (old / "config.json").write_text(json.dumps({**header, "version": 2}))
    (old / "files.json").unlink()
    planner = Planner.load(old)
    assert planner.commands == ("keep", "left", "right") and planner.cfg.train.command_dropout == 0.0
    assert np.array_equal(planner.plan(obs, num_samples=3, seed=2).trajectories, want)
    with pytest.raises(ConfigError, match="'free' is not one of this run's commands.*before the free command"):
        planner.plan(obs, command="free")
    stored = json.loads((runs / "three" / "config.json").read_text())["run"]
    assert migrate_run(stored, RUN_VERSION) == stored
    no_cmd = to_v2(load_config(default_config_path("vqbet.yaml"), RunConfig))
    assert run_config(no_cmd, 2).encoder.commands == () and run_config(no_cmd, 2).train.command_dropout == 0.0
    with pytest.raises(ConfigError, match="train.command_dropout: is 0.5, but encoder.command_free is false"):
        load_config(TINY, RunConfig, ["encoder.use_command=true", "encoder.command_free=false"])


def to_v2(cfg: RunConfig) -> dict:
    from drivebet.config import to_dict

    run = to_dict(cfg)
    del run["encoder"]["command_free"], run["train"]["command_dropout"]
    return run


def test_a_planner_without_a_command_plans_freely_and_refuses_another(pipeline):
    planner = Planner.load(pipeline / "run")                   # the tiny MLP: use_command false
    obs = {k: v[:4] for k, v in load_samples(pipeline / "samples", "val").items()}
    assert planner.commands == () and planner_commands(object()) == ()
    assert np.array_equal(planner.plan(obs, command="free").trajectories, planner.plan(obs).trajectories)
    with pytest.raises(ConfigError, match="'left' asked of a planner that reads no command"):
        planner.plan(obs, command="left")


def test_the_onnx_graph_takes_the_free_command(runs):
    obs = _obs(runs)
    torch_planner, onnx_planner = Planner.load(runs / "free"), Planner.load(runs / "free", backend="onnx")
    for c in COMMAND_NAMES:
        np.testing.assert_allclose(onnx_planner.plan(obs, greedy=True, command=c).trajectories,
                                   torch_planner.plan(obs, greedy=True, command=c).trajectories, atol=1e-3)
    free = onnx_planner.plan(obs, greedy=True, command="free").trajectories
    assert not np.allclose(free, onnx_planner.plan(obs, greedy=True, command="keep").trajectories, atol=1e-6)


def test_the_closed_loop_tells_a_command_conditioned_planner_free(runs, tmp_path, monkeypatch):
    """Online the observation builder has no future to derive a command from (its zeros: keep); the driver hands
    over free to a run that has it, and the observation's keep to one of the 3 hindsight commands."""
    seen: dict[str, list] = {}
    real = Planner.plan

    def spy(self, obs, *args, **kwargs):
        seen.setdefault(str(self.cfg.encoder.command_free), []).append(np.asarray(obs["command"]).copy())
        return real(self, obs, *args, **kwargs)

    monkeypatch.setattr(Planner, "plan", spy)
    assert main(["eval", "closed-loop", "--planner", f"free={runs / 'free'}", "--planner", f"three={runs / 'three'}",
                 "--planner", f"free+select2={runs / 'free'}", "--episodes", "1", "--config",
                 str(default_config_path("tiny/closed_loop.yaml")), "--set", "duration_s=1.0",
                 "--out", str(tmp_path / "cl")]) == 0
    free, three = np.concatenate(seen["True"]), np.concatenate(seen["False"])
    assert len(free) >= 4 and (free == FREE_COMMAND).all() and (three == 0).all()


def test_open_loop_tells_a_command_run_the_label_or_free(runs):
    """eval open-loop's ``command``: "label" plans under the samples' hindsight command (as before), "free" as the
    closed loop does; both give the L2 of those very plans, and a run without a command plans the same in both."""
    from eval.open_loop import EvalConfig, evaluate_open_loop

    planner = Planner.load(runs / "free")
    val = load_samples(runs / "samples", "val")
    n = len(val["target"])
    figures = {}
    for command in ("label", "free"):
        cfg = EvalConfig(num_samples=2, n_examples=0, command=command, batch_size=n)
        res = evaluate_open_loop({"vq": planner}, runs / "samples", "val", cfg, progress=False)
        figures[command] = res.metrics["planners"]["vq"]["l2_m"]["at_t"]["3s"]
        told = None if command == "label" else "free"
        plan = planner.plan(val, greedy=True, command=told).trajectories[:, 0, 5, :2]     # t = 3 s
        valid = val["target_mask"][:, 5]
        want = float(np.linalg.norm(plan - val["target"][:, 5, :2], axis=-1)[valid].mean())
        assert figures[command] == pytest.approx(want, rel=1e-5)
    assert figures["label"] != pytest.approx(figures["free"], rel=1e-6)
    with pytest.raises(ConfigError, match="command: must be 'label' or 'free'"):
        EvalConfig(command="exit")
