"""Open-loop evaluation: plan on a samples split, score against the logged future (METRICS.md).

``evaluate_open_loop(planners, data, split, cfg)`` returns the metrics (and BEV examples);
``write_open_loop_report(out, result)`` writes ``metrics.json``, ``report.md`` and PNG plots
into one folder atomically. The CLI (``drivebet eval open-loop``) wires both.

Per sample the greedy plan is scored for L2 (both conventions), collision (every rule of
``MODES``: the ST-P3 grid rule, the centre-in-box grid rule, exact) and off-road; K sampled
plans for minADE_K / minFDE_K / miss rate / diversity (``eval.open_loop_scores``).
Figures about the ground-truth ego (its own collisions, which are excluded from the
count) are computed once per batch and shared by every planner.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from drivebet.cliargs import add_set_argument
from drivebet.config import default_config_path, load_config, require, to_dict
from drivebet.errors import ConfigError, DataError, DrivebetError
from drivebet.io import atomic_path, write_json, write_text
from drivebet.planner import planner_commands
from drivebet.samples import load_samples, observation_arrays, read_manifest
from eval.metrics import Grid, SceneRoads
from eval.open_loop_scores import (
    MODES,
    SampleSpec,
    aggregate,
    check_eval_samples,
    ground_truth_records,
    horizon_figures,
    mean_finite,
    plan_records,
    rate_pct,
)
from eval.planner_spec import PlannerSpec, add_runtime_argument, parse_planner_specs, spec_help
from eval.seeds import with_seed_figures

CONVENTIONS = {
    "at_t": "L2 at t (UniAD convention): mean over samples of the x, y error at the waypoint at t",
    "avg_up_to_t": "L2 averaged up to t (ST-P3 / VAD / AD-MLP convention): mean of the per-waypoint "
                   "figures over every waypoint up to t",
}
MODE_TEXT = {
    "stp3": "ST-P3 grid rule (as ST-P3's stp3/metrics.py evaluate_single_coll and its label rasteriser): the "
            "unrotated nuScenes-size ego box 0.5 m ahead of the origin as 0.5 m BEV cells, moved by truncating "
            "cell + waypoint / 0.5 (points off the grid clipped onto its border), against GT agent boxes with "
            "corners rounded to cells and filled inclusively (cv2.fillPoly)",
    "centre_in_box": "centre-in-box grid rule (idealised, not ST-P3's): a 0.5 m BEV cell belongs to a box when its "
                     "centre lies inside it, for the unrotated nuScenes-size ego box 0.5 m ahead of the waypoint "
                     "and for GT agent boxes alike",
    "exact": "exact (our default): oriented ego box of the ego's own size, heading from waypoint deltas, "
             "separating-axis test against oriented GT boxes",
}


@dataclass
class GridConfig:
    """Both grid collision rules (ST-P3's and centre-in-box, METRICS.md): BEV grid in the ego frame, unrotated ego box."""

    cell: float = 0.5                                   # m
    x_range: tuple[float, float] = (-60.0, 240.0)       # m, must cover 6 s at highway speed
    y_range: tuple[float, float] = (-30.0, 30.0)        # m
    ego_length: float = 4.084                           # m, nuScenes ego of the public code
    ego_width: float = 1.85                             # m
    offset: float = 0.5                                 # m, box centre ahead of the waypoint
    own_size: bool = False                              # True: the ego's own size instead of the nuScenes ego

    def __post_init__(self):
        require(self.cell > 0, "grid.cell", "must be > 0")
        require(self.x_range[1] > self.x_range[0], "grid.x_range", "must be (min, max) with min < max")
        require(self.y_range[1] > self.y_range[0], "grid.y_range", "must be (min, max) with min < max")
        require(self.ego_length > 0 and self.ego_width > 0, "grid.ego_length", "ego size must be > 0")

    @property
    def bev(self) -> Grid:
        return Grid(self.cell, *self.x_range, *self.y_range)


@dataclass
class ExactConfig:
    """Exact collision mode: heading from waypoint deltas, kept where a step is shorter than this."""

    min_step: float = 1.0                               # m

    def __post_init__(self):
        require(self.min_step >= 0, "exact.min_step", "must be >= 0")


@dataclass
class EvalConfig:
    """Open-loop evaluation settings (configs/eval.yaml)."""

    batch_size: int = 1024                  # samples per planner call
    num_samples: int = 6                    # K sampled plans per sample (multimodality)
    temperature: float = 1.0
    top_k: int | None = None
    seed: int = 0                           # sampled plans of the batch starting at sample i use seed + i
    waypoint_dt: float = 0.5                # s between waypoints (must match the samples)
    nuscenes_horizons_s: tuple[float, ...] = (1.0, 2.0, 3.0)
    extended_horizons_s: tuple[float, ...] = (4.0, 5.0, 6.0)
    miss_threshold: float = 2.0             # m, minFDE_K above this is a miss
    n_examples: int = 4                     # BEV example panels per planner
    # what a command-conditioned run (encoder.use_command) is told: "label", the samples' hindsight command (the
    # lane the ego is in 6 s later: the answer's lateral half); "free", plan as in the closed loop without a route
    # (runs without a command token plan the same either way)
    command: str = "label"
    grid: GridConfig = field(default_factory=GridConfig)
    exact: ExactConfig = field(default_factory=ExactConfig)

    def __post_init__(self):
        require(self.batch_size >= 1, "batch_size", "must be >= 1")
        require(self.num_samples >= 1, "num_samples", "must be >= 1")
        require(self.temperature > 0, "temperature", "must be > 0")
        require(self.top_k is None or self.top_k >= 1, "top_k", "must be >= 1 or null")
        require(self.waypoint_dt > 0, "waypoint_dt", "must be > 0")
        require(len(self.nuscenes_horizons_s) > 0, "nuscenes_horizons_s", "must not be empty")
        require(self.miss_threshold > 0, "miss_threshold", "must be > 0")
        require(self.n_examples >= 0, "n_examples", "must be >= 0")
        require(self.command in ("label", "free"), "command", f"must be 'label' or 'free', not {self.command!r}")

    @property
    def horizons_s(self) -> tuple[float, ...]:
        return tuple(self.nuscenes_horizons_s) + tuple(self.extended_horizons_s)


@dataclass
class OpenLoopResult:
    """Metrics (JSON-ready) and the BEV examples (per planner) of one evaluation."""

    metrics: dict[str, Any]
    examples: dict[str, list[dict[str, np.ndarray]]]


def _check_plan(plan: Any, name: str, n: int, s: int, t: int) -> None:
    traj = plan.trajectories
    if traj.shape != (n, s, t, 3):
        raise DrivebetError(f"planner {name!r} returned trajectories {list(traj.shape)}, expected {[n, s, t, 3]}")
    if not np.isfinite(traj).all():
        raise DrivebetError(f"planner {name!r} returned NaN/inf waypoints")
    if plan.codes is not None and plan.codes.shape[:2] != (n, s):
        raise DrivebetError(f"planner {name!r} returned codes {list(plan.codes.shape)}, expected [{n}, {s}, Nq]")


def example_indices(n: int, count: int, seed: int) -> np.ndarray:
    """Sorted indices of ``count`` BEV example samples, drawn with ``seed``."""
    return np.sort(np.random.default_rng(seed).choice(n, size=min(count, n), replace=False))


def evaluate_open_loop(planners: dict[str, Any], data: str | Path, split: str = "test", cfg: EvalConfig | None = None,
                       limit: int | None = None, progress: bool = True,
                       descriptions: dict[str, dict[str, Any]] | None = None) -> OpenLoopResult:
    """Score every planner on one samples split. ``planners``: name -> object with ``plan(...)``.

    ``descriptions``: optional name -> {"kind", "run"} recorded in the metrics.
    Raises DataError for a malformed or mismatched samples folder.
    """
    cfg = cfg or EvalConfig()
    if not planners:
        raise ConfigError("no planner to evaluate")
    manifest = read_manifest(data)
    arrays = load_samples(data, split, limit=limit, mmap=True)
    where = f"{data}/{split}"
    spec = check_eval_samples(arrays, manifest, where, cfg)
    n = len(arrays["target"])
    if n == 0:
        raise DataError(f"{where}: split has no samples")
    gt, records, examples = _score_batches(planners, arrays, spec, cfg, SceneRoads(manifest, data), progress)
    metrics = _metrics(str(data), split, n, planners, gt, records, spec, cfg, descriptions or {})
    metrics = _json_ready(metrics)
    return OpenLoopResult(metrics=with_seed_figures(metrics, metrics["planners"]), examples=examples)


def _score_batches(planners: dict[str, Any], arrays: dict[str, Any], spec: SampleSpec, cfg: EvalConfig,
                   roads: SceneRoads, progress: bool
                   ) -> tuple[dict[str, np.ndarray], dict[str, dict[str, np.ndarray]], dict[str, list[dict[str, Any]]]]:
    """Every planner on the split batch by batch: the GT records and per planner its records (``plan_records``,
    concatenated over the split) and BEV examples."""
    n = len(arrays["target"])
    picks = example_indices(n, cfg.n_examples, cfg.seed)
    gt_parts: list[dict[str, np.ndarray]] = []
    parts: dict[str, list[dict[str, np.ndarray]]] = {name: [] for name in planners}
    examples: dict[str, list[dict[str, Any]]] = {name: [] for name in planners}
    s, t = cfg.num_samples, spec.num_waypoints
    with tqdm(total=n * len(planners), unit="sample", desc="open-loop", disable=not progress) as bar:
        for start in range(0, n, cfg.batch_size):
            stop = min(start + cfg.batch_size, n)
            batch = {k: np.array(v[start:stop]) for k, v in arrays.items()}  # in memory, writable
            obs = observation_arrays(batch)
            gt_parts.append(ground_truth_records(batch, spec, cfg, roads))
            here = picks[(picks >= start) & (picks < stop)] - start
            for name, planner in planners.items():
                told = {"command": "free"} if cfg.command == "free" and planner_commands(planner) else {}
                greedy = planner.plan(obs, num_samples=1, greedy=True, **told)
                sampled = planner.plan(obs, num_samples=s, greedy=False, temperature=cfg.temperature,
                                       top_k=cfg.top_k, seed=cfg.seed + start, **told)
                _check_plan(greedy, name, stop - start, 1, t)
                _check_plan(sampled, name, stop - start, s, t)
                parts[name].append(plan_records(greedy.trajectories[:, 0], sampled.trajectories, sampled.codes,
                                                batch, spec, cfg, roads))
                examples[name].extend(_example(batch, i, start, greedy.trajectories[i, 0], sampled.trajectories[i], spec,
                                               roads) for i in here)
                bar.update(stop - start)
    gt = {k: np.concatenate([p[k] for p in gt_parts]) for k in gt_parts[0]}
    records = {name: {k: np.concatenate([p[k] for p in ps]) for k in ps[0]} for name, ps in parts.items()}
    return gt, records, examples


def _metrics(data: str, split: str, n: int, planners: dict[str, Any], gt: dict[str, np.ndarray],
             records: dict[str, dict[str, np.ndarray]], spec: SampleSpec, cfg: EvalConfig,
             desc: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """metrics.json's content: the split, the settings, the ground truth's own figures and every planner's."""
    valid = gt["valid"]
    metrics = {
        "data": data, "split": split, "n_samples": n, "n_valid_waypoints": int(valid.sum()),
        "waypoint_dt_s": spec.dt, "num_waypoints": spec.num_waypoints, "horizons_s": list(cfg.horizons_s),
        "conventions": CONVENTIONS, "collision_modes": MODE_TEXT, "config": to_dict(cfg),
        "ground_truth": {
            **{f"collision_{mode}_pct": horizon_figures(rate_pct(gt[f"gt_{mode}"], valid), spec, cfg)
               for mode in MODES},
            "offroad_pct": 100.0 * mean_finite(gt["gt_offroad"][valid]),
        },
        "planners": {},
    }
    for name in planners:
        about = desc.get(name, {"kind": getattr(planners[name], "name", name), "run": None})
        metrics["planners"][name] = {**about, **aggregate(records[name], gt, spec, cfg)}
    return metrics


def _example(batch: dict[str, np.ndarray], i: int, start: int, greedy: np.ndarray, sampled: np.ndarray,
             spec: SampleSpec, roads: SceneRoads) -> dict[str, Any]:
    return {"index": np.array(start + i), "target": batch["target"][i], "target_mask": batch["target_mask"][i],
            "gt_boxes": batch["gt_boxes"][i], "gt_boxes_mask": batch["gt_boxes_mask"][i],
            "ego_size": batch["ego_state"][i, list(spec.size_columns)], "greedy": greedy, "sampled": sampled,
            "road": roads[int(batch["scene_index"][i])].road, "anchor_pose": batch["anchor_pose"][i]}


def _json_ready(obj: Any) -> Any:
    """NaN (a figure with no valid sample) -> None, so metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    if isinstance(obj, float) and not np.isfinite(obj):
        return None
    return obj


def write_open_loop_report(out: str | Path, result: OpenLoopResult) -> Path:
    """Write ``metrics.json``, ``report.md`` and ``plots/*.png`` into folder ``out`` atomically."""
    from eval.plots import plot_bev_examples, plot_l2_vs_horizon
    from eval.report import render_report

    out = Path(out)
    with atomic_path(out) as tmp:
        (tmp / "plots").mkdir(parents=True)
        write_json(tmp / "metrics.json", result.metrics)
        plot_l2_vs_horizon(result.metrics, tmp / "plots" / "l2_vs_horizon.png")
        for name, examples in result.examples.items():
            if examples:
                plot_bev_examples(examples, name, tmp / "plots" / f"bev_{_slug(name)}.png")
        write_text(tmp / "report.md", render_report(result.metrics, plots=sorted(
            p.name for p in (tmp / "plots").glob("*.png"))))
    return out


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_" else "_" for c in name)


# ---------------------------------------------------------------- CLI


def build_planners(specs: list[PlannerSpec], data: str | Path, split: str, cfg: EvalConfig, device: str = "cpu",
                   runtime: str = "torch") -> dict[str, Any]:
    """label -> planner object of every spec, for the samples ``data/split`` (cv: the manifest's speed
    column, the split's waypoint count and ``cfg.waypoint_dt``)."""
    manifest = read_manifest(data)
    target = load_samples(data, split, keys=("target",), mmap=True)["target"]
    if target.ndim != 3:
        raise DataError(f"{data}/{split}: array 'target' has shape {list(target.shape)}, expected (B, T, 3)")
    return {s.label: s.build(device, runtime, manifest["features"], target.shape[1], cfg.waypoint_dt) for s in specs}


def descriptions(specs: list[PlannerSpec]) -> dict[str, dict[str, Any]]:
    """label -> {"kind", "run", "steps"}: what metrics.json records of each planner."""
    return {s.label: {"kind": s.kind, "run": s.run, "steps": s.steps} for s in specs}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, help="samples folder (drivebet data build output)")
    parser.add_argument("--split", default="test", help="split to evaluate (default: test)")
    parser.add_argument("--out", required=True, help="report folder to write (metrics.json, report.md, plots/)")
    parser.add_argument("--planner", action="append", required=True, metavar="SPEC", help=spec_help())
    parser.add_argument("--samples", type=int, help="K sampled plans per sample (overrides num_samples)")
    parser.add_argument("--limit", type=int, help="evaluate only the first N samples of the split")
    parser.add_argument("--config", default=str(default_config_path("eval.yaml")),
                        help="evaluation config YAML (default: configs/eval.yaml)")
    add_set_argument(parser, "batch_size=256")
    parser.add_argument("--device", choices=("cpu", "cuda", "auto"), default="cpu",
                        help="where the learned planners run (auto: cuda when torch sees a GPU; default: cpu)")
    add_runtime_argument(parser)
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"num_samples={args.samples}"] if args.samples is not None else [])
    cfg = load_config(args.config, EvalConfig, overrides)
    specs = parse_planner_specs(args.planner)
    planners = build_planners(specs, args.data, args.split, cfg, args.device, args.runtime)
    result = evaluate_open_loop(planners, args.data, args.split, cfg, limit=args.limit,
                                progress=not args.no_progress, descriptions=descriptions(specs))
    out = write_open_loop_report(args.out, result)
    from eval.report import render_tables
    print(render_tables(result.metrics))
    print(f"wrote {out}/metrics.json, report.md, plots/")
    return 0

