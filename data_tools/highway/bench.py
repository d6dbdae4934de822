"""Benchmark: highway-env simulation steps per second while recording with the expert ego.

Times ``record_episode`` (simulation, expert, box conversion and the scene-log table; not
the Parquet write) on the default recording config, episode after episode, until
``seconds`` of wall time have passed. ``python -m data_tools.highway.bench`` prints it;
``--against-highway-env N`` records N episodes twice each, alternating drivebet's neighbour search and
collision loop (data_tools.highway.fast_road) with highway-env's own, checks the tables are equal and prints
the speed ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path
from typing import Any

from data_tools.highway import fast_road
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


def against_highway_env(episodes: int, config: str | Path | None = None,
                        overrides: list[str] | None = None) -> dict[str, Any]:
    """Record ``episodes`` episodes with highway-env's own ``Road`` methods and with fast_road's, alternating which
    goes first; {"own_s", "fast_s", "ratio", "equal"} (equal: every table and meta the same)."""
    cfg = load_config(config or default_config_path("highway.yaml"), HighwayRecordConfig, overrides)
    seconds = {"own": 0.0, "fast": 0.0}
    equal = True
    try:
        for episode in range(episodes):
            out = {}
            for mode in (("own", "fast") if episode % 2 == 0 else ("fast", "own")):
                (fast_road.uninstall if mode == "own" else fast_road.install)()
                start = time.perf_counter()
                out[mode] = record_episode(cfg, run_seed=0, episode=episode)
                seconds[mode] += time.perf_counter() - start
            equal &= out["own"][1].equals(out["fast"][1]) and out["own"][0].extra == out["fast"][0].extra
    finally:
        fast_road.install()
    return {"own_s": seconds["own"], "fast_s": seconds["fast"], "ratio": seconds["own"] / seconds["fast"],
            "equal": equal}


def main() -> None:
    parser = argparse.ArgumentParser(description="highway-env recording benchmark")
    parser.add_argument("--seconds", type=float, default=10.0, help="wall time to run (s)")
    parser.add_argument("--config", default=None, help="recording config (default configs/highway.yaml)")
    parser.add_argument("--against-highway-env", type=int, default=0, metavar="N",
                        help="record N episodes with highway-env's own neighbour search, gaps and collision loop "
                             "and with drivebet's (fast_road), alternating; print both times, the ratio and whether "
                             "the tables are equal")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a recording config key (with --against-highway-env)")
    args = parser.parse_args()
    if args.against_highway_env:
        r = against_highway_env(args.against_highway_env, args.config, args.set)
        print(f"{args.against_highway_env} episodes: highway-env's own {r['own_s']:.1f} s, drivebet's fast_road "
              f"{r['fast_s']:.1f} s, {r['ratio']:.2f}x; tables equal: {r['equal']}")
        return
    r = bench_highway(args.seconds, args.config)
    print(f"highway-env {r['env_id']} ({r['vehicles']} vehicles): {r['steps_per_s']:.1f} simulation steps/s, "
          f"{r['agent_states_per_s']:.0f} agent states/s over {r['steps']} steps in {r['seconds']:.1f} s; "
          f"expert lane changes/min: {r['lane_changes_per_min']['left']:.2f} left, "
          f"{r['lane_changes_per_min']['right']:.2f} right")


if __name__ == "__main__":
    main()
