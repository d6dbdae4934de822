"""Every shipped configs/*.yaml equals its dataclass's defaults, but for the keys listed here with the reason: a
Python user who builds a config from its dataclass gets what the command line gets."""

import importlib

import pytest

from drivebet.config import CONFIG_DIR, default_config_path, load_config, to_dict
from drivebet.model.registry import MODEL_KINDS, run_config_class
from drivebet.train.resume import flatten
from drivebet.train_config import RunConfig

# configs/<name>.yaml -> the dataclass it configures
CLASSES = {
    "highway.yaml": "data_tools.highway.record:HighwayRecordConfig",
    "sumo.yaml": "data_tools.sumo.config:SumoConfig",
    "highd.yaml": "data_tools.highd.convert:HighDImportConfig",
    "samples.yaml": "data_tools.build.config:BuildConfig",
    "eval.yaml": "eval.open_loop:EvalConfig",
    "closed_loop.yaml": "eval.closed_loop.config:ClosedLoopConfig",
    "probes.yaml": "eval.probes.config:ProbesConfig",
    "replay.yaml": "eval.replay.episodes:ReplayConfig",
}
# files that are a variant of another's dataclass, not its defaults
VARIANTS = {"highway-fast.yaml": "highway-fast-v0 recording (the defaults are highway.yaml's highway-v0)",
            "highway-diverse.yaml": "a recording over lane counts, densities, speeds and hazards (highway-fast-v0 based)",
            "demo.yaml": "the demo's stages: data counts and configs of the whole pipeline run",
            "samples-commands.yaml": "samples.yaml with refused-wish commands, for command-conditioned training"}
# file -> {dotted key: the shipped value}, each differing from its dataclass default for the reason given
DOCUMENTED = {
    "mlp.yaml": {"encoder.objects": "tokens", "train.steps": 4000, "train.lr": 0.001,    # the MLP's own tuning of
                 "train.warmup_steps": 200, "train.checkpoint_every": 500},               # the shared sections
    "highway.yaml": {"env_config.lanes_count": 4, "env_config.vehicles_count": 50,        # passed to highway-env,
                     "env_config.vehicles_density": 1.0},                                 # default: the env's own
    "samples.yaml": {"max_anchors_per_scene": 4000},                                      # default 0: every anchor
    "closed_loop.yaml": {"select.lane_change_cost": 10.0},                                # default 0: no cost
    "probes.yaml": {"max_in_lane_decel_mps2": 6.0, "stopped_car.gaps_m": [50.0, 70.0, 90.0]},
}


def _differences(shipped: dict, defaults: dict) -> dict:
    return {k: v for k, v in shipped.items() if v != defaults.get(k)}


def test_every_shipped_yaml_is_covered():
    kinds = {f"{k}.yaml" for k in MODEL_KINDS}
    assert {p.name for p in CONFIG_DIR.glob("*.yaml")} == kinds | set(CLASSES) | set(VARIANTS)


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_each_kinds_yaml_equals_its_run_config_defaults_but_for_documented_keys(kind):
    shipped = flatten(to_dict(load_config(default_config_path(f"{kind}.yaml"), RunConfig)))
    defaults = flatten(to_dict(run_config_class(kind)()))
    assert set(shipped) == set(defaults)
    assert _differences(shipped, defaults) == DOCUMENTED.get(f"{kind}.yaml", {})


@pytest.mark.parametrize("name", sorted(CLASSES))
def test_each_yaml_equals_its_dataclass_defaults_but_for_documented_keys(name):
    module, cls_name = CLASSES[name].split(":")
    cls = getattr(importlib.import_module(module), cls_name)
    shipped = flatten(to_dict(load_config(default_config_path(name), cls)))
    defaults = flatten(to_dict(cls()))
    assert _differences(shipped, defaults) == DOCUMENTED.get(name, {})
