"""Run config validation and the checks that refuse mismatched data or run folders."""

import pytest

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.errors import ConfigError, DataError
from drivebet.train import train
from drivebet.train.cli import resolve_config
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples


def test_shipped_configs_load_and_overrides_apply():
    for name in ("vqbet.yaml", "mlp.yaml", "tiny/vqbet.yaml", "tiny/mlp.yaml"):
        load_config(default_config_path(name), RunConfig)
    cfg = load_config(default_config_path("vqbet.yaml"), RunConfig, ["train.steps=200", "rvq.codebook_size=32"])
    assert cfg.train.steps == 200 and cfg.rvq.codebook_size == 32
    assert load_config(default_config_path("mlp.yaml"), RunConfig).model == "mlp"


def test_unknown_key_and_impossible_values_name_the_key():
    path = default_config_path("tiny/vqbet.yaml")
    with pytest.raises(ConfigError, match="gpt.n_layers"):
        load_config(path, RunConfig, ["gpt.n_layers=3"])
    with pytest.raises(ConfigError, match="gpt.n_embd"):
        load_config(path, RunConfig, ["gpt.n_embd=33"])
    with pytest.raises(ConfigError, match="model"):
        load_config(path, RunConfig, ["model=transformer"])
    with pytest.raises(ConfigError, match="rvq.ema_decay"):
        load_config(path, RunConfig, ["rvq.ema_decay=1.5"])


def test_resume_refuses_data_with_another_feature_layout(tmp_path):
    data = synthetic_samples(tmp_path / "a", 200, 32, seed=0)
    cfg = load_config(default_config_path("tiny/mlp.yaml"), RunConfig, ["train.steps=20"])
    train(cfg, data, tmp_path / "run")
    other = synthetic_samples(tmp_path / "b", 200, 32, seed=0, objects=8)
    with pytest.raises(DataError, match="'objects' is 8 but run .* was built for 16"):
        train(cfg, other, tmp_path / "run", resume=True)
    with pytest.raises(DataError, match="not empty"):
        train(cfg, data, tmp_path / "run")
    changed = load_config(default_config_path("tiny/mlp.yaml"), RunConfig, ["train.steps=20", "train.lr=0.1"])
    with pytest.raises(ConfigError, match="train.lr"):
        train(changed, data, tmp_path / "run", resume=True)
    assert resolve_config(None, tmp_path / "run", True, ["train.steps=40"]).train.steps == 40


def test_cli_trains_a_loadable_run_and_reports_errors_in_one_line(tmp_path, capsys):
    data = synthetic_samples(tmp_path / "s", 300, 32, seed=2)
    assert main(["train", "--config", str(default_config_path("tiny/mlp.yaml")), "--data", str(data),
                 "--out", str(tmp_path / "run"), "--set", "train.steps=30"]) == 0
    assert "best val L2" in capsys.readouterr().out
    assert (tmp_path / "run" / "model.safetensors").is_file()
    assert main(["train", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "r2")]) == 2
    assert "samples folder not found" in capsys.readouterr().err
