"""Device choice and mixed precision: ``auto`` resolution, clear errors without CUDA, the CPU path of
``Planner.load(device=...)``, and model code that keeps every tensor on its input's device."""

import numpy as np
import pytest
import torch

from drivebet.cli import main
from drivebet.config import default_config_path, load_config
from drivebet.device import autocast, resolve_device, resolve_precision
from drivebet.errors import ConfigError
from drivebet.model.registry import MODEL_KINDS, build_model
from drivebet.normalize import feature_dims
from drivebet.planner import Planner
from drivebet.samples import OBS_KEYS, load_samples
from drivebet.train import train
from drivebet.train_config import RunConfig
from eval.bench.model import synthetic_samples, synthetic_split

SHORT = ["train.rvq_steps=5", "train.steps=5", "train.val_every=5", "train.batch_size=32"]


def _fake_gpus(monkeypatch, count, bf16=True):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda: bf16)
    monkeypatch.setattr(torch.cuda, "get_device_name", lambda device=None: "Tesla T4")


def test_auto_means_cuda_exactly_when_torch_sees_a_gpu(monkeypatch):
    _fake_gpus(monkeypatch, 2)
    assert resolve_device("auto") == torch.device("cuda", 0)
    assert resolve_device("cuda", index=1) == torch.device("cuda", 1)
    assert resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"train\.device: process 2 needs GPU 2, but 2 are visible"):
        resolve_device("auto", index=2)
    _fake_gpus(monkeypatch, 0)
    assert resolve_device("auto") == torch.device("cpu")
    with pytest.raises(ConfigError, match=r"^train\.device: cuda, but torch .* sees no CUDA GPU"):
        resolve_device("cuda")
    with pytest.raises(ConfigError, match=r"^device: 'gpu' is not one of \['auto', 'cpu', 'cuda'\]"):
        resolve_device("gpu", "device")


def test_precision_on_cuda_is_bf16_where_supported_else_fp16_and_fp16_is_refused_on_the_cpu(monkeypatch):
    gpu = torch.device("cuda", 0)
    _fake_gpus(monkeypatch, 1, bf16=True)
    assert resolve_precision("auto", gpu) == "bf16"
    assert resolve_precision("fp32", gpu) == "fp32"
    _fake_gpus(monkeypatch, 1, bf16=False)
    assert resolve_precision("auto", gpu) == "fp16"
    with pytest.raises(ConfigError, match=r"train\.precision: bf16, but Tesla T4 has no bf16 support"):
        resolve_precision("bf16", gpu)
    cpu = torch.device("cpu")
    with pytest.raises(ConfigError, match=r"train\.precision: fp16 needs train\.device cuda"):
        resolve_precision("fp16", cpu)
    assert resolve_precision("bf16", cpu) == "bf16" and resolve_precision("fp32", cpu) == "fp32"
    with autocast(cpu, "bf16"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16
    with autocast(cpu, "fp32"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.float32


def test_training_on_cuda_without_one_is_a_config_error_naming_train_device(tmp_path, monkeypatch, capsys):
    _fake_gpus(monkeypatch, 0)
    data = synthetic_samples(tmp_path / "samples", 64, 32, seed=0)
    code = main(["train", "--config", str(default_config_path("tiny/vqbet.yaml")), "--data", str(data),
                 "--out", str(tmp_path / "run"), "--set", "train.device=cuda"])
    assert code == 2
    assert "drivebet: error: train.device: cuda, but torch" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    with pytest.raises(ConfigError, match=r"train\.device"):
        load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, ["train.device=gpu"])


def test_planner_load_takes_a_device_and_auto_is_the_cpu_here(tmp_path, monkeypatch):
    data = synthetic_samples(tmp_path / "samples", 128, 32, seed=0)
    cfg = load_config(default_config_path("tiny/vqbet.yaml"), RunConfig, SHORT)
    assert train(cfg, data, tmp_path / "run")["device"] == "cpu"        # train.device: auto
    obs = load_samples(data, "val", limit=4, keys=OBS_KEYS)
    ref = Planner.load(tmp_path / "run").plan(obs, num_samples=3, seed=5)
    _fake_gpus(monkeypatch, 0)
    auto = Planner.load(tmp_path / "run", device="auto")
    assert auto.device == torch.device("cpu")
    got = auto.plan(obs, num_samples=3, seed=5)
    assert np.array_equal(got.trajectories, ref.trajectories) and np.array_equal(got.codes, ref.codes)
    with pytest.raises(ConfigError, match=r"^device: cuda, but torch"):
        Planner.load(tmp_path / "run", device="cuda")


@pytest.mark.parametrize("objects", ["tokens", "pooled"])
@pytest.mark.parametrize("kind", sorted(set(MODEL_KINDS) - {"arbet"}))   # ARBeT tokenises numpy arrays
def test_model_code_creates_its_tensors_on_the_input_device(kind, objects):
    """On the meta device (no data, a stand-in for an absent GPU) an op that mixes in a CPU tensor
    fails, as it would on CUDA; VQ-BeT's quantizer statistics need data, so its loss is checked
    from the heads on."""
    arrays = synthetic_split(6, np.random.default_rng(0))
    dims = dict(feature_dims(arrays), horizon=12)
    dropout = {"vqbet": "gpt", "bet": "gpt", "mlp": "mlp", "ditflow": "ditflow.trunk", "arbet": "arbet.trunk"}[kind]
    cfg = load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig,
                      [f"{dropout}.dropout=0.1", f"encoder.objects={objects}"])
    model = build_model(cfg, dims).to("meta").train()
    obs = {k: torch.from_numpy(np.asarray(arrays[k])).to("meta") for k in OBS_KEYS if k in arrays}
    obs["command"] = obs["command"].long()
    target, mask = (torch.from_numpy(arrays[k]).to("meta") for k in ("target", "target_mask"))
    for greedy in (True, False):
        chunk, _, _ = model.plan(obs, 2, greedy, 1.0, None, None)
        assert chunk.device.type == "meta" and chunk.shape == (6, 2, 12, 3)
    if kind == "vqbet":            # the loss without the quantizer's code statistics (bincount needs data)
        h = model.encode(obs)
        codes = torch.zeros(6, cfg.rvq.num_quantizers, dtype=torch.long, device="meta")
        loss, _ = model.heads.loss(h, codes, model.rvq.decode_codes(codes), target, mask)
    else:
        loss, _ = model.policy_loss(obs, target, mask)
    assert loss.device.type == "meta"
