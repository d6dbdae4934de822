"""Truncated or corrupted files at every stage: a one-line error naming the file, exit 2, nothing overwritten."""

import shutil

import numpy as np
import pytest

from drivebet.cli import main
from drivebet.config import default_config_path

TINY = default_config_path("tiny")


def _damage(path, how, rng):
    raw = path.read_bytes()
    if how == "truncated":
        path.write_bytes(raw[: len(raw) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    else:  # the first 64 bytes overwritten (headers, magic numbers, JSON openings)
        path.write_bytes(rng.bytes(min(64, len(raw))) + raw[64:])


def _snapshot(folder):
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


# (file to damage, command, output that must not appear or change); {root} is the copied pipeline
CASES = [
    ("logs/agents/known-001.parquet", ["data", "build", "--config", str(TINY / "samples.yaml"), "--logs",
                                       "{root}/logs", "--out", "{root}/samples", "--no-progress"], "samples"),
    ("logs/scenes.json", ["data", "build", "--config", str(TINY / "samples.yaml"), "--logs", "{root}/logs",
                          "--out", "{root}/samples", "--no-progress"], "samples"),
    ("samples/train/objects.npy", ["train", "--config", str(TINY / "mlp.yaml"), "--data", "{root}/samples",
                                   "--out", "{root}/run2"], "run2"),
    ("samples/manifest.json", ["train", "--config", str(TINY / "mlp.yaml"), "--data", "{root}/samples",
                               "--out", "{root}/run2"], "run2"),
    ("samples/test/target.npy", ["eval", "open-loop", "--data", "{root}/samples", "--config",
                                 str(TINY / "eval.yaml"), "--planner", "cv", "--out", "{root}/report"], "report"),
    ("run/model.safetensors", ["eval", "open-loop", "--data", "{root}/samples", "--config", str(TINY / "eval.yaml"),
                               "--planner", "mlp={root}/run", "--out", "{root}/report"], "report"),
    ("run/config.json", ["eval", "open-loop", "--data", "{root}/samples", "--config", str(TINY / "eval.yaml"),
                         "--planner", "mlp={root}/run", "--out", "{root}/report"], "report"),
    ("run/model.safetensors", ["eval", "closed-loop", "--planner", "mlp={root}/run", "--episodes", "1",
                               "--config", str(TINY / "closed_loop.yaml"), "--out", "{root}/cl"], "cl"),
    ("run/config.json", ["eval", "closed-loop", "--planner", "mlp={root}/run", "--episodes", "1",
                         "--config", str(TINY / "closed_loop.yaml"), "--out", "{root}/cl"], "cl"),
    ("run/checkpoint/config.json", ["train", "--data", "{root}/samples", "--out", "{root}/run", "--resume",
                                    "--set", "train.steps=30"], "run"),
    ("run/checkpoint/model.safetensors", ["train", "--data", "{root}/samples", "--out", "{root}/run", "--resume",
                                          "--set", "train.steps=30"], "run"),
    ("run/checkpoint/training_state.pt", ["train", "--data", "{root}/samples", "--out", "{root}/run", "--resume",
                                          "--set", "train.steps=30"], "run"),
]


@pytest.mark.parametrize("how", ["truncated", "garbage", "empty"])
@pytest.mark.parametrize("file,command,output", CASES, ids=[f"{c[0]}>{c[1][0]}-{c[1][1]}" for c in CASES])
def test_damaged_file_gives_one_line_error_naming_it_and_overwrites_nothing(pipeline, tmp_path, capsys, file,
                                                                           command, output, how):
    root = tmp_path / "p"
    shutil.copytree(pipeline, root)
    _damage(root / file, how, np.random.default_rng(len(file)))
    before = _snapshot(root)
    capsys.readouterr()
    assert main([a.replace("{root}", str(root)) for a in command]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("drivebet: error: "), err
    assert str(root / file) in err[0], err[0]
    after = _snapshot(root)
    assert after == before       # the output (new or existing) and every input are untouched
    assert not list(root.rglob(".*tmp*")) and not list(root.rglob(".*scratch*"))
