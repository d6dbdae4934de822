"""The model-kind registry, the baselines' configs and VQ-BeT's ablation configs."""

import inspect

import pytest
import torch
import yaml

from drivebet.config import CONFIG_DIR, default_config_path, load_config, to_dict
from drivebet.errors import ConfigError
from drivebet.model.protocol import Exportable, FitsData, FlowExportable, PlannerModel, PolicyTargets, Stage1
from drivebet.model.registry import MODEL_KINDS, build_model, stage1_steps
from drivebet.train.resume import flatten as _flatten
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
        assert isinstance(model, PlannerModel)


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_every_kind_has_exactly_the_optional_hooks_its_registry_entry_declares(kind):
    entry = MODEL_KINDS[kind]
    model = build_model(load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig), DIMS)
    declared = {Stage1: entry.stage1, FitsData: entry.fits_data, PolicyTargets: entry.policy_targets,
                Exportable: entry.exports and not entry.flow_export, FlowExportable: entry.flow_export}
    assert {p.__name__: isinstance(model, p) for p in declared} == {p.__name__: v for p, v in declared.items()}
    assert ("primary_bias" in inspect.signature(model.plan).parameters) == entry.primary_bias
    assert bool(entry.no_export) == (not entry.exports)
    assert not entry.flow_export or entry.exports
    assert sum(e.reference for e in MODEL_KINDS.values()) == 1


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_a_run_config_holds_its_kinds_sections_only(kind):
    cfg = load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig)
    sections = set(to_dict(cfg)) - {"model", "encoder", "train"}
    owners = {"rvq": "vqbet", "heads": "vqbet", "mlp": "mlp", "ditflow": "ditflow", "bet": "bet", "arbet": "arbet",
              "gpt": {"vqbet", "bet"}}
    assert sections and all(kind in (owners[s] if isinstance(owners[s], set) else {owners[s]}) for s in sections)
    other = next(k for k in sorted(MODEL_KINDS) if k != kind)
    with pytest.raises(ConfigError, match=f"unknown config key {other}"):
        load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig, [f"{other}.x=1"])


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
