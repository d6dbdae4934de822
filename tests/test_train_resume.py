"""A run killed mid-training and resumed ends with exactly the weights and losses of an uninterrupted one."""

import pytest
from safetensors.torch import load_file

import drivebet.train.loop as train_module
from drivebet.config import default_config_path, load_config
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples

OVERRIDES = ["train.rvq_steps=30", "train.steps=30", "train.checkpoint_every=20", "train.val_every=15",
             "gpt.dropout=0.1", "train.batch_size=32"]


def _losses(run):
    return [line for line in (run / "log.jsonl").read_text().splitlines()]


def _kill_at(monkeypatch, step):
    """Make the run die (like a SIGINT) just before it logs ``step``."""
    real = train_module._write_record

    def write(log, record):
        if record["step"] == step and "split" not in record:
            raise KeyboardInterrupt
        real(log, record)

    monkeypatch.setattr(train_module, "_write_record", write)


def test_resume_after_kills_reproduces_the_uninterrupted_run(tmp_path, monkeypatch):
    data = synthetic_samples(tmp_path / "samples", 400, 64, seed=1)
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, OVERRIDES)
    train(cfg, data, tmp_path / "full")

    for kill in (25, 47):                    # once in stage 1 (checkpoint at 20), once in stage 2 (at 40)
        with monkeypatch.context() as m:
            _kill_at(m, kill)
            with pytest.raises(KeyboardInterrupt):
                train(cfg, data, tmp_path / "killed", resume=kill != 25)
    train(cfg, data, tmp_path / "killed", resume=True)

    assert _losses(tmp_path / "killed") == _losses(tmp_path / "full")
    for name in ("checkpoint/model.safetensors", "model.safetensors"):
        full, resumed = load_file(tmp_path / "full" / name), load_file(tmp_path / "killed" / name)
        assert full.keys() == resumed.keys()
        for key in full:
            assert (full[key] == resumed[key]).all(), f"{name}: {key} differs"
