"""The model-kind registry, the baselines' configs and VQ-BeT's ablation configs."""

import pytest
import torch
import yaml

from drivebet.config import CONFIG_DIR, default_config_path, load_config, to_dict
from drivebet.errors import ConfigError
from drivebet.model.registry import MODEL_KINDS, build_model, stage1_steps
from drivebet.train import _flatten
from drivebet.train_config import RunConfig

DIMS = {"history": 4, "history_features": 4, "ego_features": 10, "objects": 16, "object_features": 10, "horizon": 12}
ABLATIONS = {
    "vqbet_no_offset": {"heads.offset": False},
    "vqbet_one_layer": {"rvq.num_quantizers": 1},
    "vqbet_codebook8": {"rvq.codebook_size": 8},
    "vqbet_primary5": {"heads.primary_weight": 5.0},      # secondary 0.5 is already the default
}


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_every_kind_has_a_default_and_a_tiny_config_that_build(kind):
    for path in (default_config_path(f"{kind}.yaml"), default_config_path(f"tiny/{kind}.yaml")):
        cfg = load_config(path, RunConfig)
        assert cfg.model == kind
        model = build_model(cfg, DIMS)
        assert type(model).__name__ == MODEL_KINDS[kind].cls
        assert stage1_steps(cfg) == (cfg.train.rvq_steps if kind == "vqbet" else 0)
        assert all(hasattr(model, m) for m in ("policy_parameters", "policy_loss", "plan"))


def test_an_unknown_kind_is_refused_by_name():
    with pytest.raises(ConfigError, match="model: 'diffusion' is not one of"):
        load_config(None, RunConfig, ["model=diffusion"])


def test_baselines_share_vqbets_encoder_and_optimiser_settings():
    vq = _flatten(to_dict(load_config(default_config_path("vqbet.yaml"), RunConfig)))
    for kind in ("ditflow", "bet", "arbet"):
        cfg = _flatten(to_dict(load_config(default_config_path(f"{kind}.yaml"), RunConfig)))
        for key in vq:
            if key.startswith("encoder.") or (key.startswith("train.") and "rvq" not in key):
                assert cfg[key] == vq[key], (kind, key)


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_each_ablation_differs_from_vqbet_in_its_named_keys_only(name):
    vq = _flatten(to_dict(load_config(default_config_path("vqbet.yaml"), RunConfig)))
    ab = _flatten(to_dict(load_config(CONFIG_DIR / "ablations" / f"{name}.yaml", RunConfig)))
    changed = {k: ab[k] for k in ab if ab[k] != vq[k]}
    assert changed == ABLATIONS[name]
    if name == "vqbet_primary5":
        assert ab["heads.secondary_weight"] == 0.5
    assert yaml.safe_load((CONFIG_DIR / "ablations" / f"{name}.yaml").read_text())["model"] == "vqbet"


def test_without_the_offset_head_the_plan_is_the_decoded_codes():
    cfg = load_config(CONFIG_DIR / "ablations" / "vqbet_no_offset.yaml", RunConfig)
    model = build_model(cfg, DIMS).eval()
    assert model.heads.offset_head is None
    assert not any(name.startswith("heads.offset_head") for name, _ in model.named_parameters())
    obs = {"ego_state": torch.randn(2, 10), "ego_history": torch.randn(2, 4, 4),
           "ego_history_mask": torch.ones(2, 4, dtype=torch.bool), "objects": torch.randn(2, 16, 10),
           "objects_mask": torch.ones(2, 16, dtype=torch.bool), "command": torch.zeros(2, dtype=torch.long)}
    with torch.no_grad():
        chunk, codes, _ = model.plan(obs, 3, False, 1.0, None, torch.Generator().manual_seed(0))
        assert torch.equal(chunk.flatten(0, 1), model.rvq.decode_codes(codes.flatten(0, 1)))
        target, mask = torch.randn(2, 12, 3), torch.ones(2, 12, dtype=torch.bool)
        loss, logs = model.policy_loss(obs, target, mask)
    later = sum(logs[f"code{i}_loss"] for i in range(1, cfg.rvq.num_quantizers))
    assert cfg.rvq.num_quantizers == 3
    assert torch.allclose(loss, logs["code0_loss"] + 0.5 * later)                # no offset term
