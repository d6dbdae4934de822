"""Learned planners in the closed loop: a tiny MLP and VQ-BeT trained here, driven through the CLI."""

import json
import shutil

import pytest
from tiny_pipeline import record_and_build

from drivebet.cli import main
from drivebet.config import default_config_path

TINY = str(default_config_path("tiny/closed_loop.yaml"))


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(samples folder, mlp run, vqbet run) from 2 tiny recorded highway-fast-v0 episodes (one train, one val)."""
    root = tmp_path_factory.mktemp("closed_loop_planners")
    record_and_build(root, 2, "{train: 0.5, val: 0.5, test: 0.0}")
    for kind in ("mlp", "vqbet"):
        assert main(["train", "--config", str(default_config_path(f"tiny/{kind}.yaml")), "--data",
                     str(root / "samples"), "--out", str(root / kind), "--set", "train.steps=40",
                     "--set", "train.rvq_steps=40"]) == 0
    return root / "samples", root / "mlp", root / "vqbet"


def _drive(samples, mlp, vqbet, out, extra=()):
    return main(["eval", "closed-loop", "--planner", str(mlp), "--planner", str(vqbet), "--planner",
                 f"vqbet+select4={vqbet}", "--data", str(samples), "--episodes", "2", "--seed", "1", "--config", TINY,
                 "--set", "duration_s=3.0", "--out", str(out), *extra])


def test_mlp_vqbet_and_select_drive_and_repeat_exactly(trained, tmp_path):
    samples, mlp, vqbet = trained
    assert _drive(samples, mlp, vqbet, tmp_path / "a") == 0
    assert _drive(samples, mlp, vqbet, tmp_path / "b") == 0
    a = json.loads((tmp_path / "a" / "metrics.json").read_text())
    b = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert a["order"] == ["expert", "mlp", "vqbet", "vqbet+select4"]
    for label in a["order"]:
        eps = a["drivers"][label]["episodes"]
        assert len(eps) == 2 and all(m["replans"] == 6 or m["collided"] for m in eps)
        # sampled plans are seeded per (episode, replan): a rerun repeats every figure
        assert eps == b["drivers"][label]["episodes"]
    assert a["drivers"]["vqbet+select4"]["spec"]["select_k"] == 4


def test_run_carries_its_observation_config_so_no_samples_are_needed(trained, tmp_path, capsys):
    samples, mlp, _ = trained
    header = json.loads((mlp / "config.json").read_text())
    manifest = json.loads((samples / "manifest.json").read_text())
    assert header["observation"] == manifest["config"]["observation"]
    rc = main(["eval", "closed-loop", "--planner", str(mlp), "--config", TINY,
               "--set", "duration_s=2.0", "--episodes", "1", "--out", str(tmp_path / "ok")])
    assert rc == 0 and (tmp_path / "ok" / "metrics.json").is_file()


def test_run_without_observation_config_needs_the_samples(trained, tmp_path, capsys):
    _, mlp, _ = trained
    old = tmp_path / "old_run"
    shutil.copytree(mlp, old)
    header = json.loads((old / "config.json").read_text())
    del header["observation"]  # a run folder written before runs carried their observation config
    (old / "config.json").write_text(json.dumps(header))
    (old / "files.json").unlink()  # nor a file list
    rc = main(["eval", "closed-loop", "--planner", f"mlp={old}", "--config", TINY,
               "--episodes", "1", "--out", str(tmp_path / "r")])
    assert rc == 2
    assert "holds no observation config: pass --data SAMPLES" in capsys.readouterr().err


def test_executing_a_second_of_each_plan_equals_replanning_at_1_hz(trained, tmp_path):
    samples, _, vqbet = trained

    def drive(out, *extra):
        assert main(["eval", "closed-loop", "--planner", str(vqbet), "--data", str(samples),
                     "--episodes", "2", "--seed", "1", "--config", TINY, "--set", "duration_s=3.0",
                     "--set", "planner.ensemble=0.5", "--out", str(tmp_path / out), *extra]) == 0
        return json.loads((tmp_path / out / "metrics.json").read_text())["drivers"]["vqbet"]["episodes"]

    held = drive("held", "--set", "planner.execute_s=1.0")
    slow = drive("slow", "--set", "replan_hz=1")
    every = drive("every")
    for h, s, e in zip(held, slow, every, strict=True):
        assert {k for k in h if h[k] != s[k]} <= {"replans"}   # planner calls at 2 Hz, half of them 'keep'
        assert h["progress_m"] != e["progress_m"]               # replanning every 0.5 s drives differently
