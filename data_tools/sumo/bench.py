"""Benchmark of the SUMO recorder: vehicle states recorded per second in one process.

``bench_sumo(seconds)`` records scenes 0, 1, 2, ... of seed 0 with the default config, each in
a fresh spawned process as ``record-sumo`` does, until ``seconds`` of wall-clock time are
spent (at least one scene). It reports the recording throughput (states per wall-clock
second of the libsumo recording loop, SUMO's own stepping included, warm-up excluded; and
with the conversion to the scene-log table added), the time to generate a whole scene and
the lane changes per scene.
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from data_tools.sumo.config import SumoConfig
from data_tools.sumo.recorder import SceneSpec, record_scene, scene_id, scene_seed
from drivebet.config import default_config_path, load_config


def _bench_scene(config_path: str, index: int) -> dict[str, float]:
    cfg = load_config(config_path, SumoConfig)
    spec = SceneSpec(scene_id(0, index), scene_seed(0, index), cfg, index=index)
    with tempfile.TemporaryDirectory(prefix="drivebet-bench-sumo-") as tmp:
        rec = record_scene(spec, tmp)
    extra = rec.meta.extra
    return {**rec.timing, "lanes": float(rec.meta.generator["network"]["lanes"]),
            "vehicles": float(extra["vehicles"]),
            "lane_changes": float(extra["lane_changes_left"] + extra["lane_changes_right"])}


def bench_sumo(seconds: float = 10.0, config: str | Path | None = None, verbose: bool = True) -> dict[str, float]:
    """Record default-config scenes for about ``seconds`` of wall-clock time; return and print figures.

    Keys: ``scenes``; ``states`` (vehicle states recorded, all scenes); ``states_per_s`` (per
    second of the libsumo recording loop, one process); ``states_per_cpu_s`` (per CPU second of
    that loop: what an unloaded core gives on a shared machine); ``states_per_s_with_convert`` (loop +
    conversion); ``scene_s`` (mean wall-clock seconds per scene, process start included);
    ``build_s`` (mean network XML + netconvert + routes); ``lane_changes_per_scene``;
    ``vehicles_per_scene``; ``recorded_s_per_scene`` (simulated seconds recorded).
    """
    path = str(config or default_config_path("sumo.yaml"))
    cfg = load_config(path, SumoConfig)
    runs, walls = [], []
    start = time.perf_counter()
    # a fresh process per scene: libsumo holds one simulation per process
    with ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"), max_tasks_per_child=1) as pool:
        while not runs or time.perf_counter() - start < seconds:
            t0 = time.perf_counter()
            runs.append(pool.submit(_bench_scene, path, len(runs)).result())
            walls.append(time.perf_counter() - t0)
    states = sum(r["states"] for r in runs)
    loop = sum(r["record_loop_s"] for r in runs)
    loop_cpu = sum(r["record_loop_cpu_s"] for r in runs)
    convert = sum(r["convert_s"] for r in runs)
    out = {"scenes": float(len(runs)), "states": states, "states_per_s": states / loop,
           "states_per_cpu_s": states / loop_cpu,
           "states_per_s_with_convert": states / (loop + convert), "scene_s": float(np.mean(walls)),
           "build_s": float(np.mean([r["build_s"] for r in runs])),
           "lane_changes_per_scene": float(np.mean([r["lane_changes"] for r in runs])),
           "vehicles_per_scene": float(np.mean([r["vehicles"] for r in runs])),
           "recorded_s_per_scene": cfg.recording.duration_s}
    if verbose:
        lanes = ", ".join(str(int(r["lanes"])) for r in runs)
        print(f"SUMO: {len(runs)} scenes ({lanes} lanes), "
              f"{states:.0f} vehicle states, {out['recorded_s_per_scene']:g} s recorded per scene")
        print(f"SUMO: {out['states_per_s']:,.0f} states/s per process (libsumo loop; "
              f"{out['states_per_cpu_s']:,.0f} per CPU s), {out['states_per_s_with_convert']:,.0f} with conversion")
        print(f"SUMO: {out['scene_s']:.2f} s per scene (network + traffic {out['build_s']:.2f} s), "
              f"{out['lane_changes_per_scene']:.0f} lane changes and {out['vehicles_per_scene']:.0f} vehicles per scene")
    return out


if __name__ == "__main__":
    bench_sumo()
