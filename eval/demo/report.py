"""The demo's report: headline tables of a finished demo folder and DIR/report.md."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from drivebet.errors import DataError
from drivebet.io import read_json_object
from eval.closed_loop.report import collision_text
from eval.demo.config import DemoConfig
from eval.demo.runner import StageRunner


def _read(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise DataError(f"{path}: missing (the stage that writes it did not finish)")
    return read_json_object(path)


def _fmt(x: Any, digits: int = 2) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def summary_table(out: Path) -> str:
    """Markdown tables of the headline figures of a finished demo folder."""
    ol = _read(out / "open_loop" / "metrics.json")
    lines = ["Open loop, test split (L2 in m; UniAD convention = L2 at t; ST-P3 convention = L2 averaged up to t; "
             "collision = exact rule (oriented boxes, our default; the ST-P3 grid rule is in the open-loop report), "
             "% of valid samples, averaged up to t):", "",
             "| planner | L2@1s | L2@2s | L2@3s | Avg (UniAD) | Avg (ST-P3) | L2@6s | Avg6 (UniAD) | ADE | minADE_K | "
             "miss rate % | collision Avg % | collision Avg6 % |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, m in ol["planners"].items():
        at, avg = m["l2_m"]["at_t"], m["l2_m"]["avg_up_to_t"]
        col = m.get("collision_exact_pct", {}).get("avg_up_to_t", {})
        mm = m["multimodal"]
        lines.append(f"| {name} | {_fmt(at['1s'])} | {_fmt(at['2s'])} | {_fmt(at['3s'])} | {_fmt(at['Avg'])} | "
                     f"{_fmt(avg['Avg'])} | {_fmt(at['6s'])} | {_fmt(at['Avg6'])} | {_fmt(mm['ade_m'])} | "
                     f"{_fmt(mm['min_ade_m'])} (K={mm['K']}) | {_fmt(mm['miss_rate_pct'], 1)} | "
                     f"{_fmt(col.get('Avg'))} | {_fmt(col.get('Avg6'))} |")
    if (out / "probes" / "metrics.json").is_file():  # demo folders from before the probes stage lack it
        from eval.probes.report import pass_rate_table

        lines += ["", "Behaviour probes (scripted cases, criteria in [probes/report.md](probes/report.md); "
                  "greedy pass rate / fraction of sampled plans passing):", "",
                  *pass_rate_table(_read(out / "probes" / "metrics.json"))]
    cl = _read(out / "closed_loop" / "metrics.json")
    lines += ["", f"Closed loop, {cl.get('env', 'highway-env')} (per-driver means over the same seeded episodes; "
              "score: nuPlan-style, progress relative to the expert):", "",
              "| driver | episodes | collision rate [95% Wilson] | mean speed m/s | progress m | score | comfort | "
              "lane changes | fallbacks |", "|---|---|---|---|---|---|---|---|---|"]
    rows = list(cl["drivers"].items())
    if (out / "closed_loop_dagger1" / "metrics.json").is_file():
        rows += [(f"{label} (DAgger round 1)", d)            # its expert row repeats the one above: left out
                 for label, d in _read(out / "closed_loop_dagger1" / "metrics.json")["drivers"].items()
                 if label not in cl["drivers"] or label.startswith("vqbet")]
    for label, d in rows:
        a = d["aggregate"]
        lines.append(f"| {label} | {a['episodes']} | {collision_text(a, 0)} | "
                     f"{_fmt(a['mean_speed'], 1)} | {_fmt(a['mean_progress_m'], 0)} | {_fmt(a.get('score'))} | "
                     f"{100 * a['comfort_rate']:.0f}% | {_fmt(a['mean_lane_changes'], 1)} | {a['fallbacks']} |")
    return "\n".join(lines + _hard_closed_loop_summary(out))


def _hard_closed_loop_summary(out: Path) -> list[str]:
    """The scenario slice (collision rate and score per scenario) and the replay rows, where they ran."""
    lines = []
    if (out / "scenarios" / "metrics.json").is_file():
        from eval.scenarios.report import overview

        lines += ["", "Scenario suite slice ([scenarios/report.md](scenarios/report.md)):", "",
                  *overview(_read(out / "scenarios" / "metrics.json"), heading="")]
    if (out / "replay" / "metrics.json").is_file():
        replay = _read(out / "replay" / "metrics.json")
        lines += ["", f"Log replay ([replay/report.md](replay/report.md)): {replay.get('description', '')}", "",
                  "| driver | episodes | collision rate [95% Wilson] | at fault | progress ratio | score |",
                  "|---|---|---|---|---|---|"]
        for label, d in replay["drivers"].items():
            a = d["aggregate"]
            lines.append(f"| {label} | {a['episodes']} | {collision_text(a, 0)} | {100 * a['at_fault_rate']:.0f}% "
                         f"| {_fmt(a.get('mean_progress_ratio'))} "
                         f"| {_fmt(a.get('score'))} |")
    return lines


def render_report(out: Path, cfg: DemoConfig, stage_names: list[str], runner: StageRunner, summary: str) -> str:
    """report.md: the summary, links to every stage's report, plots, episode videos and the stage wall times
    (rows in ``stage_names`` order)."""
    gifs = sorted(p.relative_to(out).as_posix() for p in out.glob("closed_loop*/**/*.gif"))
    plots = sorted(p.relative_to(out).as_posix() for p in out.glob("*_loop*/**/*.png"))
    times = runner.times
    total = sum(times.values())
    stage_rows = "\n".join(f"| {k} | {times[k]:.0f} |" + (f" in the background: {runner.own[k]:.0f} s of its own |"
                                                            if k in runner.own else " |")
                           for k in stage_names if k in times)
    parts = [
        "# drivebet demo report", "",
        f"Recording/build/training seed {cfg.seed}; closed-loop episodes seeded from {cfg.closed_loop.seed} "
        f"({cfg.closed_loop.env}, traffic the recordings never saw). Every figure below can be reproduced stage by stage with the commands printed by "
        "`drivebet demo` (also in the linked reports).", "",
        "## Summary", "", summary, "",
        "## Reports", "",
        "- [open-loop report](open_loop/report.md) (nuScenes layout, both L2 conventions, every collision rule, "
        "multimodality) — [metrics.json](open_loop/metrics.json)",
        "- [behaviour probes](probes/report.md) (scripted lane-keeping, leader, cut-in and lane-change cases; "
        "one BEV plot per family) — [metrics.json](probes/metrics.json)",
        "- [closed-loop report](closed_loop/report.md) — [metrics.json](closed_loop/metrics.json)",
        *(["- [scenario suite slice](scenarios/report.md) (scripted hazards: cut-in, hard braking, a stopped car)"]
          if (out / "scenarios").is_dir() else []),
        *(["- [log replay](replay/report.md) (the recorded test scenes, the other agents reacting)"]
          if (out / "replay").is_dir() else []),
        "- training logs: [VQ-BeT](runs/vqbet/log.jsonl), [MLP](runs/mlp/log.jsonl)"
        + (", [VQ-BeT DAgger round 1](runs/vqbet_dagger1/log.jsonl); DAgger round 1 closed loop: "
           "[report](closed_loop_dagger1/report.md)" if (out / "runs" / "vqbet_dagger1").is_dir() else ""), "",
        "## Plots", "", *[f"![{p}]({p})" for p in plots], "",
        "## Episodes", "", *([f"![{g}]({g})" for g in gifs] or ["(no video: closed_loop.video is off)"]), "",
        "## Stage wall times", "", "Seconds each stage added to the demo's wall time (a stage run in a second process "
        "adds only the time the demo waited for it).", "",
        "| stage | seconds | |", "|---|---|---|", stage_rows, f"| **total** | {total:.0f} | |", "",
    ]
    return "\n".join(parts)
