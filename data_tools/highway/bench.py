"""Benchmark: highway-env simulation steps per second while recording with the expert ego.

Times ``record_episode`` (simulation, expert, box conversion and the scene-log table; not
the Parquet write) on the default recording config, episode after episode, until
``seconds`` of wall time have passed. ``python -m data_tools.highway.bench`` prints it.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

from data_tools.highway.env import SIM_DT
from data_tools.highway.record import HighwayRecordConfig, record_episode
from drivebet.config import default_config_path, load_config

BENCH_EPISODE_S = 10.0  # s simulated per bench episode, so a short bench still finishes whole episodes


def bench_highway(seconds: float = 10.0, config: str | Path | None = None) -> dict[str, Any]:
    """Record expert episodes for about ``seconds`` s of wall time; return the measured rates.

    Keys: env_id, vehicles (per episode), episodes, steps (simulation steps = frames after the
    first), agent_states (rows recorded), seconds (wall), steps_per_s, agent_states_per_s,
    lane_changes_per_min ({"left", "right"} per minute of simulated expert driving).
    """
    cfg = load_config(config or default_config_path("highway.yaml"), HighwayRecordConfig)
    cfg = dataclasses.replace(cfg, duration_s=min(cfg.duration_s, BENCH_EPISODE_S))
    episodes = steps = states = left = right = 0
    vehicles = 0
    start = time.perf_counter()
    while episodes == 0 or time.perf_counter() - start < seconds:
        meta, df = record_episode(cfg, run_seed=0, episode=episodes)
        episodes += 1
        steps += meta.n_frames - 1
        states += len(df)
        vehicles = int(df["agent_id"].nunique())
        left += meta.extra["expert_lane_changes"]["left"]
        right += meta.extra["expert_lane_changes"]["right"]
    wall = time.perf_counter() - start
    minutes = steps * SIM_DT / 60.0
    return {
        "env_id": cfg.env_id, "vehicles": vehicles, "episodes": episodes, "steps": steps, "agent_states": states,
        "seconds": wall, "steps_per_s": steps / wall, "agent_states_per_s": states / wall,
        "lane_changes_per_min": {"left": left / minutes, "right": right / minutes},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description="highway-env recording benchmark")
    parser.add_argument("--seconds", type=float, default=10.0, help="wall time to run (s)")
    parser.add_argument("--config", default=None, help="recording config (default configs/highway.yaml)")
    args = parser.parse_args()
    r = bench_highway(args.seconds, args.config)
    print(f"highway-env {r['env_id']} ({r['vehicles']} vehicles): {r['steps_per_s']:.1f} simulation steps/s, "
          f"{r['agent_states_per_s']:.0f} agent states/s over {r['steps']} steps in {r['seconds']:.1f} s; "
          f"expert lane changes/min: {r['lane_changes_per_min']['left']:.2f} left, "
          f"{r['lane_changes_per_min']['right']:.2f} right")


if __name__ == "__main__":
    main()
