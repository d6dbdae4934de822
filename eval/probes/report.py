"""The probe report: metrics.json, report.md (planner x family tables, the criteria) and one BEV plot per family."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from drivebet.io import atomic_path, write_json, write_text
from eval.probes.cases import ProbeCases, hazard_boxes
from eval.seeds import with_seed_rows


def _pct(x: float) -> str:
    return f"{100 * x:.0f}%"


def _cell(entry: dict[str, Any], *keys: str) -> str:
    """A table cell: the entry's rates (``keys``) joined by " / ", or "n/a (why)" for a family not asked of it."""
    return f"n/a ({entry['n/a']})" if "n/a" in entry else " / ".join(_pct(entry[k]) for k in keys)


def _judged(metrics: dict[str, Any], name: str) -> list[dict[str, Any]]:
    """Planner ``name``'s entries of the families it was judged on (not n/a)."""
    return [f["planners"][name] for f in metrics["families"].values() if "n/a" not in f["planners"][name]]


def pass_rate_table(metrics: dict[str, Any]) -> list[str]:
    """Markdown rows: planner x family, each cell greedy pass rate / fraction of sampled plans passing."""
    fams = list(metrics["families"])
    lines = ["| planner | " + " | ".join(fams) + " |", "|---|" + "---|" * len(fams)]
    for n in metrics["planners"]:
        cells = [_cell(metrics["families"][f]["planners"][n], "greedy_pass_rate", "sampled_pass_rate") for f in fams]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def family_rate_table(metrics: dict[str, Any], key: str) -> list[str]:
    """Markdown rows: planner x family, each cell one rate of the family's summary (``key``)."""
    fams = list(metrics["families"])
    return ["| planner | " + " | ".join(fams) + " |", "|---|" + "---|" * len(fams),
            *[f"| {n} | " + " | ".join(_cell(metrics["families"][f]["planners"][n], key) for f in fams) + " |"
              for n in metrics["planners"]]]


def command_table(metrics: dict[str, Any]) -> list[str]:
    """Markdown rows: planner x ``command_following`` variant (told keep; told left / right with the lane free;
    with it blocked), each cell the greedy pass rate over that variant's cases."""
    fam = metrics["families"].get("command_following")
    if fam is None:
        return []
    targets = ("keep", "free", "blocked")
    lines = ["| planner | " + " | ".join(targets) + " |", "|---|" + "---|" * len(targets)]
    for n, e in fam["planners"].items():
        cells = [_cell(e) if "n/a" in e else _pct(np.mean([c["greedy_pass"] for c in e["per_case"] if c["target"] == t]
                                                          or [np.nan])) for t in targets]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def speed_table(metrics: dict[str, Any]) -> list[str]:
    """Markdown rows: planner x ego speed, greedy pass rate over every family's cases at that speed
    (a planner that only fails at speeds its training data lacks shows it here)."""
    fams = metrics["families"].values()
    speeds = sorted({c["speed_mps"] for f in fams for n in f["planners"].values() for c in n.get("per_case", [])})
    lines = ["| planner | " + " | ".join(f"{v:g} m/s" for v in speeds) + " |", "|---|" + "---|" * len(speeds)]
    for n in metrics["planners"]:
        cases = [c for e in _judged(metrics, n) for c in e["per_case"]]
        cells = [_pct(np.mean([c["greedy_pass"] for c in cases if c["speed_mps"] == v])) for v in speeds]
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    return lines


def _expert_note(metrics: dict[str, Any]) -> list[str]:
    """The report's line on the ``expert`` row, if there is one."""
    e = metrics["planners"].get("expert")
    if e is None:
        return []
    p = e["params"]
    lanes = ("lane changes only towards the command's side, as soon as MOBIL's safety criterion holds; none "
             "under command 0 (keep)" if p["lane_policy"] == "command" else "MOBIL choosing lane changes by "
             "itself, the command ignored")
    return ["", "`expert`: the IDM/MOBIL expert the planners imitate, each case re-enacted in highway-env with "
            f"the other cars moving as the criterion predicts them; desired speed = its speed now, IDM headway "
            f"{p['time_headway_s']} s, politeness {p['politeness']}, no random wishes, {lanes}. Deterministic: "
            "its sampled plans are its greedy plan. A family it fails asks more than the teacher does."]


def render_report(metrics: dict[str, Any], plots: list[str]) -> str:
    """report.md: the planner x family table (greedy / sampled pass rates), the criteria, the plots; a seed
    group's spread rows (``eval.seeds``) under its runs' rows."""
    fams = list(metrics["families"])
    names = list(metrics["planners"])
    lines = ["# Behaviour probes", "",
             "Scripted situations on a straight 3-lane highway (lanes "
             f"{metrics['config']['lane_width']} m), built through `build_observation`; ego speeds "
             f"{metrics['config']['speeds']} m/s. Cell: greedy pass rate over the cases / fraction of the "
             f"{metrics['config']['num_samples']} sampled plans per case that pass. `cv` (constant velocity, "
             "straight ahead) is the reference of what not reacting scores.", *_expert_note(metrics), "",
             *pass_rate_table(metrics), "", "| family | cases | pass criterion |", "|---|---|---|"]
    for f in fams:
        first = metrics["families"][f]["planners"][names[0]]
        lines.append(f"| {f} | {first['cases']} | {metrics['families'][f]['criterion']} |")
    lines += ["", "Greedy lane-change rate (some waypoint centre outside the ego's lane):", "",
              *family_rate_table(metrics, "greedy_lane_change_rate"),
              "", "Greedy pass rate without a lane change (the plan passes and keeps its lane: under the keep "
              "command of the braking families, what the expert does):", "",
              *family_rate_table(metrics, "greedy_pass_in_lane_rate")]
    if "command_following" in metrics["families"]:
        lines += ["", "`command_following` by what the ego is told (greedy pass rate; a learned planner whose run "
                  "reads no command is n/a, `cv` ignores the command):", "", *command_table(metrics)]
    lines += ["", "Greedy pass rate by ego speed (the families each planner was judged on, pooled):", "",
              *speed_table(metrics)]
    lines += ["", "## Plots", "", *[f"![{p}](plots/{p})" for p in plots], ""]
    return with_seed_rows("\n".join(lines), names)


def plot_family(drawing: dict[str, Any], family: str, n_cases: int, path: Path) -> None:
    """BEV panels (ego frame) of ``n_cases`` cases spread over the family: lanes, the ego box, the other
    cars now (hazards red) and at 6 s as the criterion predicts them (faint), each planner's greedy plan (solid;
    marked x where it fails) and its sampled plans (thin)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    from data_tools.plot import draw_lanes
    from drivebet.road import box_corners
    from eval.closed_loop.frames import world_to_ego
    from eval.closed_loop.select import rollout_constant_velocity

    cases: ProbeCases = drawing["cases"]
    picks = np.unique(np.linspace(0, len(cases.params) - 1, n_cases).round().astype(int))
    fig, axes = plt.subplots(len(picks), 1, figsize=(12, 1.7 * len(picks)), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    snap = cases.snapshot
    for ax, b in zip(axes[:, 0], picks, strict=True):
        pose = snap.ego_track[b, -1, :3]
        draw_lanes(ax, drawing["road"], pose)
        ax.add_patch(Polygon(box_corners(0.0, 0.0, 0.0, *snap.ego_size[b]), color="tab:blue", alpha=0.8))
        present = snap.agents_mask[b]
        others = rollout_constant_velocity(snap.agents[b][present & ~cases.hazard[b]], np.array([0.0, 6.0]))
        hazards = hazard_boxes(cases, b, np.array([0.0, 6.0]), drawing["geometry"])
        for boxes, colour in ((others, "grey"), (hazards, "tab:red")):
            for k, alpha in ((0, 0.7), (1, 0.2)):
                for e, box in zip(world_to_ego(boxes[:, k, :3], pose), boxes[:, k], strict=True):
                    ax.add_patch(Polygon(box_corners(*e, box[3], box[4]), color=colour, alpha=alpha))
        for k, (name, (plans, passed)) in enumerate(drawing["planners"].items()):
            col = colours[k % len(colours)]
            for j in range(1, plans.shape[1]):
                ax.plot(np.r_[0.0, plans[b, j, :, 0]], np.r_[0.0, plans[b, j, :, 1]], color=col, lw=0.6, alpha=0.4)
            ok = "pass" if passed[b, 0] else "FAIL"
            ax.plot(np.r_[0.0, plans[b, 0, :, 0]], np.r_[0.0, plans[b, 0, :, 1]], color=col, lw=2,
                    marker="." if passed[b, 0] else "x", label=f"{name} greedy ({ok}, {passed[b, 1:].mean():.0%} sampled)")
        ax.set_xlim(-20, 200)
        ax.set_ylim(-9, 9)
        ax.set_aspect("equal")
        ax.set_title(f"{family}: " + ", ".join(f"{k}={v}" for k, v in cases.params[b].items()), fontsize=9)
        ax.legend(loc="upper left", fontsize=7, ncol=3)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("x forward (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_probe_report(out: str | Path, metrics: dict[str, Any], drawings: dict[str, dict[str, Any]],
                       plot_cases: int) -> Path:
    """Write ``metrics.json``, ``report.md`` and ``plots/<family>.png`` into folder ``out`` atomically."""
    out = Path(out)
    with atomic_path(out) as tmp:
        (tmp / "plots").mkdir(parents=True)
        write_json(tmp / "metrics.json", metrics)
        plots = []
        if plot_cases:
            for family, drawing in drawings.items():
                plot_family(drawing, family, plot_cases, tmp / "plots" / f"{family}.png")
                plots.append(f"{family}.png")
        write_text(tmp / "report.md", render_report(metrics, plots))
    return out
