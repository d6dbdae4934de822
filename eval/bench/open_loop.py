"""Benchmark (``drivebet bench open-loop``): open-loop metric throughput and end-to-end evaluation time.

Metric throughput runs the evaluator's own per-batch code (``ground_truth_records`` +
``plan_records`` + ``aggregate``) on synthetic highway batches: N samples, A agents in four
lanes around the ego, T waypoints, K sampled plans, a four-lane straight road per scene.
Each metric family is timed alone (every collision rule of ``MODES`` on its own), then
everything together with each collision rule, then with all of them (what eval open-loop runs).
With ``--data`` it also times ``evaluate_open_loop`` on a samples split, planner calls included.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivebet.cliargs import add_set_argument
from drivebet.config import default_config_path, load_config
from drivebet.road import RoadGeometry
from drivebet.scenelog import Lane, Road
from eval.metrics import ade_fde, average_up_to, displacement, endpoint_diversity, l2_at_t
from eval.open_loop import EvalConfig, build_planners, evaluate_open_loop
from eval.open_loop_scores import MODES, SampleSpec, aggregate, ground_truth_records, plan_records
from eval.planner_spec import parse_planner_specs, spec_help

LANE_WIDTH = 3.5
N_LANES = 4


def synthetic_batch(n: int, agents: int, waypoints: int, k: int, seed: int,
                    dt: float = 0.5) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray]:
    """A highway-like evaluation batch: (arrays as in a samples split, greedy (N, T, 3), sampled (N, K, T, 3), codes).

    The ego drives at 20-35 m/s in one of four 3.5 m lanes, agents are spread over x in
    [-60, 220] m in all lanes at their own constant speeds (so some come close), plans are the
    ground truth plus noise growing with the horizon.
    """
    rng = np.random.default_rng(seed)
    t = dt * np.arange(1, waypoints + 1)
    speed = rng.uniform(20.0, 35.0, n)
    lane = rng.integers(0, N_LANES, n)
    drift = rng.normal(0.0, 0.3, n)                                   # m/s lateral
    target = np.zeros((n, waypoints, 3), np.float32)
    target[..., 0] = speed[:, None] * t
    target[..., 1] = drift[:, None] * t
    target[..., 2] = np.arctan2(drift, speed)[:, None]
    rel_lane = rng.integers(0, N_LANES, (n, agents)) - lane[:, None]
    x0 = rng.uniform(-60.0, 220.0, (n, agents))
    v = rng.uniform(18.0, 36.0, (n, agents))
    boxes = np.zeros((n, agents, waypoints, 5), np.float32)
    boxes[..., 0] = x0[..., None] + v[..., None] * t
    boxes[..., 1] = (rel_lane * LANE_WIDTH)[..., None] + rng.normal(0.0, 0.2, (n, agents, 1))
    truck = rng.random((n, agents)) < 0.15
    boxes[..., 3] = np.where(truck, 12.0, 4.5)[..., None]
    boxes[..., 4] = np.where(truck, 2.5, 1.9)[..., None]
    ego_state = np.zeros((n, 3), np.float32)
    ego_state[:, 0], ego_state[:, 1], ego_state[:, 2] = speed, 4.5, 1.9
    pose = np.stack([rng.uniform(100.0, 4000.0, n), lane * LANE_WIDTH, np.zeros(n)], axis=1)
    arrays = {
        "ego_state": ego_state, "target": target, "target_mask": rng.random((n, waypoints)) > 0.02,
        "gt_boxes": boxes, "gt_boxes_mask": rng.random((n, agents, waypoints)) > 0.1,
        "anchor_pose": pose, "scene_index": rng.integers(0, 4, n).astype(np.int32),
    }
    noise = np.cumsum(rng.normal(0.0, 0.4, (n, k + 1, waypoints, 3)), axis=2).astype(np.float32)
    noise[..., 2] *= 0.01
    plans = target[:, None] + noise
    codes = rng.integers(0, 16, (n, k, 2))
    return arrays, plans[:, 0], plans[:, 1:], codes


def straight_roads(n_scenes: int = 4, length: float = 5000.0) -> dict[int, RoadGeometry]:
    """Scene index -> a four-lane straight road along +x (lane i centred at y = i * 3.5 m)."""
    road = Road(lanes=[Lane(i, np.array([[-200.0, i * LANE_WIDTH], [length, i * LANE_WIDTH]]), LANE_WIDTH)
                       for i in range(N_LANES)])
    geom = RoadGeometry(road)
    return {i: geom for i in range(n_scenes)}


def _timed(fn: Callable[[], Any]) -> float:
    start = time.perf_counter()
    fn()
    return time.perf_counter() - start


def metric_throughput(n: int, agents: int, k: int, cfg: EvalConfig, seed: int = 0) -> list[tuple[str, float]]:
    """(what, seconds) for N synthetic samples processed in cfg.batch_size batches."""
    waypoints = round(max(cfg.horizons_s) / cfg.waypoint_dt)
    spec = SampleSpec(num_waypoints=waypoints, dt=cfg.waypoint_dt,
                      horizon_index=[round(h / cfg.waypoint_dt) - 1 for h in cfg.horizons_s],
                      speed_column=0, size_columns=(1, 2))
    arrays, greedy, sampled, codes = synthetic_batch(n, agents, waypoints, k, seed, cfg.waypoint_dt)
    roads = straight_roads()
    bs = cfg.batch_size
    batches = [({key: v[i:i + bs] for key, v in arrays.items()}, greedy[i:i + bs], sampled[i:i + bs], codes[i:i + bs])
               for i in range(0, n, bs)]

    def each(fn: Callable[..., Any]) -> Callable[[], None]:
        return lambda: [fn(*b) for b in batches]

    def everything(modes: tuple[str, ...]) -> Callable[[], None]:
        def go() -> None:
            gt, rec = [], []
            for b, g, s, c in batches:
                gt.append(ground_truth_records(b, spec, cfg, roads, modes))
                rec.append(plan_records(g, s, c, b, spec, cfg, roads, modes))
            cat = lambda parts: {key: np.concatenate([p[key] for p in parts]) for key in parts[0]}  # noqa: E731
            aggregate(cat(rec), cat(gt), spec, cfg)
        return go

    def l2(b, g, s, c):
        average_up_to(l2_at_t(displacement(g, b["target"]), b["target_mask"]))

    def multimodal(b, g, s, c):
        ade, fde = ade_fde(s, b["target"], b["target_mask"])
        ade.min(axis=1), fde.min(axis=1), endpoint_diversity(s)

    def collision(mode: str) -> Callable[..., None]:
        def go(b, g, s, c):
            ground_truth_records(b, spec, cfg, None, (mode,))
            plan_records(g, s, None, b, spec, cfg, None, (mode,))
        return go

    def offroad(b, g, s, c):
        ground_truth_records(b, spec, cfg, roads, ())
        plan_records(g, s, None, b, spec, cfg, roads, ())

    everything(MODES)()   # warm-up: first-touch memory, shapely preparation
    return [
        ("L2, both conventions", _timed(each(l2))),
        (f"multimodal (K = {k})", _timed(each(multimodal))),
        *[(f"collision {mode} (plan + GT exclusion)", _timed(each(collision(mode)))) for mode in MODES],
        ("off-road (plan + GT)", _timed(each(offroad))),
        *[(f"all metrics, collision {mode}", _timed(everything((mode,)))) for mode in MODES],
        ("all metrics, every rule (what eval open-loop runs)", _timed(everything(MODES))),
    ]


class _TimedPlanner:
    """Wraps a planner and adds up the seconds spent in ``plan``."""

    def __init__(self, planner: Any):
        self.planner = planner
        self.name = getattr(planner, "name", "?")
        self.seconds = 0.0

    def plan(self, *args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = self.planner.plan(*args, **kwargs)
        self.seconds += time.perf_counter() - start
        return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=int, default=20000, help="synthetic samples for the metric throughput (default 20000)")
    parser.add_argument("--agents", type=int, default=32, help="ground-truth agents per sample (default 32)")
    parser.add_argument("--samples", type=int, default=6, help="K sampled plans per sample (default 6)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic batch")
    parser.add_argument("--config", default=str(default_config_path("eval.yaml")),
                        help="evaluation config YAML (batch size, grid, horizons); default configs/eval.yaml")
    add_set_argument(parser, "batch_size=256")
    parser.add_argument("--data", help="samples folder: also time a full open-loop evaluation of --split")
    parser.add_argument("--split", default="test", help="split for the end-to-end timing (default test)")
    parser.add_argument("--limit", type=int, help="end-to-end: only the first N samples")
    parser.add_argument("--planner", action="append", metavar="SPEC",
                        help="end-to-end: the planners, as for eval open-loop (default cv): " + spec_help())


def run(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, EvalConfig, list(args.overrides) + [f"num_samples={args.samples}"])
    print(f"metric throughput: {args.n} synthetic samples, {args.agents} agents, "
          f"{round(max(cfg.horizons_s) / cfg.waypoint_dt)} waypoints, K = {args.samples}, batches of {cfg.batch_size}")
    print(f"  {'metric':<52} {'seconds':>8} {'samples/s':>11}")
    for what, sec in metric_throughput(args.n, args.agents, args.samples, cfg, args.seed):
        print(f"  {what:<52} {sec:8.3f} {args.n / sec:11,.0f}")
    if args.data:
        specs = parse_planner_specs(args.planner or ["cv"])
        planners = {label: _TimedPlanner(p) for label, p in build_planners(specs, args.data, args.split, cfg).items()}
        start = time.perf_counter()
        result = evaluate_open_loop(planners, args.data, args.split, cfg, limit=args.limit)
        total = time.perf_counter() - start
        n = result.metrics["n_samples"]
        in_plan = sum(p.seconds for p in planners.values())
        print(f"end-to-end: {args.data} split {args.split}, {n} samples, planners {', '.join(planners)}")
        print(f"  total {total:.2f} s ({n / total:,.0f} samples/s); planner calls {in_plan:.2f} s, "
              f"loading + metrics {total - in_plan:.2f} s")
        for name, p in planners.items():
            print(f"  {name}: {p.seconds:.2f} s in plan() (greedy + {cfg.num_samples} samples)")
    return 0
