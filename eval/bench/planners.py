"""``drivebet bench planners``: every planner's speed and size, side by side, in one process.

For each ``--planner SPEC`` (any model kind, or ``cv``; ``NAME@STEPS=RUN`` times a DiTFlow run at
STEPS Euler steps): median latency of ``plan`` at batch 1 for one plan (greedy) and for K
sampled plans (one batched call), throughput at batch 256 (one greedy plan per observation),
parameter count, and from the run's ``best.json`` the training wall time and step of the best
validation checkpoint (None for cv). Timings go round-robin over the planners (repeat r of every
planner before repeat r + 1), so a change in machine load hits them alike. Ratios are to the
reference planner (``--reference``, default the first vqbet run).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from drivebet.cliargs import positive_float, positive_int
from drivebet.errors import ConfigError, DataError
from drivebet.export import is_export
from drivebet.io import write_json
from drivebet.model.registry import is_reference_kind
from drivebet.samples import OBS_KEYS, load_samples, observation_arrays
from eval.bench.latency import latency_report
from eval.open_loop import EvalConfig, build_planners
from eval.planner_spec import PlannerSpec, add_runtime_argument, parse_planner_specs, spec_help


@dataclass
class Entry:
    """One planner to compare: its spec and the loaded planner object."""

    spec: PlannerSpec
    planner: Any

    @property
    def name(self) -> str:
        return self.spec.label

    @property
    def kind(self) -> str:
        return self.spec.kind

    @property
    def run(self) -> str | None:
        return self.spec.run


def load_entries(specs: list[PlannerSpec], data: str | Path, split: str, cfg: EvalConfig | None = None,
                 runtime: str = "torch") -> list[Entry]:
    """Every spec with its planner object, for the samples ``data/split`` (``eval.open_loop.build_planners``)."""
    planners = build_planners(specs, data, split, cfg or EvalConfig(), runtime=runtime)
    return [Entry(s, planners[s.label]) for s in specs]


def reference_entry(entries: list[Entry], name: str | None) -> Entry | None:
    """The planner ratios are taken to: ``name``, else the first of the reference kind (``MODEL_KINDS``' ``reference``;
    None when there is none)."""
    if name is not None:
        for e in entries:
            if e.name == name:
                return e
        raise ConfigError(f"--reference {name!r}: no planner of that name (have {[e.name for e in entries]})")
    return next((e for e in entries if is_reference_kind(e.kind)), None)


def parameter_count(entry: Entry) -> int | None:
    """The trainable parameters of an entry's network: its loaded torch model's, or for a run timed on
    onnxruntime the run's torch model loaded once more; 0 for cv; None for an export folder (an ONNX graph:
    no torch model to count)."""
    if entry.spec.is_reference:
        return 0
    model = getattr(entry.planner, "model", None)
    if model is None:
        if is_export(entry.run):
            return None
        model = entry.spec.build().model
    return sum(p.numel() for p in model.parameters())


def training_figures(run: str | Path | None) -> dict[str, Any]:
    """From ``RUN/best.json``: the best checkpoint's step, its training wall time (s) and val L2 avg (m);
    all None for a planner without a run (cv) or an export folder (``drivebet export`` keeps no training log)."""
    if run is None or is_export(run):
        return {"best_step": None, "train_wall_s_to_best": None, "val_l2_avg_m": None}
    path = Path(run) / "best.json"
    if not path.is_file():
        raise DataError(f"{path}: missing (the run has no validated model)")
    best = json.loads(path.read_text())
    return {"best_step": best.get("step"), "train_wall_s_to_best": best.get("wall_s"),
            "val_l2_avg_m": best.get("l2_avg")}


def batch_of(obs: dict[str, np.ndarray], n: int) -> dict[str, np.ndarray]:
    """The first n observations, the rows repeated when fewer are given."""
    have = obs["ego_state"].shape[0]
    idx = np.arange(n) % have
    return {k: np.ascontiguousarray(v[idx]) for k, v in observation_arrays(obs).items()}


def time_planners(entries: list[Entry], obs: dict[str, np.ndarray], k: int, repeats: int,
                  batch: int, batch_repeats: int, progress: bool = True) -> dict[str, dict[str, float]]:
    """{name: {"latency1_ms", "latency_k_ms", "throughput_per_s"}}: medians, round-robin over planners."""
    one, big = batch_of(obs, 1), batch_of(obs, batch)
    calls = {"latency1_ms": (one, {"greedy": True}), "latency_k_ms": (one, {"num_samples": k, "seed": 0})}
    times: dict[str, dict[str, list[float]]] = {e.name: {key: [] for key in (*calls, "big")} for e in entries}
    for e in entries:                                                          # warm-up
        e.planner.plan(one, greedy=True)
        e.planner.plan(one, num_samples=k, seed=0)
    total = len(entries) * (repeats * len(calls) + batch_repeats)
    with tqdm(total=total, desc="bench planners", disable=not progress) as bar:
        for r in range(max(repeats, batch_repeats)):
            for e in entries:
                for key, (x, kwargs) in calls.items():
                    if r < repeats:
                        times[e.name][key].append(_timed(e.planner, x, kwargs))
                        bar.update()
                if r < batch_repeats:
                    times[e.name]["big"].append(_timed(e.planner, big, {"greedy": True}))
                    bar.update()
    return {name: {"latency1_ms": 1e3 * float(np.median(t["latency1_ms"])),
                   "latency_k_ms": 1e3 * float(np.median(t["latency_k_ms"])),
                   "throughput_per_s": batch / float(np.median(t["big"]))} for name, t in times.items()}


def _timed(planner: Any, obs: dict[str, np.ndarray], kwargs: dict[str, Any]) -> float:
    t0 = time.perf_counter()
    planner.plan(obs, **kwargs)
    return time.perf_counter() - t0


def benchmark(entries: list[Entry], obs: dict[str, np.ndarray], k: int = 8, repeats: int = 30,
              batch: int = 256, batch_repeats: int = 3, reference: str | None = None,
              progress: bool = True) -> dict[str, Any]:
    """Rows (one per entry, in order) of timings, ratios to the reference, sizes and training figures."""
    ref = reference_entry(entries, reference)
    timing = time_planners(entries, obs, k, repeats, batch, batch_repeats, progress)
    rows = []
    for e in entries:
        row: dict[str, Any] = {"name": e.name, "kind": e.kind, "run": e.run, "steps": e.spec.steps,
                               "parameters": parameter_count(e),
                               **timing[e.name], **training_figures(e.run)}
        if ref is not None:
            r = timing[ref.name]
            row["latency1_x_ref"] = row["latency1_ms"] / r["latency1_ms"]
            row["latency_k_x_ref"] = row["latency_k_ms"] / r["latency_k_ms"]
            row["throughput_x_ref"] = row["throughput_per_s"] / r["throughput_per_s"]
        rows.append(row)
    return {"reference": None if ref is None else ref.name, "k": k, "batch": batch, "repeats": repeats,
            "batch_repeats": batch_repeats, "threads": torch.get_num_threads(), "rows": rows}


def format_table(result: dict[str, Any]) -> list[str]:
    """The benchmark as a markdown table (ratios as 'x reference')."""
    k, ref = result["k"], result["reference"]
    lines = [f"| planner | kind | parameters | batch-1 latency, 1 plan (ms) | batch-1 latency, K={k} (ms) | "
             f"throughput at batch {result['batch']} (plans/s) | best step | train wall to best (s) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in result["rows"]:
        def rel(key: str, r: dict[str, Any] = r) -> str:
            return f" ({r[key]:.2f}x {ref})" if ref is not None and key in r else ""
        wall, best = r["train_wall_s_to_best"], r["best_step"]
        params = "n/a (export)" if r["parameters"] is None else f"{r['parameters']:,}"
        lines.append(f"| {r['name']} | {r['kind']} | {params} | {r['latency1_ms']:.2f}{rel('latency1_x_ref')} | "
                     f"{r['latency_k_ms']:.2f}{rel('latency_k_x_ref')} | {r['throughput_per_s']:,.0f}"
                     f"{rel('throughput_x_ref')} | {'n/a' if best is None else best} | "
                     f"{'n/a' if wall is None else f'{wall:.0f}'} |")
    lines.append(f"torch threads: {result['threads']}; medians of {result['repeats']} batch-1 calls and "
                 f"{result['batch_repeats']} batch-{result['batch']} calls; parameters exclude buffers "
                 f"(RVQ codebooks, k-means bins, BPE merges)")
    return lines


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", action="append", required=True, metavar="SPEC", help=spec_help())
    parser.add_argument("--data", required=True, help="samples folder the runs were trained on (observations)")
    parser.add_argument("--split", default="test", help="split the observations come from (default test)")
    parser.add_argument("--samples", type=positive_int, default=8, help="K for the sampled-plan latency (default 8)")
    parser.add_argument("--repeats", type=positive_int, default=30, help="timed batch-1 calls per planner")
    parser.add_argument("--batch-repeats", type=positive_int, default=3, help="timed batch-256 calls per planner")
    parser.add_argument("--reference", default=None, help="planner name ratios are taken to (default: first vqbet)")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1, as closed loop)")
    parser.add_argument("--out", default=None, help="also write the figures as JSON to this file")
    parser.add_argument("--latency", type=positive_int, default=0, metavar="CALLS",
                        help="also time every learned planner on torch and onnx side by side, p50/p90/p99 over "
                             "CALLS batch-1 calls, and the closed-loop decision's budget (eval.bench.latency)")
    parser.add_argument("--latency-max-s", type=positive_float, default=None, metavar="S",
                        help="with --latency: each planner's timed calls of one kind stop once they took S s in "
                             "all, so a slow planner (DiTFlow-100) is timed on fewer calls; each row says how many "
                             "(default: no cap)")
    add_runtime_argument(parser)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    entries = load_entries(parse_planner_specs(args.planner), args.data, args.split, runtime=args.runtime)
    obs = load_samples(args.data, args.split, limit=256, keys=OBS_KEYS)
    result = benchmark(entries, obs, args.samples, args.repeats, 256, args.batch_repeats, args.reference)
    for line in format_table(result):
        print(line)
    if args.latency:
        result["latency"], lines = latency_report(parse_planner_specs(args.planner), args.data, args.samples,
                                                  args.latency, max_s=args.latency_max_s)
        print("\n".join(lines))
    if args.out:
        write_json(Path(args.out), result)
    return 0
