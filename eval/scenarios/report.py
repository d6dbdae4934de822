"""The scenario suite's report folder: ``metrics.json``, ``report.md`` and ``suite.png``, written atomically.

``report.md``: two overview tables (one row per planner, one column per scenario: collision rate with
its 95% Wilson interval, and the score), the keep rule per scenario, then one table per scenario with
collisions, at-fault collisions, off-road, progress, comfort, TTC and the score. ``suite.png``: the
collision rates and scores as two heat maps.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from drivebet.io import write_json, write_text  # noqa: E402
from eval.closed_loop.report import collision_text  # noqa: E402
from eval.scenarios.suite import CV_MIN, EXPERT_MAX  # noqa: E402
from eval.seeds import with_seed_figures, with_seed_rows  # noqa: E402

FORMAT = "drivebet-scenario-suite"


def _cell(result: dict[str, Any], label: str, key: str) -> str:
    d = result["drivers"].get(label)
    if d is None:
        return "-"
    a = d["aggregate"]
    return collision_text(a, 0) if key == "collisions" else f"{a['score']:.3f}"


def overview(result: dict[str, Any], heading: str = "## ") -> list[str]:
    """The two overview tables (planner rows, scenario columns): collision rate [95% Wilson] and score."""
    names, labels = result["order"], result["drivers"]
    sc = result["scenarios"]
    head = "| planner | " + " | ".join(names) + " |"
    rule = "| --- " * (len(names) + 1) + "|"
    lines = [f"{heading}Collision rate [95% Wilson]", "", head, rule]
    lines += [f"| {lab} | " + " | ".join(_cell(sc[n], lab, "collisions") for n in names) + " |" for lab in labels]
    lines += ["", f"{heading}Score", "", head, rule]
    lines += [f"| {lab} | " + " | ".join(_cell(sc[n], lab, "score") for n in names) + " |" for lab in labels]
    return lines


def markdown(result: dict[str, Any]) -> str:
    """The report's markdown (see the module docstring); a seed group's spread rows (``eval.seeds``) under its
    runs' rows."""
    names = result["order"]
    sc = result["scenarios"]
    lines = [f"# Scenario suite: {result['suite']}", "",
             f"{result['episodes']} episodes per scenario and planner, run seed {result['seed']}; simulation at "
             "10 Hz, replanning at 2 Hz; the expert (IDM/MOBIL, driving itself) is the score's progress reference.",
             "", *overview(result)]
    lines += ["", f"## Keep rule: expert <= {100 * EXPERT_MAX:.0f}% and cv >= {100 * CV_MIN:.0f}% collisions", "",
              "| scenario | expert | cv | discriminates | hazard fired in | description |",
              "| --- | --- | --- | --- | --- | --- |"]
    for n in names:
        k = sc[n]["keep"]
        lines.append(f"| {n} | {100 * k['expert_collision_rate']:.0f}% | {100 * k['cv_collision_rate']:.0f}% "
                     f"| {'yes' if k['discriminates'] else 'no'} | {100 * sc[n]['hazards_fired']:.0f}% of episodes "
                     f"| {sc[n]['description']} |")
    for n in names:
        lines += ["", f"## {n}", "", sc[n]["description"], "",
                  "| planner | collisions [95% Wilson] | at fault | off-road | progress (m) | progress ratio "
                  "| comfort | TTC >= 0.95 s | lane changes / ep | score |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for lab, d in sc[n]["drivers"].items():
            a = d["aggregate"]
            lines.append(f"| {lab} | {collision_text(a, 0)} | {100 * a['at_fault_rate']:.0f}% | {100 * a['off_road_rate']:.0f}% "
                         f"| {a['mean_progress_m']:.0f} | {a['mean_progress_ratio']:.3f} "
                         f"| {100 * a['comfort_rate']:.0f}% | {100 * a['ttc_ok_rate']:.0f}% "
                         f"| {a['mean_lane_changes']:.2f} | {a['score']:.3f} |")
    lines += ["", "At fault: every collision except, while keeping lane, being hit from behind without braking "
              "harder than the comfort bound in the last 1 s or from the side by a car moving into the ego's lane. Score: METRICS.md's nuPlan-style closed-loop score against "
              "the expert's progress on the same episode.",
              "", "Files: `metrics.json` (every episode's figures and hazard log), `suite.png`"
              + (", videos: " + ", ".join(f"`{v}`" for v in result["videos"]) if result.get("videos") else "")
              + ".", ""]
    return with_seed_rows("\n".join(lines), result["drivers"])


def plot_suite(result: dict[str, Any], path: Path) -> None:
    """Two heat maps, planners x scenarios: collision rate and score."""
    names, labels = result["order"], result["drivers"]
    sc = result["scenarios"]
    grids = {key: np.array([[sc[n]["drivers"][lab]["aggregate"][key] if lab in sc[n]["drivers"] else np.nan
                             for n in names] for lab in labels]) for key in ("collision_rate", "score")}
    fig, axes = plt.subplots(1, 2, figsize=(2.0 + 1.3 * len(names), 1.2 + 0.5 * len(labels)), squeeze=False)
    for ax, (key, grid), cmap in zip(axes[0], grids.items(), ("Reds", "Greens"), strict=True):
        ax.imshow(grid, cmap=cmap, vmin=0.0, vmax=1.0, aspect="auto")
        ax.set_xticks(range(len(names)), names, rotation=35, ha="right")
        ax.set_yticks(range(len(labels)), labels)
        ax.set_title(key.replace("_", " "))
        for (i, j), v in np.ndenumerate(grid):
            ax.text(j, i, "-" if np.isnan(v) else (f"{100 * v:.0f}%" if key == "collision_rate" else f"{v:.2f}"),
                    ha="center", va="center", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_report(result: dict[str, Any], folder: Path) -> Path:
    """Write metrics.json, report.md and suite.png into the (temporary) report folder; the path of report.md."""
    sc = result["scenarios"]
    figures = {lab: {n: sc[n]["drivers"][lab] for n in result["order"] if lab in sc[n]["drivers"]}
               for lab in result["drivers"]}
    write_json(folder / "metrics.json", {"format": FORMAT, **with_seed_figures(result, figures)})
    write_text(folder / "report.md", markdown(result))
    plot_suite(result, folder / "suite.png")
    return folder / "report.md"
