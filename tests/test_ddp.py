"""Data-parallel training: 2 gloo processes on the CPU train what 1 process trains with the same
global batch; a killed 2-process run resumes to exactly the uninterrupted one (torchrun and
``--ddp`` run the same code)."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import drivebet.train.loop as train_module
from drivebet import distributed
from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError
from drivebet.sample_writer import write_samples
from drivebet.samples import load_samples, read_manifest
from drivebet.train import train, train_and_report
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples

# 20 stage-1 + 30 stage-2 steps; fp32 so that only the order of float sums differs between the runs
BASE = ["train.rvq_steps=20", "train.steps=30", "train.batch_size=32", "train.val_every=15",
        "train.checkpoint_every=20", "train.precision=fp32", "train.threads=1"]
# 1 and 2 processes differ by rounding alone: at most 2e-7 relative over the 30 stage-2 steps (measured);
# the masked-mean weighting of partly valid targets (not used here) would give ~1e-4
REL_TOL = 1e-5


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """Synthetic samples with every waypoint valid: the global loss is then exactly the mean of the
    shard losses (a masked mean weights shards by their valid waypoints, see the trainer)."""
    root = tmp_path_factory.mktemp("ddp")
    raw = synthetic_samples(root / "raw", 400, 64, seed=1)
    splits = {s: load_samples(raw, s) for s in ("train", "val", "test")}
    for arrays in splits.values():
        arrays["target_mask"][:] = True
    return write_samples(root / "samples", splits, read_manifest(raw))


def _records(run):
    return [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]


def _train_killed_at(cfg, data, out, resume, step):
    """A rank's job that dies (like a SIGINT) on rank 0 just before it logs ``step``."""
    real = train_module._write_record

    def write(log, record):
        if record["step"] == step and "split" not in record:
            raise KeyboardInterrupt
        real(log, record)

    train_module._write_record = write
    train(cfg, data, out, resume=resume)


def test_two_processes_train_what_one_trains_with_the_same_global_batch(data, tmp_path):
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, BASE)
    summary = train(cfg, data, tmp_path / "one")
    assert (summary["world"], summary["device"]) == (1, "cpu")
    assert distributed.launch(2, train_and_report, cfg, data, tmp_path / "two", False) == 0

    one, two = _records(tmp_path / "one"), _records(tmp_path / "two")
    assert [(r["step"], "split" in r) for r in one] == [(r["step"], "split" in r) for r in two]
    stage1 = [(a, b) for a, b in zip(one, two, strict=True) if a["stage"] == 1]
    assert len(stage1) == 20 + 2 and all(a == b for a, b in stage1)     # stage 1 runs whole on every rank
    stage2 = [(a, b) for a, b in zip(one, two, strict=True) if a["stage"] == 2 and "split" not in a]
    assert len(stage2) == 30
    for a, b in stage2:
        assert b["loss"] == pytest.approx(a["loss"], rel=REL_TOL), a["step"]
        assert b["offset_loss"] == pytest.approx(a["offset_loss"], rel=REL_TOL), a["step"]
    # a sign that the ranks' gradients were averaged, not that one rank trained alone on its half:
    # the losses fall from ~6 to ~3, and the final validation agrees closely
    assert stage2[-1][0]["loss"] < 0.7 * stage2[0][0]["loss"]
    assert two[-1]["l2_avg"] == pytest.approx(one[-1]["l2_avg"], rel=REL_TOL)
    w1, w2 = load_file(tmp_path / "one" / "model.safetensors"), load_file(tmp_path / "two" / "model.safetensors")
    assert torch.equal(w1["rvq.quantizer.codebooks"], w2["rvq.quantizer.codebooks"])
    worst = max(float((w1[k] - w2[k]).abs().max()) for k in w1 if w1[k].is_floating_point())
    assert worst < 1e-3                                                  # measured 6e-5


def test_a_killed_two_process_run_resumes_to_the_uninterrupted_one(data, tmp_path):
    """The uninterrupted run goes through torchrun, the killed and resumed one through launch (--ddp):
    with dropout on, each rank's own RNG stream must be saved and restored."""
    overrides = BASE + ["gpt.dropout=0.1", "train.rvq_steps=10", "train.steps=20", "train.checkpoint_every=10",
                        "train.val_every=10"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2", "-m", "drivebet",
           "train", "--config", str(default_config_path("tiny/vqbet.yaml")), "--data", str(data),
           "--out", str(tmp_path / "full")] + [a for o in overrides for a in ("--set", o)]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "2 processes x 1 threads" in done.stdout and done.stdout.count("run folder") == 1   # rank 0 reports

    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, overrides)
    assert distributed.launch(2, _train_killed_at, cfg, data, tmp_path / "killed", False, 27) == 130   # after 20
    assert json.loads((tmp_path / "killed" / "log.jsonl").read_text().splitlines()[-1])["step"] == 26
    assert main(["train", "--ddp", "2", "--data", str(data), "--out", str(tmp_path / "killed"), "--resume"]) == 0

    full, resumed = tmp_path / "full", tmp_path / "killed"
    assert (resumed / "log.jsonl").read_text() == (full / "log.jsonl").read_text()
    for name in ("checkpoint/model.safetensors", "model.safetensors"):
        a, b = load_file(full / name), load_file(resumed / name)
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), name
    state = torch.load(full / "checkpoint" / "training_state.pt", weights_only=True)
    assert len(state["rng_ranks"]) == 2
    assert not torch.equal(state["rng_ranks"][0]["cpu"], state["rng_ranks"][1]["cpu"])   # own streams


def test_shards_split_the_global_batch_and_errors_are_clear(data, tmp_path, monkeypatch, capsys):
    idx = np.arange(10, 15)
    shards = [distributed.Group(rank=r, world=2).shard(idx) for r in range(2)]
    assert [s.tolist() for s in shards] == [[10, 11, 12], [13, 14]]
    assert distributed.Group().shard(idx) is idx

    monkeypatch.setattr(distributed, "usable_cores", lambda: 16)
    assert distributed.rank_threads("auto", 2) == 8 and distributed.rank_threads("auto", 32) == 1
    assert distributed.rank_threads(3, 2) == 3

    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, BASE + ["train.batch_size=1"])
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    with pytest.raises(ConfigError, match=r"train\.batch_size: 1 samples per step cannot be split over 2"):
        train(cfg, data, tmp_path / "run")
    assert not (tmp_path / "run").exists()
    assert main(["train", "--ddp", "2", "--data", str(data), "--out", str(tmp_path / "run")]) == 2
    assert "use torchrun or --ddp, not both" in capsys.readouterr().err
    monkeypatch.setenv("RANK", "2")
    with pytest.raises(ConfigError, match="RANK=2, LOCAL_RANK=2 do not fit WORLD_SIZE=2"):
        distributed.env_ranks()
