"""``drivebet bench data``: data pipeline throughput.

Prints samples built per second by the sample builder (on a synthetic random-traffic
scene log written to a temporary folder, or on ``--logs``), and the recorders' figures
from ``data_tools.sumo.bench.bench_sumo`` (SUMO vehicle states/s) and
``data_tools.highway.bench.bench_highway`` (highway-env simulation steps/s) when those
modules are installed.
"""

from __future__ import annotations

import argparse
import importlib
import tempfile
import time
from pathlib import Path
from typing import Any

from data_tools.build.config import BuildConfig
from data_tools.build.pipeline import build_samples
from data_tools.build.sample import scene_batches
from data_tools.synthetic import random_scene, write_log
from drivebet.config import default_config_path, load_config
from drivebet.scenelog import read_scene_agents, read_scenes_index

TARGET_SAMPLES_PER_S = 20_000


def bench_build(cfg: BuildConfig, log_dirs: list[Path], seconds: float, out: Path) -> dict[str, float]:
    """Sample-builder throughput: in memory (scene tables already read; repeated for ``seconds``)
    and end to end (``build_samples``: read Parquet, build, write the samples folder, once).

    Rates per wall-clock second and per CPU second of this process (the build is
    single-threaded, so the CPU figure is what an unloaded core gives on a shared machine), and
    the bytes of the samples folder per sample.
    """
    tables = [(meta, read_scene_agents(d, meta.scene_id), str(d)) for d in log_dirs for meta in read_scenes_index(d)]
    n = 0
    start, cpu = time.perf_counter(), time.process_time()
    while True:
        for i, (meta, df, where) in enumerate(tables):
            n += sum(len(b["command"]) for b in scene_batches(meta, df, i, cfg, where)[2])
        elapsed = time.perf_counter() - start
        if elapsed >= seconds:
            break
    cpu = time.process_time() - cpu
    start, cpu2 = time.perf_counter(), time.process_time()
    manifest = build_samples(log_dirs, out, cfg, progress=False)
    end_to_end, cpu2 = time.perf_counter() - start, time.process_time() - cpu2
    total = sum(s["n"] for s in manifest["splits"].values())
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    return {"samples": float(total), "in_memory": n / elapsed, "in_memory_cpu": n / cpu,
            "end_to_end": total / end_to_end, "end_to_end_cpu": total / cpu2, "bytes_per_sample": size / max(total, 1)}


def _recorder_bench(module: str, function: str, seconds: float) -> tuple[str, Any]:
    """Call ``module.function(seconds)``; ('missing', reason) when the module is not there."""
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as e:
        return "missing", f"{module} not installed ({e.name} not found)"
    return "ok", getattr(mod, function)(seconds)


def _rows(name: str, status: str, result: Any) -> list[tuple[str, str]]:
    if status != "ok":
        return [(name, result)]
    if isinstance(result, dict):
        return [(f"{name}: {k}", f"{v:,.1f}" if isinstance(v, float) else str(v)) for k, v in result.items()]
    return [(name, f"{result:,.1f}" if isinstance(result, float) else str(result))]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", type=float, default=10.0, help="time budget of each measurement, s")
    parser.add_argument("--config", default=str(default_config_path("samples.yaml")),
                        help="build config YAML (default: configs/samples.yaml)")
    parser.add_argument("--logs", nargs="+", default=None, metavar="DIR",
                        help="scene-log folders to build from (default: a synthetic random-traffic log)")
    parser.add_argument("--scenes", type=int, default=4, help="synthetic scenes (without --logs)")
    parser.add_argument("--agents", type=int, default=60, help="agents per synthetic scene (without --logs)")
    parser.add_argument("--skip-recorders", action="store_true", help="only benchmark the sample builder")


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, BuildConfig)
    rows: list[tuple[str, str]] = []
    with tempfile.TemporaryDirectory(prefix="drivebet-bench-") as tmp:
        if args.logs:
            logs = [Path(d) for d in args.logs]
            source = ", ".join(args.logs)
        else:
            write_log(Path(tmp) / "logs", [random_scene(f"bench-{i:03d}", n_agents=args.agents, n_frames=1200, seed=i)
                                           for i in range(args.scenes)])
            logs = [Path(tmp) / "logs"]
            source = f"synthetic: {args.scenes} scenes x {args.agents} agents x 120 s"
        b = bench_build(cfg, logs, args.seconds, Path(tmp) / "samples")
    rows += [("build: log", source), ("build: samples per pass", f"{b['samples']:,.0f}"),
             ("build: samples/s in memory", f"{b['in_memory']:,.0f} per wall s, {b['in_memory_cpu']:,.0f} per CPU s"
              f"  (target >= {TARGET_SAMPLES_PER_S:,})"),
             ("build: samples/s end to end (read+write)",
              f"{b['end_to_end']:,.0f} per wall s, {b['end_to_end_cpu']:,.0f} per CPU s"),
             ("build: bytes written per sample", f"{b['bytes_per_sample']:,.0f}")]
    if not args.skip_recorders:
        rows += _rows("sumo", *_recorder_bench("data_tools.sumo.bench", "bench_sumo", args.seconds))
        rows += _rows("highway-env", *_recorder_bench("data_tools.highway.bench", "bench_highway", args.seconds))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0
