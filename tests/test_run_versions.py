"""Run-config format versions: a version-1 run (every kind's sections, written by the code before kinds had their
own run configs; tests/fixtures/runs_v1) loads and plans bit for bit as it did; stored observation configs get
the values of before their newer keys."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from drivebet.checkpoint import read_header
from drivebet.config import default_config_path, from_dict, load_config, to_dict
from drivebet.errors import ConfigError, DataError
from drivebet.model.registry import MODEL_KINDS, run_config_class
from drivebet.observation import ObservationConfig
from drivebet.planner import Planner
from drivebet.samples import LEGACY_OBSERVATION
from drivebet.train_config import LEGACY_V1, RUN_VERSION, RunConfig, migrate_run, run_config

FIXTURES = Path(__file__).parent / "fixtures" / "runs_v1"
SECTIONS = {"vqbet": ("rvq", "gpt", "heads"), "ditflow": ("ditflow",)}


def _observations() -> dict[str, np.ndarray]:
    with np.load(FIXTURES / "observations.npz") as f:
        return {k: f[k] for k in f.files}


@pytest.fixture
def one_thread():
    """The fixture's plans were made with one intra-op thread (another count may round differently)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("kind", ["vqbet", "ditflow"])
def test_a_version_1_run_with_every_kinds_sections_plans_bit_identically(kind, one_thread):
    run = FIXTURES / f"{kind}_v1"
    stored = json.loads((run / "config.json").read_text())
    assert stored["version"] == 1 and {"rvq", "heads", "mlp", "ditflow", "bet", "arbet"} <= set(stored["run"])
    header, cfg, _ = read_header(run)
    assert header["version"] == RUN_VERSION and type(cfg) is run_config_class(kind)
    assert set(header["run"]) == set(to_dict(cfg)) == {"model", "encoder", "train", *SECTIONS[kind]}
    obs = _observations()
    with np.load(FIXTURES / f"{kind}_v1_plans.npz") as want:
        planner = Planner.load(run)
        assert np.array_equal(planner.plan(obs, greedy=True).trajectories, want["greedy"])
        sampled = planner.plan(obs, num_samples=4, seed=3)
        assert np.array_equal(sampled.trajectories, want["sampled"])
        if kind == "vqbet":
            assert np.array_equal(sampled.codes, want["sampled_codes"])
            assert np.array_equal(sampled.probs, want["sampled_probs"])
            assert (cfg.rvq.residual, cfg.rvq.frame) == ("cv", "lane")
        else:
            fewer = Planner.load(run, overrides={"ditflow.steps": 2}).plan(obs, num_samples=4, seed=3)
            assert np.array_equal(fewer.trajectories, want["sampled_steps2"])


def test_a_version_1_config_without_a_key_gets_the_value_it_had_before_the_key():
    stored = json.loads((FIXTURES / "vqbet_v1" / "config.json").read_text())["run"]
    for key in LEGACY_V1:
        section, leaf = key.split(".")
        del stored[section][leaf]
    cfg = run_config(stored, 1)
    assert (cfg.rvq.num_quantizers, cfg.rvq.residual, cfg.rvq.frame) == (2, "none", "ego")
    assert (cfg.plan_residual, cfg.plan_frame) == ("none", "ego")
    assert to_dict(run_config(stored, 1)) != to_dict(run_config_class("vqbet")())


@pytest.mark.parametrize("kind", sorted(MODEL_KINDS))
def test_a_current_run_config_migrates_to_itself(kind):
    current = to_dict(load_config(default_config_path(f"tiny/{kind}.yaml"), RunConfig))
    assert migrate_run(current, RUN_VERSION) == current
    assert to_dict(run_config(current, RUN_VERSION)) == current


def test_a_newer_version_or_a_foreign_section_is_refused_by_name(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    for name in ("config.json", "stats.json"):
        (run / name).write_bytes((FIXTURES / "vqbet_v1" / name).read_bytes())
    header = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**header, "version": RUN_VERSION + 1}))
    with pytest.raises(DataError, match=f"version: {RUN_VERSION + 1} is newer"):
        read_header(run)
    (run / "config.json").write_text(json.dumps({**header, "version": RUN_VERSION}))   # current, yet five sections
    with pytest.raises(DataError, match="unknown config key run.arbet"):
        read_header(run)
    with pytest.raises(ConfigError, match="model: 'diffusion' is not one of"):
        run_config({"model": "diffusion"}, 1)


def test_a_stored_observation_config_without_the_newer_keys_keeps_them_off(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    header = json.loads((FIXTURES / "vqbet_v1" / "config.json").read_text())
    for key in LEGACY_OBSERVATION:
        header["observation"].pop(key, None)
    (run / "config.json").write_text(json.dumps(header))
    (run / "stats.json").write_bytes((FIXTURES / "vqbet_v1" / "stats.json").read_bytes())
    observation = from_dict(ObservationConfig, read_header(run)[0]["observation"])
    assert {k: getattr(observation, k) for k in LEGACY_OBSERVATION} == LEGACY_OBSERVATION
    assert (ObservationConfig().lanes_ahead, ObservationConfig().neighbours) == (True, True)
