"""Closed-loop report folder: ``metrics.json``, ``report.md`` and PNG plots, written atomically.

``metrics.json`` holds the run's settings, every driver's per-episode figures, aggregates
and timings (and a seed group's spread: ``eval.seeds``); ``report.md`` the side-by-side table; ``summary.png`` bars of collision rate
(with its Wilson interval), speed, progress and score; ``episodes.png`` every episode's
progress against its mean speed (crashes marked).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from drivebet.io import atomic_path, write_json, write_text  # noqa: E402
from eval.seeds import with_seed_figures, with_seed_rows  # noqa: E402

FORMAT = "drivebet-closed-loop"


def collision_text(aggregate: dict[str, Any], digits: int = 1) -> str:
    """A driver's collision rate with its 95% Wilson interval, in %: ``"12.5% [5.1, 27.4]"``."""
    lo, hi = aggregate["collision_rate_ci95"]
    return f"{100 * aggregate['collision_rate']:.{digits}f}% [{100 * lo:.{digits}f}, {100 * hi:.{digits}f}]"


def markdown(result: dict[str, Any]) -> str:
    """The report's markdown: settings (``result["description"]`` where a world source words them), the
    side-by-side table, timings and conventions; a seed group's spread rows (``eval.seeds``) under its runs'."""
    lines = [
        f"# Closed loop: {result['env_id']}",
        "",
        result.get("description") or (
            f"{result['episodes']} episodes per driver, run seed {result['seed']} (episode i starts from the traffic "
            f"of `record-highway --seed {result['seed']}` scene i); simulation at 10 Hz, replanning at "
            f"{result['config']['replan_hz']} Hz. The score's progress ratio is against the `{result['reference']}` "
            "on the same seeds."),
        "",
        "| driver | collision rate [95% Wilson] | at fault | mean speed (m/s) | mean progress (m) | progress ratio "
        "| off-road rate | comfort rate | TTC >= 0.95 s | lane changes / ep | fallbacks | score |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for label, d in result["drivers"].items():
        a = d["aggregate"]
        name = label if d["requested"] else f"{label} (reference)"
        lines.append(
            f"| {name} | {collision_text(a)} | {100 * a['at_fault_rate']:.1f}% | {a['mean_speed']:.2f} "
            f"| {a['mean_progress_m']:.1f} | {a['mean_progress_ratio']:.3f} | {100 * a['off_road_rate']:.1f}% "
            f"| {100 * a['comfort_rate']:.1f}% | {100 * a['ttc_ok_rate']:.1f}% | {a['mean_lane_changes']:.2f} "
            f"| {a['fallbacks']} ({100 * a['fallback_rate']:.1f}% of replans) | {a['score']:.3f} |")
    lines += ["", "## Timing (wall clock, this machine)", "",
              "| driver | simulation steps/s | planner share of the time | ms per replan |",
              "| --- | --- | --- | --- |"]
    for label, d in result["drivers"].items():
        t = d["timing"]
        lines.append(f"| {label} | {t['steps_per_s']:.0f} | {100 * t['planner_share']:.1f}% "
                     f"| {t['ms_per_replan']:.2f} |")
    lines += [
        "",
        "## Conventions (METRICS.md, closed loop)",
        "",
        "- Collision: the world's box collision of the ego (highway-env's own in highway-env; oriented boxes at "
        "10 Hz in log replay); rate over episodes, 95% Wilson score interval. At fault: every collision except, "
        "while keeping lane, being hit from behind without braking harder than the comfort bound in the last 1 s or "
        "from the side by a car moving into the ego's lane (nuPlan's rule simplified to a highway).",
        "- Progress: distance travelled along the lane direction; off-road: the ego centre outside the union of "
        "lane polygons at any step.",
        "- Comfort (nuPlan bounds, Savitzky-Golay derivatives of the 10 Hz track): longitudinal acceleration in "
        "[-4.05, 2.40] m/s^2, |lateral acceleration| <= 4.89 m/s^2, |yaw rate| <= 0.95 rad/s, |longitudinal jerk| "
        "<= 4.13 m/s^3 at every step.",
        "- TTC: to the leader in the ego's lane at constant speeds; the score needs >= 0.95 s at every step.",
        "- Score (nuPlan-style): [no collision] x [stays on road] x [progress ratio >= 0.2] x weighted mean of "
        "(progress ratio clipped to 1, weight 5; TTC ok, weight 5; comfortable, weight 2), averaged over episodes.",
        "- A low collision rate can be bought by driving slowly: read it beside speed and progress.",
        "",
        "Files: `metrics.json` (every episode's figures), `summary.png`, `episodes.png`"
        + (", videos: " + ", ".join(f"`{Path(v).name}`" for v in result.get("videos", [])) if result.get("videos")
           else "") + ".",
        "",
    ]
    return with_seed_rows("\n".join(lines), result["drivers"])


def plot_summary(result: dict[str, Any], path: Path) -> None:
    """Bars per driver: collision rate with Wilson interval, mean speed, mean progress, score."""
    labels = list(result["drivers"])
    agg = [result["drivers"][k]["aggregate"] for k in labels]
    fig, axes = plt.subplots(1, 4, figsize=(4 * 4, 3.6))
    x = range(len(labels))
    rate = [100 * a["collision_rate"] for a in agg]
    err = [[100 * (a["collision_rate"] - a["collision_rate_ci95"][0]) for a in agg],
           [100 * (a["collision_rate_ci95"][1] - a["collision_rate"]) for a in agg]]
    axes[0].bar(x, rate, yerr=err, capsize=4, color="tab:red")
    axes[0].set_title("collision rate, % (95% Wilson)")
    for ax, key, title, colour in ((axes[1], "mean_speed", "mean speed, m/s", "tab:blue"),
                                   (axes[2], "mean_progress_m", "mean progress, m", "tab:green"),
                                   (axes[3], "score", "nuPlan-style score", "tab:purple")):
        ax.bar(x, [a[key] for a in agg], color=colour)
        ax.set_title(title)
    for ax in axes:
        ax.set_xticks(list(x), labels, rotation=30, ha="right")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(f"closed loop, {result['env_id']}, {result['episodes']} episodes")
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def plot_episodes(result: dict[str, Any], path: Path) -> None:
    """Every episode: progress (m) against mean speed (m/s), one colour per driver, crashes as crosses."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for i, (label, d) in enumerate(result["drivers"].items()):
        colour = f"C{i}"
        eps = d["episodes"]
        for crashed, marker in ((False, "o"), (True, "x")):
            sel = [m for m in eps if m["collided"] == crashed]
            if sel:
                ax.scatter([m["mean_speed"] for m in sel], [m["progress_m"] for m in sel], c=colour, marker=marker,
                           label=f"{label}{' (crashed)' if crashed else ''}", alpha=0.8)
    ax.set_xlabel("mean speed, m/s")
    ax.set_ylabel("progress along the road, m")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=100)
    plt.close(fig)


def _json_ready(obj: Any) -> Any:
    """Non-finite floats (an unbounded TTC) become None: JSON has no inf."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _json_ready(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_ready(v) for v in obj]
    return obj


def write_report(result: dict[str, Any], folder: str | Path) -> Path:
    """Write metrics.json, report.md, summary.png and episodes.png into ``folder``; return the report.md path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    write_json(folder / "metrics.json", _json_ready({"format": FORMAT, **with_seed_figures(result, result["drivers"])}))
    plot_summary(result, folder / "summary.png")
    plot_episodes(result, folder / "episodes.png")
    write_text(folder / "report.md", markdown(result))
    return folder / "report.md"
