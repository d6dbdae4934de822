"""Shared fixtures: synthetic scene logs (see tests/synthetic.py), a tiny pipeline and the tiny build config."""

from __future__ import annotations

import pytest
from synthetic import write_known_log

from data_tools.build.config import BuildConfig
from drivebet.cli import main
from drivebet.config import default_config_path, load_config


@pytest.fixture(scope="session")
def known_log(tmp_path_factory):
    """A scene-log folder with 4 copies of the known scene; read-only for tests."""
    return write_known_log(tmp_path_factory.mktemp("known_log"), n_scenes=4)


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory):
    """logs/ (4 copies of the known scene), samples/ built from them with the tiny config and run/, a tiny MLP
    trained 20 steps with a checkpoint at 10; read-only for tests (copy before damaging)."""
    root = tmp_path_factory.mktemp("pipeline")
    logs = write_known_log(root / "logs", n_scenes=4)
    tiny = default_config_path("tiny")
    assert main(["data", "build", "--config", str(tiny / "samples.yaml"), "--logs", str(logs), "--out",
                 str(root / "samples"), "--no-progress"]) == 0
    assert main(["train", "--config", str(tiny / "mlp.yaml"), "--data", str(root / "samples"), "--out",
                 str(root / "run"), "--set", "train.steps=20", "--set", "train.checkpoint_every=10"]) == 0
    return root


@pytest.fixture()
def tiny_build_config() -> BuildConfig:
    return load_config(default_config_path("tiny/samples.yaml"), BuildConfig)


@pytest.fixture()
def kernels_on(monkeypatch):
    """The C kernels are opt-in (DRIVEBET_KERNELS=1): on for the test and the processes it starts."""
    monkeypatch.setenv("DRIVEBET_KERNELS", "1")
