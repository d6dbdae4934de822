"""highway-env environments configured so that one simulation step is one 10 Hz scene-log frame.

highway-env integrates the road at ``simulation_frequency`` and lets the policy act at
``policy_frequency``; we set both to ``SIM_HZ`` so that ``env.step`` advances exactly one
recorded frame, and so that the closed-loop harness (which replans through ``env.step``)
sees the same dynamics the recorder logged. The recorder itself advances the road with
``step_simulation``: the same ``road.act(); road.step(dt)`` that ``AbstractEnv._simulate``
runs, minus the observation and reward that it does not need (they cost half the step
time on small roads).
"""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from collections.abc import Callable
from typing import Any

from drivebet.errors import ConfigError

# pygame (imported by highway-env's viewer) prints a banner on import; it is noise in
# every worker's output and in the CLI's.
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402,F401  (registers the envs with gymnasium)

from data_tools.highway.fast_road import install as _install_fast_road  # noqa: E402
from data_tools.highway.lane_drop import ENV_ID as LANE_DROP  # noqa: E402  (registers drivebet's lane drop)

_install_fast_road()  # highway-env's neighbour search, gaps and collision loop: same answers, less time

SIM_HZ = 10
SIM_DT = 1.0 / SIM_HZ

# Straight multi-lane highways, on-ramp merges and drivebet's lane drop (``lane_drop``): the roads the
# scene-log format and the observation builder are written for.
SUPPORTED_ENVS = ("highway-v0", "highway-fast-v0", "merge-v0", "merge-v1", "merge-generic-v0", "merge-generic-v1",
                  LANE_DROP)

# Keys make_env owns: the 10 Hz contract.
_FIXED = {"simulation_frequency": SIM_HZ, "policy_frequency": SIM_HZ}


def default_env_config(env_id: str) -> dict[str, Any]:
    """The full default config dict of a supported env id (before our overrides)."""
    check_env_id(env_id)
    env_cls = gym.envs.registration.load_env_creator(gym.spec(env_id).entry_point)
    return env_cls.default_config()


def check_env_id(env_id: str, where: str = "env_id") -> None:
    """Raise ConfigError naming ``env_id`` unless it is one of SUPPORTED_ENVS."""
    if env_id not in SUPPORTED_ENVS:
        raise ConfigError(f"{where}: unknown highway-env id {env_id!r} (supported: {', '.join(SUPPORTED_ENVS)})")


def check_env_config(env_id: str, env_config: dict[str, Any], where: str = "env_config") -> None:
    """Reject keys the env does not know (typos would silently do nothing) and 10 Hz violations."""
    known = default_env_config(env_id)
    for key, value in env_config.items():
        if key not in known:
            raise ConfigError(f"{where}.{key}: not a config key of {env_id} (known: {', '.join(sorted(known))})")
        if key in _FIXED and value != _FIXED[key]:
            raise ConfigError(f"{where}.{key}: must be {_FIXED[key]} (one simulation step = one 10 Hz frame)")


def make_env(env_id: str, env_config: dict[str, Any], seed: int, render: bool = False) -> gym.Env:
    """A reset highway-env env simulating at 10 Hz, one ``env.step`` = one simulation step of SIM_DT s.

    ``env_config`` overrides the env's own defaults (e.g. ``lanes_count``, ``vehicles_count``,
    ``vehicles_density``, ``duration``); ``simulation_frequency``/``policy_frequency`` are fixed
    at 10. ``render=True`` gives ``render_mode="rgb_array"`` (and SDL a runtime folder: ``sdl_runtime_dir``).
    Unknown ids or keys -> ConfigError.
    The env is reset with ``seed``, so its traffic is a deterministic function of
    (env_id, env_config, seed).
    """
    check_env_id(env_id)
    check_env_config(env_id, env_config)
    config = {**env_config, **_FIXED}
    if render:
        sdl_runtime_dir()
    # The passive checker would validate the first step's observation, which the recorder never computes.
    env = gym.make(env_id, config=config, render_mode="rgb_array" if render else None, disable_env_checker=True)
    env.reset(seed=seed)
    return env


def sdl_runtime_dir() -> str:
    """Make ``XDG_RUNTIME_DIR`` a usable folder before SDL's video starts; return it.

    highway-env's viewer starts pygame's display, whose Wayland probe prints "error: XDG_RUNTIME_DIR is
    invalid or not set in the environment." where the variable is unset or names no folder (a machine
    without a user session): then it is pointed at a private temporary folder (mode 0700, removed at
    exit), where SDL finds no compositor and goes on quietly. SDL_VIDEODRIVER stays as it is: the dummy
    video driver makes highway-env skip drawing, and every frame comes out black."""
    current = os.environ.get("XDG_RUNTIME_DIR", "")
    if current and os.path.isabs(current) and os.path.isdir(current):
        return current
    folder = tempfile.mkdtemp(prefix="drivebet-sdl-")
    atexit.register(shutil.rmtree, folder, True)
    os.environ["XDG_RUNTIME_DIR"] = folder
    return folder


def step_simulation(env: gym.Env, before_move: Callable[[], None] | None = None) -> bool:
    """Advance the road by one SIM_DT step (every vehicle acts, then moves); True if the episode ended.

    The episode ends when the env's own termination rule fires (ego crashed, or, for merges,
    the ego passed the end of the ramp section). Observation and reward are not computed.
    ``before_move`` runs after every vehicle chose its controls and before they move (the
    recorder's perturbation bursts edit ``vehicle.action`` there).
    """
    base = env.unwrapped
    base.road.act()
    if before_move is not None:
        before_move()
    base.road.step(SIM_DT)
    base.time += SIM_DT
    base.steps += 1
    # The env's termination rule (crash / end of the merge section) is what env.step would report.
    return bool(base._is_terminated())
