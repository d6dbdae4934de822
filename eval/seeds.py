"""The spread over a seed group's runs, for every report with one row per planner.

A seed group named on ``--planner`` (``eval.planner_spec``) becomes one planner per run, labelled ``NAME#S``.
``seed_groups`` finds the groups among a report's labels; each report then adds

- to its metrics JSON, ``seed_groups``: ``{NAME: {"labels": [NAME#S, ...], METRIC: {"mean", "min", "max"}}}``
  (``group_figures``), METRIC the dotted path of every number its planners' entries share (lists, such as
  per-episode records, are not summarised);
- to every markdown table that has a row for each of the group's runs, the row ``NAME (N seeds)`` after the
  table's last row (``with_seed_rows``). Each figure in a cell becomes ``mean [min, max]`` of the runs' rows as
  printed, with the rows' decimals (one more for the mean of whole numbers); a ``[lo, hi]`` interval printed
  beside a run's figure (a Wilson interval) is left out, as the range over the seeds takes its place; a cell
  whose runs print different words (``n/a`` beside a figure) reads ``n/a (differs by seed)``.

Reports without a group are unchanged.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from typing import Any

SEED_MARK = "#"
NOTE = ("Rows `NAME (N seeds)`: each figure is the mean [min, max] over the seed runs' rows `NAME#S` as printed "
        "above (a printed interval is replaced by that range).")
DIFFERS = "n/a (differs by seed)"
_SEED_LABEL = re.compile(r"(?P<group>.+)#(?P<seed>\d+)")
_FIGURE = re.compile(r"(?<![\w.])(?P<num>-?\d+(?:\.\d+)?)(?P<unit>%?)(?![\w.])")
_INTERVAL = re.compile(r"\s*\[[^\]]*\]")


def seed_groups(labels: Iterable[str]) -> dict[str, list[str]]:
    """Group name -> its members' labels (``NAME#S``, in the order given), for every group among ``labels``."""
    groups: dict[str, list[str]] = {}
    for label in labels:
        m = _SEED_LABEL.fullmatch(label)
        if m:
            groups.setdefault(m["group"], []).append(label)
    return groups


def spread(values: list[float]) -> dict[str, float]:
    """``{"mean", "min", "max"}`` of ``values`` (at least one)."""
    return {"mean": math.fsum(values) / len(values), "min": min(values), "max": max(values)}


def _numbers(entry: Any, prefix: str = "") -> dict[str, float]:
    """Dotted path -> value of every finite int or float in nested dicts (not bools, not inside lists)."""
    if isinstance(entry, dict):
        return {k: v for key, sub in entry.items() for k, v in _numbers(sub, f"{prefix}{key}.").items()}
    if isinstance(entry, (int, float)) and not isinstance(entry, bool) and math.isfinite(entry):
        return {prefix[:-1]: entry}
    return {}


def group_figures(entries: dict[str, Any], groups: dict[str, list[str]]) -> dict[str, dict[str, Any]]:
    """The metrics JSON's ``seed_groups`` entry: for each group, its labels and the spread of every number
    that each member's entry (``entries[label]``: its figures, nested dicts) holds at the same path."""
    out = {}
    for name, labels in groups.items():
        per_run = [_numbers(entries[label]) for label in labels]
        shared = [k for k in per_run[0] if all(k in run for run in per_run[1:])]
        out[name] = {"labels": list(labels), **{k: spread([run[k] for run in per_run]) for k in shared}}
    return out


def with_seed_figures(metrics: dict[str, Any], entries: dict[str, Any]) -> dict[str, Any]:
    """``metrics`` with ``seed_groups`` (``group_figures`` of ``entries``, label -> figures) added when the
    labels hold a group; ``metrics`` itself otherwise."""
    groups = seed_groups(entries)
    return {**metrics, "seed_groups": group_figures(entries, groups)} if groups else metrics


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip()[1:-1].split("|")]


def _decimals(text: str) -> int:
    return len(text.partition(".")[2])


def spread_cell(texts: list[str]) -> str:
    """One cell of a group's row from its runs' cells (see the module docstring): ``"1.20 [1.00, 1.40]"``."""
    if all(t == texts[0] for t in texts) and not _FIGURE.search(texts[0]):
        return texts[0]
    texts = [_INTERVAL.sub("", t) for t in texts]
    shapes = [_FIGURE.sub("#", t) for t in texts]
    if any(s != shapes[0] for s in shapes):
        return DIFFERS
    figures = [list(_FIGURE.finditer(t)) for t in texts]
    pieces = []
    for k, first in enumerate(figures[0]):
        nums = [f[k]["num"] for f in figures]
        digits = max(_decimals(n) for n in nums)
        s = spread([float(n) for n in nums])
        unit = first["unit"]
        pieces.append(f"{s['mean']:.{digits or 1}f}{unit} [{s['min']:.{digits}f}, {s['max']:.{digits}f}]")
    parts = _FIGURE.split(texts[0])[::3]                       # the text around the figures
    return "".join(p + q for p, q in zip(parts, [*pieces, ""], strict=True))


def group_rows(rows: list[list[str]], groups: dict[str, list[str]]) -> list[list[str]]:
    """The rows to add under a table's ``rows`` (cells, first cell the planner): for every group whose each
    run has the same number of rows there, that many rows ``NAME (N seeds)`` (the i-th from each run's i-th)."""
    added = []
    for name, labels in groups.items():
        runs = [[r for r in rows if r and r[0] == label] for label in labels]
        if not runs[0] or any(len(r) != len(runs[0]) for r in runs):
            continue
        title = f"{name} ({len(labels)} seed{'s' if len(labels) > 1 else ''})"
        for same in zip(*runs, strict=True):
            width = min(len(r) for r in same)
            added.append([title] + [spread_cell([r[j] for r in same]) for j in range(1, width)])
    return added


def with_seed_rows(markdown: str, labels: Iterable[str]) -> str:
    """``markdown`` with every table's group rows (``group_rows``) after its last row, and ``NOTE`` once after
    the first table that got any; unchanged when ``labels`` (the report's planners) hold no seed group."""
    groups = seed_groups(labels)
    if not groups:
        return markdown
    lines, out, noted = markdown.split("\n"), [], False
    i = 0
    while i < len(lines):
        if not lines[i].lstrip().startswith("|"):
            out.append(lines[i])
            i += 1
            continue
        end = i
        while end < len(lines) and lines[end].lstrip().startswith("|"):
            end += 1
        table = lines[i:end]
        added = group_rows([_cells(line) for line in table[2:]], groups)
        out += table + ["| " + " | ".join(r) + " |" for r in added]
        if added and not noted:
            out += ["", NOTE]
            noted = True
        i = end
    return "\n".join(out)
