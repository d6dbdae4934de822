"""Scenario and suite configs: ``configs/scenarios/<name>.yaml`` and ``configs/suites/<suite>.yaml``.

A scenario is a highway-env road and traffic (``env_id`` plus its complete config overrides; the
closed-loop config's ``env`` section does not apply) with at most one of each scripted hazard of
``eval.scenarios.hazards`` and an optional episode length. A suite lists scenario names. Episode i of
a scenario under run seed s starts from the env reset with ``record-highway``'s seeds of (s, i); the
hazards draw from their own seeded streams, so an episode is reproducible from (scenario, seed, episode).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from data_tools.highway.env import SUPPORTED_ENVS, check_env_config
from drivebet.config import default_config_path, load_config, require
from drivebet.errors import ConfigError
from eval.closed_loop.config import ClosedLoopConfig
from eval.closed_loop.world import HighwaySource
from eval.scenarios.alongside import AlongsideHazard
from eval.scenarios.hazards import (
    CutInHazard,
    HardBrakeHazard,
    LaneDropHazard,
    StoppedCarHazard,
    TrafficSpeedHazard,
    TrucksHazard,
)

HAZARD_KEYS = ("traffic_speed", "trucks", "stopped_car", "hard_brake", "cut_in", "lane_drop",  # the order they
               "alongside")                                                                  # start in


@dataclass
class ScenarioConfig:
    """One scenario: road and traffic, its scripted hazards (each optional) and episode length."""

    description: str = ""
    env_id: str = "highway-fast-v0"
    env: dict[str, Any] = field(default_factory=dict)
    duration_s: float | None = None     # s; the closed-loop config's duration_s wins; None: the env's own
    traffic_speed: TrafficSpeedHazard | None = None
    trucks: TrucksHazard | None = None
    stopped_car: StoppedCarHazard | None = None
    hard_brake: HardBrakeHazard | None = None
    cut_in: CutInHazard | None = None
    lane_drop: LaneDropHazard | None = None
    alongside: AlongsideHazard | None = None

    def __post_init__(self) -> None:
        require(self.env_id in SUPPORTED_ENVS, "env_id", f"unknown env (known: {', '.join(SUPPORTED_ENVS)})")
        check_env_config(self.env_id, self.env, "env")
        require(self.duration_s is None or self.duration_s > 0, "duration_s", "must be > 0 or null")

    def hazards(self) -> tuple[Any, ...]:
        """The configured hazards, in start order."""
        return tuple(h for h in (getattr(self, k) for k in HAZARD_KEYS) if h is not None)


@dataclass(frozen=True)
class HazardEvents:
    """Builds one episode's fresh hazard events (``HighwaySource.events``); picklable for worker processes."""

    hazards: tuple[Any, ...]

    def __call__(self) -> list:
        return [h.event() for h in self.hazards]


@dataclass
class SuiteConfig:
    """A named list of scenarios (names of ``configs/scenarios/<name>.yaml`` or paths)."""

    description: str = ""
    scenarios: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        require(len(self.scenarios) > 0, "scenarios", "a suite needs at least one scenario")
        require(len(set(self.scenarios)) == len(self.scenarios), "scenarios", "names must be unique")


@dataclass
class Scenario:
    """A loaded scenario: its name, config and where it was read."""

    name: str
    cfg: ScenarioConfig
    path: Path

    def source(self, closed_loop: ClosedLoopConfig) -> HighwaySource:
        """The scenario's episodes as a world source."""
        return HighwaySource(self.cfg.env_id, dict(self.cfg.env), self.name, HazardEvents(self.cfg.hazards()),
                             closed_loop.default_duration_s)

    def closed_loop_config(self, closed_loop: ClosedLoopConfig) -> ClosedLoopConfig:
        """``closed_loop`` with the scenario's episode length, where the scenario sets one and the closed-loop
        config does not (a ``duration_s`` there, e.g. ``--set duration_s=8``, wins)."""
        if self.cfg.duration_s is None or closed_loop.duration_s is not None:
            return closed_loop
        return dataclasses.replace(closed_loop, duration_s=self.cfg.duration_s)


def _path(name_or_path: str, folder: str) -> Path:
    """A shipped config by name (``configs/<folder>/<name>.yaml``) or a YAML path."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml"):
        return p
    return default_config_path(f"{folder}/{name_or_path}.yaml")


def load_scenario(name_or_path: str) -> Scenario:
    """A scenario by name or path; an unknown name is a ConfigError listing the shipped ones."""
    path = _path(name_or_path, "scenarios")
    if not path.is_file():
        known = sorted(p.stem for p in default_config_path("scenarios").glob("*.yaml"))
        raise ConfigError(f"scenario {name_or_path!r}: no {path} (shipped scenarios: {', '.join(known)})")
    return Scenario(path.stem, load_config(path, ScenarioConfig), path)


def load_suite(name_or_path: str, only: list[str] | None = None) -> tuple[str, list[Scenario]]:
    """(suite name, its scenarios, loaded); ``only`` keeps those named (each must be in the suite)."""
    path = _path(name_or_path, "suites")
    if not path.is_file():
        known = sorted(p.stem for p in default_config_path("suites").glob("*.yaml"))
        raise ConfigError(f"--suite {name_or_path!r}: no {path} (shipped suites: {', '.join(known)})")
    suite = load_config(path, SuiteConfig)
    names = suite.scenarios
    if only:
        missing = [n for n in only if n not in names]
        if missing:
            raise ConfigError(f"--scenario {missing[0]!r}: not in suite {path.stem} ({', '.join(names)})")
        names = [n for n in names if n in only]
    return path.stem, [load_scenario(n) for n in names]
