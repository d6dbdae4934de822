"""What a samples folder covers: ``drivebet data inspect SAMPLES --coverage OUT.png``.

Per sample, read from the observation itself (what the planner sees), so it holds for any source:
ego speed, the in-lane leader's bumper gap and time to collision (``neighbours`` slot ``ego_ahead``:
gap / closing speed; TTC = gap / closing where closing > 0, else none), the lane count (``ego_state``
``n_lanes``), and hazard flags: a truck in view, a stopped object in view (ground speed < 1 m/s: the
relative velocity of ``objects`` plus the ego's own), a closing leader under 3 s TTC.
Per scene (weighted by its samples), from the scene log's generator record: the road (straight /
curved / on-ramp / off-ramp / merge / lane drop, SUMO's drawn network or highway-env's env id) and the
scripted traffic events it was recorded with (forced cut-ins, hard braking).
"""

from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from drivebet.samples import SPLITS, load_samples, read_manifest
from drivebet.scenelog import manifest_scene_metas

SPEED_BINS = np.arange(0.0, 42.5, 2.5)                     # m/s
GAP_BINS = np.array([0, 5, 10, 15, 20, 30, 40, 60, 80, 100], dtype=float)  # m
TTC_BINS = np.array([0, 1, 2, 3, 4, 6, 8, 10, 15, 20], dtype=float)     # s (closing leaders only)
STOPPED_MPS = 1.0
CLOSE_TTC_S = 3.0
ENV_ROADS = {"merge-v0": "merge", "drivebet-lane-drop-v0": "lane drop"}


def _literal(value: Any) -> Any:
    """scenes.json keeps generator records as dicts or as their Python repr strings."""
    if isinstance(value, str):
        try:
            return ast.literal_eval(value)
        except (ValueError, SyntaxError):
            return value
    return value


def scene_tags(meta: Any) -> list[str]:
    """Road and event tags of one scene from its generator record (empty where it says nothing)."""
    gen = {k: _literal(v) for k, v in (meta.generator or {}).items()}
    tags = []
    net = gen.get("network")
    if isinstance(net, dict) and not isinstance(net.get("lanes"), list):        # SUMO: the drawn network
        tags.append("curved" if float(net.get("curvature", 0.0)) > 0 else "straight")
        tags += [name for name in ("on_ramp", "off_ramp") if net.get(name) is True]
    cfg = gen.get("config")
    if isinstance(cfg, dict) and "env_id" in cfg:                             # highway-env recordings
        tags.append(ENV_ROADS.get(cfg["env_id"], "straight"))
        cut = cfg.get("cut_in") or {}
        tags += [name for key, name in (("forced_per_min", "cut-ins"), ("brake_per_min", "hard braking"))
                 if float(cut.get(key) or 0.0) > 0]
    return [t.replace("_", "-") for t in tags]


def _sample_arrays(folder: Path, manifest: dict[str, Any]) -> dict[str, np.ndarray]:
    keys = ["ego_state", "objects", "objects_mask", "scene_index"]
    if "neighbours" in manifest["features"]:
        keys += ["neighbours", "neighbours_mask"]
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    for split in SPLITS:
        if split in manifest["splits"]:
            a = load_samples(folder, split, keys=tuple(keys), mmap=True)
            for k in keys:
                parts[k].append(np.asarray(a[k]))
    return {k: np.concatenate(v) for k, v in parts.items()}


def _names(manifest: dict[str, Any], key: str) -> list[str]:
    return [f["name"] for f in manifest["features"][key]]


def sample_coverage(arrays: dict[str, np.ndarray], manifest: dict[str, Any]) -> dict[str, np.ndarray]:
    """Per-sample speed, lane count, leader gap / TTC (NaN where none) and hazard flags."""
    st, ego = arrays["ego_state"], _names(manifest, "ego_state")
    speed = st[:, ego.index("speed")].astype(np.float64)
    obj, om, on = arrays["objects"], arrays["objects_mask"], _names(manifest, "objects")
    ground = np.hypot(obj[..., on.index("vx")] + speed[:, None], obj[..., on.index("vy")])
    out = {"speed": speed, "n_lanes": np.rint(st[:, ego.index("n_lanes")]).astype(np.int64),
           "truck in view": (om & (obj[..., on.index("is_truck")] > 0.5)).any(axis=1),
           "stopped object in view": (om & (ground < STOPPED_MPS)).any(axis=1)}
    gap = np.full(len(speed), np.nan)
    ttc = np.full(len(speed), np.nan)
    if "neighbours" in arrays:
        lead, filled = arrays["neighbours"][:, 0], arrays["neighbours_mask"][:, 0]
        gap[filled] = lead[filled, 0]
        closing = filled & (lead[:, 1] > 0)
        ttc[closing] = np.maximum(lead[closing, 0], 0.0) / lead[closing, 1]
    out["leader gap"], out["leader ttc"] = gap, ttc
    out[f"leader ttc < {CLOSE_TTC_S:g} s"] = ttc < CLOSE_TTC_S
    return out


def coverage(folder: Path) -> dict[str, Any]:
    """Histograms and shares of what ``folder``'s samples cover (see module docstring)."""
    folder = Path(folder)
    manifest = read_manifest(folder)
    arrays = _sample_arrays(folder, manifest)
    per = sample_coverage(arrays, manifest)
    n = len(per["speed"])
    tags = [[scene.get("source", "?")] + (scene_tags(meta) if meta is not None else ["log not found"])
            for scene, meta in zip(manifest["scenes"], manifest_scene_metas(manifest["scenes"]), strict=True)]
    per_scene = np.bincount(arrays["scene_index"], minlength=len(tags))
    scene_share = Counter()
    for t, count in zip(tags, per_scene, strict=True):
        scene_share.update({tag: int(count) for tag in t})
    flags = [k for k, v in per.items() if v.dtype == bool]
    return {
        "samples": n,
        "speed": np.histogram(per["speed"], SPEED_BINS)[0],
        "leader gap": np.histogram(per["leader gap"][np.isfinite(per["leader gap"])], GAP_BINS)[0],
        "leader ttc": np.histogram(per["leader ttc"][np.isfinite(per["leader ttc"])], TTC_BINS)[0],
        "no leader": int(np.isnan(per["leader gap"]).sum()), "leader not closing": int(
            (np.isfinite(per["leader gap"]) & np.isnan(per["leader ttc"])).sum()),
        "lanes": dict(sorted(Counter(per["n_lanes"].tolist()).items())),
        "flags": {k: int(per[k].sum()) for k in flags},
        "scenes": dict(scene_share.most_common()),
        "has_neighbours": "neighbours" in arrays,
    }


def _pct(count: int, n: int) -> str:
    return f"{100.0 * count / max(n, 1):.1f} %"


def print_coverage(c: dict[str, Any]) -> None:
    n = c["samples"]
    print(f"coverage of {n} samples (share of samples):")
    lo, hi = SPEED_BINS[np.flatnonzero(c["speed"])[[0, -1]]] if c["speed"].any() else (0.0, 0.0)
    print(f"  ego speed {lo:g}-{hi + 2.5:g} m/s: " + "  ".join(
        f"{a:g}-{a + 2.5:g} {_pct(k, n)}" for a, k in zip(SPEED_BINS, c["speed"], strict=False) if k))
    print("  lanes: " + "  ".join(f"{k} {_pct(v, n)}" for k, v in c["lanes"].items()))
    if c["has_neighbours"]:
        print(f"  leader: none {_pct(c['no leader'], n)}, not closing {_pct(c['leader not closing'], n)}; gap m: "
              + "  ".join(f"{a:g}-{b:g} {_pct(k, n)}" for a, b, k in zip(GAP_BINS, GAP_BINS[1:], c["leader gap"],
                                                                           strict=False) if k))
        print("  leader TTC s (closing): " + "  ".join(
            f"{a:g}-{b:g} {_pct(k, n)}" for a, b, k in zip(TTC_BINS, TTC_BINS[1:], c["leader ttc"], strict=False)
            if k))
    else:
        print("  leader gap / TTC: unknown (samples built without observation.neighbours)")
    print("  hazards in view: " + "  ".join(f"{k} {_pct(v, n)}" for k, v in c["flags"].items()))
    print("  scenes (road, events): " + "  ".join(f"{k} {_pct(v, n)}" for k, v in c["scenes"].items()))


def plot_coverage(c: dict[str, Any], out: str | Path, title: str = "") -> Path:
    """Six panels: speed, leader gap, leader TTC, lane count, hazard flags, scene tags (share of samples, %)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = max(c["samples"], 1)
    fig, ax = plt.subplots(2, 3, figsize=(15, 7.5))
    for a, key, bins, unit in ((ax[0, 0], "speed", SPEED_BINS, "ego speed (m/s)"),
                               (ax[0, 1], "leader gap", GAP_BINS, "in-lane leader gap (m)"),
                               (ax[0, 2], "leader ttc", TTC_BINS, "leader TTC, closing only (s)")):
        a.bar(bins[:-1], 100.0 * c[key] / n, width=np.diff(bins), align="edge", edgecolor="k")
        a.set_xlabel(unit)
        a.set_ylabel("% of samples")
    bars = ((ax[1, 0], {str(k): v for k, v in c["lanes"].items()}, "lane count"),
            (ax[1, 1], c["flags"], "in view"), (ax[1, 2], c["scenes"], "scene road / events"))
    for a, counts, label in bars:
        names = list(counts)
        a.barh(names, [100.0 * counts[k] / n for k in names], edgecolor="k")
        a.set_xlabel("% of samples")
        a.set_title(label)
        a.invert_yaxis()
    fig.suptitle(title or f"coverage of {c['samples']} samples")
    fig.tight_layout()
    out = Path(out)
    tmp = out.with_name(out.name + ".tmp.png")
    fig.savefig(tmp, dpi=80)
    plt.close(fig)
    tmp.replace(out)
    return out
