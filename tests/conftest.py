"""Shared fixtures: synthetic scene logs (see tests/synthetic.py) and the tiny build config."""

from __future__ import annotations

import pytest
from synthetic import write_known_log

from data_tools.build import BuildConfig
from drivebet.config import default_config_path, load_config


@pytest.fixture(scope="session")
def known_log(tmp_path_factory):
    """A scene-log folder with 4 copies of the known scene; read-only for tests."""
    return write_known_log(tmp_path_factory.mktemp("known_log"), n_scenes=4)


@pytest.fixture()
def tiny_build_config() -> BuildConfig:
    return load_config(default_config_path("tiny/samples.yaml"), BuildConfig)


@pytest.fixture()
def kernels_on(monkeypatch):
    """The C kernels are opt-in (DRIVEBET_KERNELS=1): on for the test and the processes it starts."""
    monkeypatch.setenv("DRIVEBET_KERNELS", "1")
