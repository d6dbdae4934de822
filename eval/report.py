"""Markdown tables of an open-loop evaluation (the metrics dict of ``evaluate_open_loop``).

Every table states its convention in the caption line right above it (METRICS.md).
"""

from __future__ import annotations

from typing import Any

from eval.seeds import with_seed_rows

TABLE_CAPTIONS = {
    "at_t": "L2 at t (UniAD convention); collision rate at t",
    "avg_up_to_t": "L2 averaged up to t (ST-P3 / VAD convention); collision rate averaged up to t",
}
RULE_LABELS = {"stp3": "ST-P3 grid", "centre_in_box": "centre-in-box grid", "exact": "exact"}
TABLE_RULES = ("stp3", "exact")   # the L2 tables: the published grid rule beside our default


def _fmt(v: Any, digits: int = 2) -> str:
    return "n/a" if v is None else f"{v:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] * len(header)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _horizon_columns(metrics: dict[str, Any], extended: bool) -> list[str]:
    cfg = metrics["config"]
    hs = cfg["extended_horizons_s"] if extended else cfg["nuscenes_horizons_s"]
    avg = f"Avg{len(metrics['horizons_s'])}" if extended else "Avg"
    return [f"{h:g}s" for h in hs] + [avg]


def l2_collision_table(metrics: dict[str, Any], convention: str, extended: bool) -> str:
    """One L2 + collision table (ST-P3 grid rule, exact rule): nuScenes layout (1-3 s, Avg) or extended (4-6 s, Avg6)."""
    cols = _horizon_columns(metrics, extended)
    header = ["Planner"] + [f"L2 {c} (m)" for c in cols] \
        + [f"Col. {RULE_LABELS[mode]} {c} (%)" for mode in TABLE_RULES for c in cols]
    rows = []
    for name, m in metrics["planners"].items():
        row = [name] + [_fmt(m["l2_m"][convention][c]) for c in cols]
        for mode in TABLE_RULES:
            fig = m.get(f"collision_{mode}_pct")
            row += [_fmt(fig[convention][c]) if fig else "n/a" for c in cols]
        rows.append(row)
    layout = "Extended to the 6 s horizon" if extended else "nuScenes layout"
    return (f"**{layout} — {TABLE_CAPTIONS[convention]}; collision by the ST-P3 grid rule (as published) and by "
            "the exact rule (our default).**\n\n" + _table(header, rows))


def collision_rules_table(metrics: dict[str, Any], convention: str) -> str:
    """Collision rate of the greedy plan under every rule (ST-P3 grid, centre-in-box grid, exact), all horizons."""
    cols = _horizon_columns(metrics, False) + _horizon_columns(metrics, True)
    header = ["Planner", "Rule"] + [f"{c} (%)" for c in cols]
    rows = []
    for name, m in metrics["planners"].items():
        for mode in metrics["collision_modes"]:
            fig = m.get(f"collision_{mode}_pct")
            rows.append([name, RULE_LABELS[mode]] + [_fmt(fig[convention][c]) if fig else "n/a" for c in cols])
    what = "at t (UniAD convention)" if convention == "at_t" else "averaged up to t (ST-P3 / VAD convention)"
    return (f"**Collision by rule — rate {what}: ST-P3 grid rule (as published), centre-in-box grid rule "
            "(idealised, not ST-P3's), exact rule (our default).**\n\n" + _table(header, rows))


def offroad_table(metrics: dict[str, Any]) -> str:
    """Off-road rate of the greedy plan: over all valid waypoints, and at each horizon."""
    hs = [f"{h:g}s" for h in metrics["horizons_s"]]
    header = ["Planner", "All waypoints (%)"] + [f"{h} (%)" for h in hs]
    rows = [[name, _fmt(m["offroad_pct"]["all_waypoints"])] + [_fmt(m["offroad_pct"]["at_t"][h]) for h in hs]
            for name, m in metrics["planners"].items() if "offroad_pct" in m]
    return ("**Off-road — ego box centre outside the drivable area; rate over all valid waypoints, "
            "and rate at t.**\n\n" + _table(header, rows))


def multimodal_table(metrics: dict[str, Any]) -> str:
    """ADE/FDE of the greedy plan beside minADE_K, minFDE_K, miss rate and diversity of K samples."""
    k = metrics["config"]["num_samples"]
    thr = metrics["config"]["miss_threshold"]
    header = ["Planner", "ADE greedy (m)", "FDE 6s greedy (m)", f"minADE_{k} (m)", f"minFDE_{k} 6s (m)",
              f"Miss rate, minFDE_{k} > {thr:g} m (%)", "Endpoint spread (m)", "Primary-code entropy (bits)",
              "Primary codes used"]
    rows = []
    for name, m in metrics["planners"].items():
        mm = m["multimodal"]
        used = mm["primary_codes_used"]
        rows.append([name, _fmt(mm["ade_m"]), _fmt(mm["fde_m"]), _fmt(mm["min_ade_m"]), _fmt(mm["min_fde_m"]),
                     _fmt(mm["miss_rate_pct"]), _fmt(mm["endpoint_diversity_m"]),
                     _fmt(mm["primary_code_entropy_bits"]), "n/a" if used is None else str(used)])
    return (f"**Multimodality — K = {k} sampled plans per sample; ADE over all valid waypoints, FDE at 6 s; "
            "spread = mean pairwise endpoint distance; entropy of the sampled primary codes over the split.**\n\n"
            + _table(header, rows))


def ground_truth_table(metrics: dict[str, Any]) -> str:
    """How often the logged ego itself collides (those waypoints are excluded from the counts)."""
    hs = [f"{h:g}s" for h in metrics["horizons_s"]]
    gt = metrics["ground_truth"]
    rows = [[f"GT ego, {RULE_LABELS[mode]} rule"] + [_fmt(gt[f"collision_{mode}_pct"]["at_t"][h]) for h in hs]
            for mode in metrics["collision_modes"]]
    return (f"**Ground truth — collision rate at t of the logged ego (excluded from the planners' counts); "
            f"GT off-road {_fmt(gt['offroad_pct'])} % of valid waypoints.**\n\n"
            + _table(["Reference"] + [f"{h} (%)" for h in hs], rows))


def render_tables(metrics: dict[str, Any]) -> str:
    """Every table of the report, separated by blank lines; a seed group's spread rows (``eval.seeds``) under
    its runs' rows."""
    parts = [l2_collision_table(metrics, conv, ext) for ext in (False, True) for conv in ("at_t", "avg_up_to_t")]
    parts += [collision_rules_table(metrics, conv) for conv in ("at_t", "avg_up_to_t")]
    parts += [offroad_table(metrics), multimodal_table(metrics), ground_truth_table(metrics)]
    return with_seed_rows("\n\n".join(parts) + "\n", metrics["planners"])


def render_report(metrics: dict[str, Any], plots: list[str] = ()) -> str:
    """The whole report.md: what was evaluated, the conventions, every table, links to the plots."""
    lines = [
        "# Open-loop evaluation",
        "",
        f"Samples `{metrics['data']}`, split `{metrics['split']}`: {metrics['n_samples']} samples, "
        f"{metrics['n_valid_waypoints']} valid waypoints; {metrics['num_waypoints']} waypoints every "
        f"{metrics['waypoint_dt_s']:g} s in the ego frame at the anchor. L2 and collision are of the greedy plan.",
        "",
        "Planners: " + ", ".join(f"`{n}` ({m.get('kind', '?')}" + (f", run `{m['run']}`" if m.get("run") else "") + ")"
                                 for n, m in metrics["planners"].items()) + ".",
        "",
        "Conventions (definitions in METRICS.md):",
        "",
        *[f"- {text}." for text in metrics["conventions"].values()],
        *[f"- Collision, {text}; waypoints where the ground-truth ego itself collides are not counted, the "
          "denominator stays every valid sample." for text in metrics["collision_modes"].values()],
        f"- Avg = mean of the {', '.join(f'{h:g} s' for h in metrics['config']['nuscenes_horizons_s'])} columns; "
        f"Avg{len(metrics['horizons_s'])} = mean of all {len(metrics['horizons_s'])} horizons, in the table's convention.",
        "",
        render_tables(metrics),
    ]
    if plots:
        lines += ["## Plots", ""] + [f"![{p}](plots/{p})" for p in plots] + [""]
    return "\n".join(lines)
