"""Open-loop scoring (METRICS.md): what a samples split must hold (``check_eval_samples``), per-waypoint figures
of the logged ego (``ground_truth_records``) and of a planner's plans (``plan_records``) on one batch, and the
metrics aggregated from a planner's records (``aggregate``)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from drivebet.errors import ConfigError, DataError
from drivebet.samples import feature_names
from eval.metrics import (
    SceneRoads,
    ade_fde,
    average_up_to,
    code_entropy,
    collision_rate,
    collisions_centre_in_box,
    collisions_exact,
    collisions_stp3,
    displacement,
    endpoint_diversity,
    headings_from_deltas,
    horizon_indices,
    l2_at_t,
    masked_mean,
    offroad_flags,
)

if TYPE_CHECKING:
    from eval.open_loop import EvalConfig

MODES = ("stp3", "centre_in_box", "exact")   # collision rules, METRICS.md; metrics key collision_<mode>_pct
GRID_MODES = {"stp3": collisions_stp3, "centre_in_box": collisions_centre_in_box}   # the grid rules of MODES


@dataclass
class SampleSpec:
    """What the evaluation reads from a samples split, checked once: columns and waypoint times."""

    num_waypoints: int
    dt: float
    horizon_index: list[int]                # 0-based waypoint index of each cfg.horizons_s
    speed_column: int
    size_columns: tuple[int, int]           # ego_state columns of length, width



def check_eval_samples(arrays: dict[str, np.ndarray], manifest: dict[str, Any], where: str,
                       cfg: EvalConfig) -> SampleSpec:
    """Check that a loaded split holds what open-loop evaluation needs; DataError naming the field."""
    b, t = arrays["target"].shape[:2]
    expect = {"target": (b, t, 3), "target_mask": (b, t), "anchor_pose": (b, 3)}
    a = arrays["gt_boxes"].shape[1]
    expect.update(gt_boxes=(b, a, t, 5), gt_boxes_mask=(b, a, t))
    for key, shape in expect.items():
        if arrays[key].shape != shape:
            raise DataError(f"{where}: array '{key}' has shape {list(arrays[key].shape)}, expected {list(shape)}")
    hz = manifest.get("config", {}).get("observation", {}).get("future_hz")
    if hz is not None and abs(1.0 / float(hz) - cfg.waypoint_dt) > 1e-9:
        raise DataError(f"{where}: manifest field 'config.observation.future_hz' is {hz} "
                        f"(waypoints every {1.0 / float(hz)} s) but the evaluation expects waypoint_dt {cfg.waypoint_dt} s")
    if max(cfg.horizons_s) > t * cfg.waypoint_dt + 1e-9:
        raise DataError(f"{where}: array 'target' has {t} waypoints ({t * cfg.waypoint_dt} s), "
                        f"shorter than the {max(cfg.horizons_s)} s horizon")
    names = feature_names(manifest, "ego_state")
    if len(names) != arrays["ego_state"].shape[1]:
        raise DataError(f"{where}: array 'ego_state' has {arrays['ego_state'].shape[1]} columns but manifest "
                        f"field 'features.ego_state' names {len(names)}")
    for col in ("speed", "length", "width"):
        if col not in names:
            raise DataError(f"{where}: manifest field 'features.ego_state' has no '{col}' column (have {names})")
    sizes = np.asarray(arrays["ego_state"][:, [names.index("length"), names.index("width")]])
    if len(sizes) and not (sizes > 0).all():
        row = int(np.argwhere(~(sizes > 0))[0, 0])
        raise DataError(f"{where}: array 'ego_state' columns length/width must be > 0, sample {row} has {sizes[row].tolist()}")
    scene = np.asarray(arrays["scene_index"])
    n_scenes = len(manifest["scenes"])
    if len(scene) and (scene.min() < 0 or scene.max() >= n_scenes):
        raise DataError(f"{where}: array 'scene_index' holds {int(scene.min())}..{int(scene.max())}, "
                        f"outside manifest field 'scenes' ({n_scenes} scenes)")
    try:
        index = horizon_indices(cfg.horizons_s, cfg.waypoint_dt, t)
    except ConfigError as e:
        raise DataError(f"{where}: {e}") from None
    return SampleSpec(num_waypoints=t, dt=cfg.waypoint_dt, horizon_index=index,
                      speed_column=names.index("speed"),
                      size_columns=(names.index("length"), names.index("width")))


def ground_truth_records(batch: dict[str, np.ndarray], spec: SampleSpec, cfg: EvalConfig,
                         roads: SceneRoads | dict | None, modes: tuple[str, ...] = MODES) -> dict[str, np.ndarray]:
    """Planner-independent per-waypoint figures of one batch: validity, GT-ego collisions, GT off-road."""
    valid = np.asarray(batch["target_mask"], dtype=bool)
    target = np.asarray(batch["target"])
    out = {"valid": valid}
    size = np.asarray(batch["ego_state"])[:, list(spec.size_columns)]
    for mode in GRID_MODES:
        if mode in modes:
            out[f"gt_{mode}"] = _grid_collisions(mode, target[..., :2], batch, size, cfg, valid)
    if "exact" in modes:
        # the logged ego box has its logged heading; only plans need headings from their deltas
        out["gt_exact"] = collisions_exact(target[..., :2], target[..., 2], size, batch["gt_boxes"],
                                           batch["gt_boxes_mask"], valid)
    if roads is not None:
        out["gt_offroad"] = offroad_flags(target[..., :2], batch["anchor_pose"], batch["scene_index"], roads) & valid
    return out


def _grid_collisions(mode: str, xy: np.ndarray, batch: dict[str, np.ndarray], own_size: np.ndarray,
                     cfg: EvalConfig, valid: np.ndarray) -> np.ndarray:
    g = cfg.grid
    size = own_size if g.own_size else (g.ego_length, g.ego_width)
    return GRID_MODES[mode](xy, batch["gt_boxes"], batch["gt_boxes_mask"], g.bev, size, g.offset, valid)


def plan_records(greedy: np.ndarray, sampled: np.ndarray, codes: np.ndarray | None, batch: dict[str, np.ndarray],
                 spec: SampleSpec, cfg: EvalConfig, roads: SceneRoads | dict | None,
                 modes: tuple[str, ...] = MODES) -> dict[str, np.ndarray]:
    """Per-sample figures of one planner on one batch.

    greedy (B, T, 3) and sampled (B, S, T, 3) ego-frame plans, codes (B, S, Nq) or None.
    Returns (B, T) ``dist``, ``col_<mode>`` per collision rule in ``modes``, ``offroad`` (with roads),
    (B,) ``ade``, ``fde`` (greedy), ``min_ade``, ``min_fde``, ``diversity``, and (B, S)
    ``primary`` codes when the planner has codes.
    """
    valid = np.asarray(batch["target_mask"], dtype=bool)
    target = np.asarray(batch["target"])
    size = np.asarray(batch["ego_state"])[:, list(spec.size_columns)]
    out = {"dist": displacement(greedy, target)}
    for mode in GRID_MODES:
        if mode in modes:
            out[f"col_{mode}"] = _grid_collisions(mode, greedy[..., :2], batch, size, cfg, valid)
    if "exact" in modes:
        yaw = headings_from_deltas(greedy[..., :2], cfg.exact.min_step)
        out["col_exact"] = collisions_exact(greedy[..., :2], yaw, size, batch["gt_boxes"], batch["gt_boxes_mask"], valid)
    if roads is not None:
        out["offroad"] = offroad_flags(greedy[..., :2], batch["anchor_pose"], batch["scene_index"], roads) & valid
    ade, fde = ade_fde(greedy[:, None], target, valid)
    out["ade"], out["fde"] = ade[:, 0], fde[:, 0]
    ade_k, fde_k = ade_fde(sampled, target, valid)
    out["min_ade"], out["min_fde"] = ade_k.min(axis=1), fde_k.min(axis=1)
    out["diversity"] = endpoint_diversity(sampled)
    if codes is not None:
        out["primary"] = np.asarray(codes)[..., 0]
    return out


def horizon_figures(per_waypoint: np.ndarray, spec: SampleSpec, cfg: EvalConfig) -> dict[str, dict[str, float]]:
    """(T,) per-waypoint figure -> both conventions at every horizon, plus Avg (nuScenes horizons) and Avg6."""
    n_nus = len(cfg.nuscenes_horizons_s)
    out: dict[str, dict[str, float]] = {}
    for conv, series in (("at_t", per_waypoint), ("avg_up_to_t", average_up_to(per_waypoint))):
        vals = [float(series[i]) for i in spec.horizon_index]
        row = {f"{h:g}s": v for h, v in zip(cfg.horizons_s, vals, strict=True)}
        row["Avg"] = mean_finite(vals[:n_nus])
        row[f"Avg{len(vals):d}"] = mean_finite(vals)
        out[conv] = row
    out["per_waypoint"] = [float(x) for x in per_waypoint]
    return out


def mean_finite(values: Any) -> float:
    """Mean of the finite entries (NaN marks "no valid sample"); NaN when there are none."""
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else float("nan")


def rate_pct(flags: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """(B, T) flags over valid waypoints -> (T,) rate in %."""
    return 100.0 * masked_mean(flags.astype(np.float64), valid, axis=0)


def aggregate(rec: dict[str, np.ndarray], gt: dict[str, np.ndarray], spec: SampleSpec, cfg: EvalConfig) -> dict[str, Any]:
    """Concatenated per-sample records of one planner (+ the GT records) -> that planner's metrics."""
    valid = gt["valid"]
    out: dict[str, Any] = {"l2_m": horizon_figures(l2_at_t(rec["dist"], valid), spec, cfg)}
    for mode in MODES:
        if f"col_{mode}" in rec:
            rate = collision_rate(rec[f"col_{mode}"], gt[f"gt_{mode}"], valid)
            out[f"collision_{mode}_pct"] = horizon_figures(rate, spec, cfg)
    if "offroad" in rec:
        per_wp = rate_pct(rec["offroad"], valid)
        out["offroad_pct"] = {"all_waypoints": 100.0 * mean_finite(rec["offroad"][valid]),
                              **horizon_figures(per_wp, spec, cfg)}
    fde_ok = np.isfinite(rec["min_fde"])
    mm = {
        "K": int(cfg.num_samples),
        "ade_m": mean_finite(rec["ade"]), "fde_m": mean_finite(rec["fde"]),
        "min_ade_m": mean_finite(rec["min_ade"]), "min_fde_m": mean_finite(rec["min_fde"]),
        "miss_rate_pct": 100.0 * mean_finite(np.where(fde_ok, rec["min_fde"] > cfg.miss_threshold, np.nan)),
        "miss_threshold_m": cfg.miss_threshold,
        "endpoint_diversity_m": mean_finite(rec["diversity"]),
        "primary_code_entropy_bits": code_entropy(rec["primary"]) if "primary" in rec else None,
        "primary_codes_used": int(len(np.unique(rec["primary"]))) if "primary" in rec else None,
        "n_ade": int(np.isfinite(rec["ade"]).sum()), "n_fde": int(fde_ok.sum()),
    }
    out["multimodal"] = mm
    return out

