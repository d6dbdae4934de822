"""``drivebet bench model``: training samples/s per stage, planning latency and throughput.

Trains the given config briefly (on --data, or on synthetic highway-like samples when none
is given), projects the full config's training time from the measured rate, then times
``Planner.plan`` at batch 1 (greedy, and S sampled plans) and at batch 256, on ``--device``
(a GPU machine: ``--device cuda``; the first line names the card).
"""

from __future__ import annotations

import argparse
import copy
import multiprocessing
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivebet.cliargs import add_set_argument
from drivebet.config import default_config_path, load_config
from drivebet.cpu import cores_busy_elsewhere, usable_cores
from drivebet.model import kernels
from drivebet.model.registry import stage1_steps
from drivebet.planner import Planner
from drivebet.sample_writer import write_samples
from drivebet.samples import OBS_KEYS, load_samples
from drivebet.train import threads_text, train
from drivebet.train_config import RunConfig

EGO_FEATURES = ("speed", "accel_long", "yaw_rate", "lane_offset", "lane_index", "num_lanes",
                "dist_left_edge", "dist_right_edge", "length", "width")
OBJECT_FEATURES = ("rel_x", "rel_y", "rel_vx", "rel_vy", "cos_rel_yaw", "sin_rel_yaw", "length", "width",
                   "is_truck", "distance")
LANE_WIDTH = 4.0
MODES = ("keep", "left", "right")


def synthetic_split(n: int, rng: np.random.Generator, modes: tuple[str, ...] = MODES,
                    objects: int = 16, ambiguous: bool = False) -> dict[str, np.ndarray]:
    """``n`` highway-like samples in the samples format (ego frame, 4 history steps, 12 waypoints).

    The ego keeps its lane or changes one lane left/right over 5 s (``modes`` lists the allowed
    manoeuvres, chosen uniformly where the road allows). ``ambiguous``: every sample has the
    same state (middle lane, 25 m/s, no objects), so the manoeuvre cannot be read from the input.
    """
    t_fut = 0.5 * np.arange(1, 13)                                            # (T,) s
    t_hist = np.array([-2.0, -1.5, -1.0, -0.5])                               # (H,) s
    lanes = np.full(n, 3)
    if ambiguous:
        lane, v, a = np.ones(n, int), np.full(n, 25.0), np.zeros(n)
    else:
        lane, v, a = rng.integers(0, 3, n), rng.uniform(18.0, 32.0, n), rng.uniform(-1.0, 1.0, n)
    allowed = np.stack([np.full(n, "keep" in modes), ("left" in modes) & (lane < lanes - 1),
                        ("right" in modes) & (lane > 0)], axis=1)             # (B, 3)
    scores = rng.random((n, 3)) * allowed
    mode = np.where(allowed.any(1), scores.argmax(1), 0)                      # 0 keep, 1 left, 2 right
    side = np.array([0.0, 1.0, -1.0])[mode] * LANE_WIDTH                      # (B,) m, left positive
    s = np.clip(t_fut / 5.0, 0.0, 1.0)
    x = v[:, None] * t_fut + 0.5 * a[:, None] * t_fut ** 2                    # (B, T)
    y = side[:, None] * (3 * s ** 2 - 2 * s ** 3)                             # smoothstep lane change
    dx = v[:, None] + a[:, None] * t_fut
    dy = side[:, None] * (6 * s - 6 * s ** 2) / 5.0
    target = np.stack([x, y, np.arctan2(dy, dx)], axis=-1) + rng.normal(0.0, 0.05, (n, 12, 3))
    target_mask = np.ones((n, 12), bool)
    cut = rng.random(n) < 0.05                                                # a few anchors near a scene's end
    target_mask[cut] = np.arange(12)[None] < rng.integers(4, 12, cut.sum())[:, None]

    hist = np.stack([v[:, None] * t_hist, np.zeros((n, 4)), np.zeros((n, 4)),
                     v[:, None] - a[:, None] * t_hist], axis=-1)              # (B, H, 4)
    offset = np.zeros(n) if ambiguous else rng.normal(0.0, 0.3, n)
    ego_state = np.stack([v, a, np.zeros(n), offset, lane, lanes, (lanes - 1 - lane + 0.5) * LANE_WIDTH - offset,
                          (lane + 0.5) * LANE_WIDTH + offset, np.full(n, 5.0), np.full(n, 2.0)], axis=1)

    count = np.zeros(n, int) if ambiguous else rng.integers(0, objects + 1, n)
    rel_x = rng.uniform(-60.0, 100.0, (n, objects))
    rel_y = (rng.integers(0, 3, (n, objects)) - lane[:, None]) * LANE_WIDTH - offset[:, None]
    dist = np.hypot(rel_x, rel_y)
    present = np.arange(objects)[None] < count[:, None]
    order = np.argsort(np.where(present, dist, np.inf), axis=1)               # nearest first, empty slots last
    truck = rng.random((n, objects)) < 0.2
    objs = np.stack([rel_x, rel_y, rng.normal(0.0, 3.0, (n, objects)), np.zeros((n, objects)),
                     np.ones((n, objects)), np.zeros((n, objects)), np.where(truck, 12.0, 5.0),
                     np.where(truck, 2.5, 2.0), truck.astype(float), dist], axis=-1)
    objs = np.take_along_axis(objs, order[..., None], axis=1) * present[..., None]
    return {
        "ego_history": hist.astype(np.float32), "ego_history_mask": np.ones((n, 4), bool),
        "ego_state": ego_state.astype(np.float32), "objects": objs.astype(np.float32),
        "objects_mask": present, "command": mode.astype(np.int64),
        "target": target.astype(np.float32), "target_mask": target_mask,
        "gt_boxes": np.zeros((n, 2, 12, 5), np.float32), "gt_boxes_mask": np.zeros((n, 2, 12), bool),
        "scene_index": np.zeros(n, np.int32), "ego_id": np.arange(n, dtype=np.int32),
        "anchor_t": 0.5 * np.arange(n, dtype=np.float64), "anchor_pose": np.zeros((n, 3)),
    }


def synthetic_samples(out: str | Path, n_train: int, n_val: int, seed: int = 0, **kwargs: Any) -> Path:
    """Write a synthetic samples folder (train / val / test) with train-split statistics; see
    ``synthetic_split`` for the content and ``kwargs``."""
    rng = np.random.default_rng(seed)
    splits = {"train": synthetic_split(n_train, rng, **kwargs), "val": synthetic_split(n_val, rng, **kwargs),
              "test": synthetic_split(n_val, rng, **kwargs)}
    tr = splits["train"]
    objs = tr["objects"][tr["objects_mask"]]
    if len(objs) == 0:
        objs = np.zeros((1, tr["objects"].shape[-1]), np.float32)

    def stat(a: np.ndarray, axis: Any) -> dict[str, list]:
        return {"mean": a.mean(axis).tolist(), "std": np.maximum(a.std(axis), 1e-3).tolist()}

    names = {"ego_history": ("x", "y", "yaw", "speed"), "ego_state": EGO_FEATURES, "objects": OBJECT_FEATURES}
    manifest = {
        "features": {k: [{"name": c, "unit": ""} for c in cols] for k, cols in names.items()},
        "config": {"observation": {"future_hz": 2.0, "future_s": 6.0, "history_hz": 2.0, "history_s": 2.0}},
        "scenes": [{"scene_id": "synthetic", "source": "synthetic", "log_dir": ""}],
        "stats": {"ego_history": stat(tr["ego_history"].reshape(-1, 4), 0), "ego_state": stat(tr["ego_state"], 0),
                  "objects": stat(objs, 0), "target": stat(tr["target"], 0)},
    }
    return write_samples(out, splits, manifest)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=str(default_config_path("vqbet.yaml")),
                        help="run config to benchmark (default: configs/vqbet.yaml)")
    parser.add_argument("--data", default=None,
                        help="samples folder to train on (default: 20,000 synthetic samples)")
    parser.add_argument("--train-steps", type=int, default=30, help="steps timed per training stage")
    parser.add_argument("--samples", type=int, default=6, help="S for the sampled-plan latency")
    parser.add_argument("--repeats", type=int, default=200, help="timed plan calls at batch 1")
    parser.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None,
                        help="where to train and plan (default: the config's train.device, auto = cuda when torch "
                             "sees a GPU)")
    parser.add_argument("--contention", action="store_true",
                        help="instead: stage-2 ms/step quiet (1 thread, the config's threads), with a busy "
                             "process on one core (the config's threads, 2 threads pinned) and with one busy 30 %% "
                             "of the time (the config's threads, 1 thread pinned)")
    parser.add_argument("--kernels", action="store_true",
                        help="instead: stage-2 ms/step with the C kernels added one at a time (none, then each "
                             "more), alternating in one process for --rounds rounds")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of --kernels (default 2)")
    add_set_argument(parser, "encoder.objects=tokens")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"train.device={args.device}"] if args.device else [])
    cfg = load_config(args.config, RunConfig, overrides)
    if args.contention:
        lines = contention_benchmark(cfg, args.data, args.train_steps)
    elif args.kernels:
        lines = kernels_benchmark(cfg, args.data, args.train_steps, args.rounds)
    else:
        lines = benchmark(cfg, args.data, args.train_steps, args.samples, args.repeats)
    for line in lines:
        print(line)
    return 0


def _spin(seconds: float, duty: float = 1.0, period: float = 0.1) -> None:
    """A busy process: pure-Python work on one core, like a second job, for ``duty`` of every
    ``period`` seconds (a browser tab: a load that comes and goes)."""
    end = time.perf_counter() + seconds
    x = 0
    while time.perf_counter() < end:
        burst = time.perf_counter() + duty * period
        while time.perf_counter() < burst:
            x += 1
        if duty < 1.0:
            time.sleep((1.0 - duty) * period)


def timing_config(cfg: RunConfig, stage1_steps: int, steps: int, threads: int | str | None = None) -> RunConfig:
    """A copy of ``cfg`` that trains ``stage1_steps`` + ``steps`` steps with no validation, checkpoint
    or progress bar (they would be timed too); ``threads`` replaces ``train.threads`` when given."""
    c = copy.deepcopy(cfg)
    c.train.rvq_steps, c.train.steps = stage1_steps, steps
    c.train.val_every, c.train.checkpoint_every, c.train.progress = 10 ** 9, 10 ** 9, False
    if threads is not None:
        c.train.threads = threads
    return c


def _stage2_ms(cfg: RunConfig, data: str, steps: int, tmp: Path, threads: int | str) -> tuple[float, str]:
    """Train ``steps`` steps per stage with ``train.threads = threads``; stage-2 ms/step and the
    thread counts the run used (``drivebet.train.threads_text``)."""
    run_dir = Path(tempfile.mkdtemp(prefix="run-", dir=tmp))
    summary = train(timing_config(cfg, min(cfg.train.rvq_steps, 5), steps, threads), data, run_dir)
    return summary["stage_seconds"][2] / steps * 1e3, threads_text(summary)


def contention_benchmark(cfg: RunConfig, data: str | None, steps: int) -> list[str]:
    """Stage-2 ms/step of ``cfg`` quiet, next to one busy process and next to one busy 30 % of the
    time, in one process and run."""
    ctx = multiprocessing.get_context("spawn")
    lines = [f"model {cfg.model}, batch {cfg.train.batch_size}, {usable_cores()} cores, train.threads: "
             f"{cfg.train.threads}, {steps} stage-2 steps per figure; other load before: "
             f"{cores_busy_elsewhere(1.0):.2f} cores"]
    with tempfile.TemporaryDirectory(prefix="drivebet-bench-") as tmp:
        if data is None:
            data = str(synthetic_samples(Path(tmp) / "samples", 20000, 512))
        quiet1, _ = _stage2_ms(cfg, data, steps, Path(tmp), 1)
        quiet, quiet_threads = _stage2_ms(cfg, data, steps, Path(tmp), cfg.train.threads)
        figures = {}
        # the light load gets at least 250 steps: time for auto's load readings and a 1-thread trial
        light_steps = max(steps, 250)
        for label, threads, duty in (("config", cfg.train.threads, 1.0), ("2 threads pinned", 2, 1.0),
                                     ("light", cfg.train.threads, 0.3), ("light, 1 thread", 1, 0.3)):
            busy = ctx.Process(target=_spin, args=(3600.0, duty), daemon=True)
            busy.start()
            try:
                time.sleep(0.5)
                figures[label] = _stage2_ms(cfg, data, light_steps if duty < 1.0 else steps, Path(tmp), threads)
            finally:
                busy.terminate()
                busy.join()
    lines.append(f"quiet, 1 thread: {quiet1:.1f} ms/step")
    lines.append(f"quiet, train.threads={cfg.train.threads} ({quiet_threads} threads): {quiet:.1f} ms/step")
    ms, used = figures["config"]
    lines.append(f"one busy process, train.threads={cfg.train.threads} ({used} threads): {ms:.1f} ms/step "
                 f"= {ms / quiet1:.2f}x the quiet 1-thread figure (target <= 1.5x)")
    ms2, _ = figures["2 threads pinned"]
    lines.append(f"one busy process, 2 threads pinned: {ms2:.1f} ms/step = {ms2 / quiet1:.2f}x the quiet 1-thread figure")
    (light, light_used), (light1, _) = figures["light"], figures["light, 1 thread"]
    lines.append(f"one process busy 30 % of each 100 ms ({light_steps} steps), train.threads={cfg.train.threads} "
                 f"({light_used} threads): {light:.1f} ms/step; 1 thread pinned: {light1:.1f} ms/step")
    return lines


def kernels_benchmark(cfg: RunConfig, data: str | None, steps: int, rounds: int) -> list[str]:
    """Stage-2 ms/step of ``cfg`` with no C kernel, then with each kernel added in turn (see
    ``drivebet.model.kernels``), the variants alternating in one process; median of ``rounds``."""
    with kernels.only(kernels.names()):           # opt-in elsewhere: this benchmark times every one that builds
        built = [n for n in kernels.names() if kernels.library(n) is not None]
        described = kernels.describe()
    lines = [f"model {cfg.model}, batch {cfg.train.batch_size}, train.threads: {cfg.train.threads}, {steps} stage-2 "
             f"steps per figure, {rounds} rounds; {described}"]
    variants = [built[:i] for i in range(len(built) + 1)]
    figures: dict[int, list[float]] = {i: [] for i in range(len(variants))}
    with tempfile.TemporaryDirectory(prefix="drivebet-bench-") as tmp:
        if data is None:
            data = str(synthetic_samples(Path(tmp) / "samples", 20000, 512))
        for _ in range(rounds):
            for i, names in enumerate(variants):
                with kernels.only(names):
                    figures[i].append(_stage2_ms(cfg, data, steps, Path(tmp), cfg.train.threads)[0])
    base = float(np.median(figures[0]))
    for i, names in enumerate(variants):
        ms = float(np.median(figures[i]))
        label = "torch ops only" if not names else "+ " + names[-1]
        runs = ", ".join(f"{v:.1f}" for v in figures[i])
        lines.append(f"{label:16s} {ms:6.1f} ms/step ({runs}) = {base / ms:.2f}x the torch ops' speed")
    return lines


def benchmark(cfg: RunConfig, data: str | None, train_steps: int, num_samples: int, repeats: int) -> list[str]:
    """Run the benchmark; returns the printed lines (figures with units)."""
    full_stage1 = stage1_steps(cfg)
    full_stage2 = cfg.train.steps
    with tempfile.TemporaryDirectory(prefix="drivebet-bench-") as tmp:
        if data is None:
            data = str(synthetic_samples(Path(tmp) / "samples", 20000, 512))
        summary = train(timing_config(cfg, train_steps, train_steps), data, Path(tmp) / "run")
        torch.set_num_threads(summary["threads"])
        planner = Planner.load(Path(tmp) / "run", device=summary["device"])
        obs = load_samples(data, "val", limit=256, keys=OBS_KEYS)
    bs = cfg.train.batch_size
    device = planner.device
    where = torch.cuda.get_device_name(device) if device.type == "cuda" else f"{usable_cores()} CPU cores"
    lines = [f"model {cfg.model}, {sum(p.numel() for p in planner.model.parameters()):,} parameters, "
             f"batch {bs}, {summary['threads']} threads (train.threads: {cfg.train.threads}), "
             f"stage-2 precision {summary['precision']}, device {device} ({where}); {kernels.describe()}"]
    projected = 0.0
    for stage, seconds in summary["stage_seconds"].items():
        rate = train_steps * bs / seconds
        full = full_stage1 if stage == 1 else full_stage2
        projected += full * bs / rate
        cpu = summary["stage_cpu_seconds"][stage] / train_steps * 1e3
        lines.append(f"training stage {stage}: {rate:,.0f} samples/s ({seconds / train_steps * 1e3:.1f} ms/step; "
                     f"CPU {cpu:.1f} ms/step, all threads: the figure other jobs on the cores change least)")
    lines.append(f"projected training time of the config ({full_stage1} + {full_stage2} steps): "
                 f"{projected / 60:.1f} min (excluding validation)")
    one = {k: v[:1] for k, v in obs.items()}
    for label, kwargs in (("greedy", {"greedy": True}), (f"S={num_samples} sampled", {"num_samples": num_samples})):
        planner.plan(one, **kwargs)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            planner.plan(one, seed=0, **kwargs)
            times.append(time.perf_counter() - t0)
        lines.append(f"plan latency batch 1 ({label}): median {np.median(times) * 1e3:.2f} ms, "
                     f"p90 {np.percentile(times, 90) * 1e3:.2f} ms (target <= 5 ms)")
    b = obs["ego_state"].shape[0]
    planner.plan(obs, greedy=True)
    times = []
    for _ in range(10):
        t0 = time.perf_counter()
        planner.plan(obs, greedy=True)
        times.append(time.perf_counter() - t0)
    lines.append(f"plan latency batch {b} (greedy): median {np.median(times) * 1e3:.2f} ms; throughput "
                 f"{len(times) * b / sum(times):,.0f} samples/s")
    return lines
