"""``drivebet eval compare``: planners head to head on one samples folder, in one report folder.

Example: ``drivebet eval compare --planner runs/vqbet --planner ditflow@10=runs/ditflow
--planner ditflow@100=runs/ditflow --planner runs/bet --planner runs/arbet --planner cv
--data SAMPLES --out reports/compare``.

It combines the existing evaluations, with the same settings for every planner:

- open loop (``eval.open_loop``, configs/eval.yaml) on the test split: L2 in both conventions,
  minADE_K / miss rate (K = ``--samples``, 6), collision in every rule; its full report is
  written under ``open_loop/``;
- closed loop (``eval.closed_loop``, configs/closed_loop.yaml): ``--episodes`` seeded episodes
  (default 100 highway-fast-v0 episodes from seed 1000), each planner greedy and, for planners
  that sample, with sample-and-select over ``--select`` plans (default 8); the IDM/MOBIL
  expert drives the same seeds as the score's reference; full report under ``closed_loop/``;
  ``--closed-loop-from`` takes drivers already driven by an earlier ``eval compare`` or
  ``eval closed-loop`` on the same env, episodes, seed and closed-loop config (checked) instead
  of driving them again (the expert is always driven again: it is the reference);
- latency, throughput, size and training time (``eval.bench.planners``), ratios to VQ-BeT;
- for ARBeT runs, the tokenizer's round-trip error on the same split.

Planners are ``--planner`` specs (``eval.planner_spec``: runs, ``NAME@STEPS=RUN`` for a DiTFlow
run at STEPS Euler steps, loaded with ``ditflow.steps`` overridden, and ``cv``; the expert is
always the closed-loop reference, and ``--select`` sets sample-and-select for all samplers).
``report.md`` holds one table and ``latency.png`` the closed-loop score and minADE_K against
batch-1 latency; ``metrics.json`` every figure.
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from drivebet.cliargs import positive_int, seed_arg  # noqa: E402
from drivebet.config import default_config_path, load_config, to_dict  # noqa: E402
from drivebet.errors import ConfigError, DataError  # noqa: E402
from drivebet.io import atomic_path, read_json_object, write_json, write_text  # noqa: E402
from drivebet.model.registry import MODEL_KINDS  # noqa: E402
from drivebet.model.tokenizer import StepTokenizer  # noqa: E402
from drivebet.samples import OBS_KEYS, load_samples  # noqa: E402
from eval.bench.planners import Entry, benchmark, format_table, load_entries  # noqa: E402
from eval.open_loop import (  # noqa: E402
    EvalConfig,
    descriptions,
    evaluate_open_loop,
    write_open_loop_report,
)
from eval.planner_spec import parse_planner_specs, spec_help  # noqa: E402
from eval.seeds import with_seed_figures, with_seed_rows  # noqa: E402

FORMAT = "drivebet-compare"


def tokenizer_round_trip(planner: Any, data: str | Path, split: str, limit: int | None) -> dict[str, Any]:
    """An ARBeT run's tokenizer on the split's targets: round-trip ADE / max error (m) over all valid
    waypoints (a string cut at ``max_tokens`` continues at constant velocity) and over strings that fit."""
    arrays = load_samples(data, split, limit=limit, keys=("target", "target_mask"))
    xy, valid = arrays["target"][..., :2], arrays["target_mask"]
    tok: StepTokenizer = planner.model.tokenizer
    ids, fits = tok.encode(xy, valid, planner.model.cfg.max_tokens)
    back, _ = tok.decode(ids, xy.shape[1])
    dist = np.linalg.norm(back - xy, axis=-1)                                 # (N, T) m
    err, err_fit = dist[valid], dist[valid & fits[:, None]]
    length = (ids != 0).sum(1)
    return {"ade_m": float(err.mean()), "max_m": float(err.max()), "fits_pct": 100.0 * float(fits.mean()),
            "ade_fitting_m": float(err_fit.mean()), "max_fitting_m": float(err_fit.max()),
            "tokens_median": float(np.median(length)), "tokens_p99": float(np.percentile(length, 99)),
            "merges": int(len(tok.merges)), "cell_m": tok.cell, "samples": int(len(xy))}


def closed_loop(entries: list[Entry], data: str, args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Drive every entry (greedy, and +selectK for samplers) plus the expert; write closed_loop/."""
    from eval.closed_loop.config import ClosedLoopConfig
    from eval.closed_loop.evaluate import DriverSpec, evaluate
    from eval.closed_loop.report import write_report

    cfg = load_config(args.closed_loop_config, ClosedLoopConfig, [])
    specs = [DriverSpec("expert")]
    for e in entries:
        specs.append(DriverSpec.of(e.spec, data))
        if args.select and not e.spec.is_reference and MODEL_KINDS[e.kind].samples:
            specs.append(DriverSpec.of(dataclasses.replace(e.spec, select_k=args.select), data))
    unknown = sorted(set(args.skip) - {s.label for s in specs})
    if unknown:
        raise ConfigError(f"--skip {unknown[0]!r}: no such closed-loop driver (have {[s.label for s in specs]})")
    specs = [s for s in specs if s.label not in args.skip]
    reused = reused_drivers(args.closed_loop_from, specs, args, to_dict(cfg))
    result = evaluate([s for s in specs if s.label not in reused], args.env, args.episodes, args.seed, cfg,
                      workers=args.workers, progress=not args.no_progress)
    result["drivers"].update({label: driver for label, (driver, _) in reused.items()})
    labels = [s.label for s in specs]
    result["order"] = [label for label in dict.fromkeys(["expert", *labels]) if label in result["drivers"]]
    result["reused_from"] = {label: str(path) for label, (_, path) in reused.items()}
    result["config"] = to_dict(cfg)
    result["config_path"] = str(args.closed_loop_config)
    write_report(result, folder)
    return result


def _closed_loop_metrics(path: str) -> Path:
    """A closed-loop metrics.json: the file, a closed-loop report folder, or an ``eval compare`` folder."""
    p = Path(path)
    for candidate in (p / "closed_loop" / "metrics.json", p / "metrics.json", p):
        if candidate.is_file():
            return candidate
    raise DataError(f"--closed-loop-from {path}: no closed-loop metrics.json there")


def reused_drivers(paths: list[str], specs: list[Any], args: argparse.Namespace,
                   config: dict[str, Any]) -> dict[str, tuple[dict[str, Any], Path]]:
    """Drivers of ``specs`` (not the expert) found in earlier closed-loop metrics files -> (driver, file).

    A file must have been driven on the same env, episodes, seed and closed-loop config; a reused
    driver must match the spec's kind, select K, samples folder and run folder (a step count is in
    the label, ``NAME@STEPS``). The first file holding a label wins."""
    found: dict[str, tuple[dict[str, Any], Path]] = {}
    wanted = {s.label: s for s in specs if s.kind != "expert"}
    for path in paths:
        f = _closed_loop_metrics(path)
        m = read_json_object(f)
        if m.get("format") != "drivebet-closed-loop":
            raise DataError(f"{f}: format {m.get('format')!r}, not a closed-loop metrics file")
        for key, want in (("env_id", args.env), ("episodes", args.episodes), ("seed", args.seed)):
            if m.get(key) != want:
                raise ConfigError(f"{f}: {key} is {m.get(key)!r}, this comparison drives {want!r}")
        if m.get("config") != config:
            differ = sorted(k for k in set(config) | set(m.get("config") or {})
                            if (m.get("config") or {}).get(k) != config.get(k))
            raise ConfigError(f"{f}: closed-loop config differs from {args.closed_loop_config} in {differ}")
        for label, driver in m["drivers"].items():
            spec = wanted.get(label)
            if spec is None or label in found:
                continue
            old = driver["spec"]
            same_run = (old["run"] is None) == (spec.run is None) and (
                spec.run is None or Path(old["run"]).resolve() == Path(spec.run).resolve())
            if (old["kind"], old["select_k"], old["data"]) != (spec.kind, spec.select_k, spec.data) or not same_run:
                raise ConfigError(f"{f}: driver {label!r} was {old}, this comparison's is {spec.kind} "
                                  f"run {spec.run} select {spec.select_k} data {spec.data}")
            found[label] = (driver, f)
    return found


def summary_rows(entries: list[Entry], open_loop: dict[str, Any], bench: dict[str, Any],
                 closed: dict[str, Any] | None, select: int | None) -> list[dict[str, Any]]:
    """One flat row of headline figures per entry."""
    timing = {r["name"]: r for r in bench["rows"]}
    rows = []
    for e in entries:
        m = open_loop["planners"][e.name]
        mm = m["multimodal"]
        row: dict[str, Any] = {
            "name": e.name, "kind": e.kind,
            "l2_at_t_avg_m": m["l2_m"]["at_t"]["Avg"], "l2_avg_up_to_t_avg_m": m["l2_m"]["avg_up_to_t"]["Avg"],
            "l2_at_6s_m": m["l2_m"]["at_t"].get("6s"),
            "min_ade_m": mm["min_ade_m"], "miss_rate_pct": mm["miss_rate_pct"], "K": mm["K"],
            "collision_pct": {k[len("collision_"):-len("_pct")]: v["avg_up_to_t"]["Avg"]
                              for k, v in m.items() if k.startswith("collision_") and k.endswith("_pct")},
            **{k: timing[e.name][k] for k in ("latency1_ms", "latency_k_ms", "throughput_per_s", "parameters",
                                              "best_step", "train_wall_s_to_best") if k in timing[e.name]},
            "latency1_x_ref": timing[e.name].get("latency1_x_ref"),
        }
        if closed is not None:
            for label, key in ((e.name, "greedy"), (f"{e.name}+select{select}", "select")):
                if label in closed["drivers"]:
                    a = closed["drivers"][label]["aggregate"]
                    row[f"closed_{key}"] = {"score": a.get("score"), "collision_rate": a["collision_rate"],
                                            "progress_ratio": a.get("mean_progress_ratio")}
        rows.append(row)
    return rows


def _fmt(v: Any, spec: str = ".3f") -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


def markdown(result: dict[str, Any]) -> str:
    """report.md: settings, the headline table, latency table, tokenizer figures, where the rest is; a seed
    group's spread rows (``eval.seeds``) under its runs' rows."""
    s = result["settings"]
    k = s["samples"]
    modes = sorted({m for r in result["rows"] for m in r["collision_pct"]})
    lines = [f"# Planners compared on {s['data']} ({s['split']} split)", "",
             f"Open loop: {result['open_loop_samples']} samples, greedy plan for L2 and collision, K = {k} sampled plans "
             f"for minADE_{k} and miss rate (minFDE_{k} > {s['miss_threshold_m']} m). Closed loop: "
             + (f"{s['episodes']} {s['env']} episodes from seed {s['seed']}, greedy and +select{s['select']} "
                "for samplers; score against the expert on the same seeds"
                + (f" (not driven: {', '.join(s['skipped'])})." if s["skipped"] else ".")
                if result["closed_loop"] is not None
                else "not run.") + " Latency: `drivebet bench planners` in this process.", "",
             "| planner | L2 at t Avg 1-3 s (m) | L2 avg up to t, Avg (m) | L2 at 6 s (m) | "
             f"minADE_{k} (m) | miss rate (%) | " + " | ".join(f"collision {m} (%)" for m in modes)
             + " | closed-loop score (greedy) | collisions (greedy) | score (+select) | collisions (+select) "
             "| batch-1 latency (ms) | x VQ-BeT |",
             "|---|" + "---|" * (11 + len(modes))]
    for r in result["rows"]:
        g, sel = r.get("closed_greedy") or {}, r.get("closed_select") or {}
        lines.append(
            f"| {r['name']} | {_fmt(r['l2_at_t_avg_m'])} | {_fmt(r['l2_avg_up_to_t_avg_m'])} | {_fmt(r['l2_at_6s_m'])} "
            f"| {_fmt(r['min_ade_m'])} | {_fmt(r['miss_rate_pct'], '.1f')} | "
            + " | ".join(_fmt(r["collision_pct"].get(m), ".2f") for m in modes)
            + f" | {_fmt(g.get('score'))} | {_fmt(g.get('collision_rate'), '.0%')} | {_fmt(sel.get('score'))} "
            f"| {_fmt(sel.get('collision_rate'), '.0%')} | {_fmt(r.get('latency1_ms'), '.2f')} "
            f"| {_fmt(r.get('latency1_x_ref'), '.2f')} |")
    lines += ["", "## Latency, size and training time", "", *format_table(result["bench"]), ""]
    if result["tokenizer"]:
        lines += ["## ARBeT tokenizer round trip", "",
                  "| run | ADE (m) | max error (m) | ADE / max of strings that fit (m) | strings that fit (%) "
                  "| tokens median / p99 | merges | cell (m) |",
                  "|---|---|---|---|---|---|---|---|"]
        for name, t in result["tokenizer"].items():
            lines.append(f"| {name} | {t['ade_m']:.3f} | {t['max_m']:.3f} | {t['ade_fitting_m']:.3f} / "
                         f"{t['max_fitting_m']:.3f} | {t['fits_pct']:.2f} | "
                         f"{t['tokens_median']:.0f} / {t['tokens_p99']:.0f} | {t['merges']} | {t['cell_m']} |")
        lines.append("")
    lines += ["Full reports: `open_loop/report.md`"
              + (", `closed_loop/report.md`" if result["closed_loop"] is not None else "")
              + "; plot: `latency.png`; every figure: `metrics.json`.", ""]
    return with_seed_rows("\n".join(lines), [r["name"] for r in result["rows"]])


def plot_latency(rows: list[dict[str, Any]], k: int, path: Path) -> None:
    """Closed-loop score (greedy and +select) and minADE_K against batch-1 latency (log axis)."""
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    for r in rows:
        x = r["latency1_ms"]
        axes[1].scatter(x, r["min_ade_m"])
        axes[1].annotate(r["name"], (x, r["min_ade_m"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
        for key, marker in (("closed_greedy", "o"), ("closed_select", "^")):
            score = (r.get(key) or {}).get("score")
            if score is not None:
                axes[0].scatter(x, score, marker=marker)
                axes[0].annotate(r["name"] + ("+sel" if key == "closed_select" else ""), (x, score),
                                 textcoords="offset points", xytext=(4, 4), fontsize=8)
    axes[0].set_ylabel("closed-loop score (o greedy, ^ +select)")
    axes[1].set_ylabel(f"minADE_{k} (m), open loop")
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("batch-1 latency, one plan (ms)")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--planner", action="append", required=True, metavar="SPEC", help=spec_help())
    parser.add_argument("--data", required=True, help="samples folder the runs were trained on")
    parser.add_argument("--out", required=True, help="report folder to write")
    parser.add_argument("--split", default="test", help="open-loop split (default test)")
    parser.add_argument("--limit", type=positive_int, default=None, help="open loop on the first N samples only")
    parser.add_argument("--samples", type=positive_int, default=6, help="K for minADE_K / miss rate (default 6)")
    parser.add_argument("--eval-config", default=str(default_config_path("eval.yaml")), help="open-loop config")
    parser.add_argument("--closed-loop-config", default=str(default_config_path("closed_loop.yaml")),
                        help="closed-loop config")
    parser.add_argument("--env", default="highway-fast-v0", help="closed-loop env (default highway-fast-v0)")
    parser.add_argument("--episodes", type=positive_int, default=100, help="closed-loop episodes (default 100)")
    parser.add_argument("--seed", type=seed_arg, default=1000, help="closed-loop run seed (default 1000)")
    parser.add_argument("--select", type=positive_int, default=8, help="K of sample-and-select (default 8)")
    parser.add_argument("--workers", type=positive_int, default=1, help="closed-loop worker processes")
    parser.add_argument("--no-closed-loop", action="store_true", help="skip the closed loop")
    parser.add_argument("--skip", nargs="+", default=[], metavar="DRIVER",
                        help="closed-loop drivers to leave out, by label (e.g. ditflow@100+select8: too slow here)")
    parser.add_argument("--closed-loop-from", nargs="+", default=[], metavar="METRICS",
                        help="earlier closed-loop metrics (an eval compare or eval closed-loop folder, or its "
                             "metrics.json) to take drivers from instead of driving them again")
    parser.add_argument("--repeats", type=positive_int, default=30, help="timed batch-1 calls per planner")
    parser.add_argument("--batch-repeats", type=positive_int, default=3, help="timed batch-256 calls per planner")
    parser.add_argument("--threads", type=positive_int, default=1, help="torch threads (default 1)")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    specs = parse_planner_specs(args.planner)
    eval_cfg = load_config(args.eval_config, EvalConfig, [f"num_samples={args.samples}"])
    entries = load_entries(specs, args.data, args.split, eval_cfg)
    out = Path(args.out)
    with atomic_path(out) as tmp:
        tmp.mkdir(parents=True)
        ol = evaluate_open_loop({e.name: e.planner for e in entries}, args.data, args.split, eval_cfg,
                                limit=args.limit, progress=not args.no_progress,
                                descriptions=descriptions(specs))
        write_open_loop_report(tmp / "open_loop", ol)
        obs = load_samples(args.data, args.split, limit=256, keys=OBS_KEYS)
        bench = benchmark(entries, obs, 8, args.repeats, 256, args.batch_repeats, progress=not args.no_progress)
        closed = None
        if not args.no_closed_loop:
            closed = closed_loop(entries, args.data, args, tmp / "closed_loop")
        tokenizer = {e.name: tokenizer_round_trip(e.planner, args.data, args.split, args.limit)
                     for e in entries if e.kind in MODEL_KINDS and MODEL_KINDS[e.kind].tokenizer}
        rows = summary_rows(entries, ol.metrics, bench, closed, args.select)
        result = {"format": FORMAT, "settings": {"data": str(args.data), "split": args.split, "samples": args.samples,
                                                 "miss_threshold_m": eval_cfg.miss_threshold, "env": args.env,
                                                 "episodes": args.episodes, "seed": args.seed, "select": args.select,
                                                 "skipped": list(args.skip),
                                                 "closed_loop_reused": {} if closed is None else closed["reused_from"]},
                  "open_loop_samples": ol.metrics["n_samples"], "rows": rows, "bench": bench, "tokenizer": tokenizer,
                  "closed_loop": None if closed is None else {"reference": closed["reference"], "drivers": {
                      label: d["aggregate"] for label, d in closed["drivers"].items()}}}
        plot_latency(rows, args.samples, tmp / "latency.png")
        write_json(tmp / "metrics.json", with_seed_figures(result, {r["name"]: r for r in rows}))
        write_text(tmp / "report.md", markdown(result))
    print((out / "report.md").read_text())
    return 0
