"""Normalisation with the train split's statistics (``manifest["stats"]``), and the layout check.

Inputs and targets are standardised per feature: ``(x - mean) / std``. Absent history steps
and absent object slots are set to 0 after standardising, so they carry no value the model
could mistake for a real one; the masks travel alongside.

The optional observation arrays (``OPTIONAL_STATS``: lane points ahead, neighbour gaps) are
standardised per position like the target (stats of shape ``array.shape[1:]``: each lane point,
each neighbour slot has its own mean and std) and zeroed where their mask is False. A run's
stats hold them only when it was trained with them; the Normalizer then passes them on, and
otherwise leaves them out of what it returns (the model has no input for them).
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from drivebet.errors import DataError
from drivebet.observation import ObservationConfig

STAT_KEYS = ("ego_history", "ego_state", "objects", "target")
# optional observation array -> its mask; stats per position (shape array.shape[1:])
OPTIONAL_STATS = {"lanes_ahead": "lanes_ahead_mask", "neighbours": "neighbours_mask"}
# observation arrays whose last-axis columns the manifest names (one name per feature)
FEATURE_KEYS = ("ego_history", "ego_state", "objects")


CV_KEY = "target_cv"  # stats of target minus the constant-velocity chunk (runs with rvq.residual: cv)


def stat_keys(stats: dict[str, Any]) -> tuple[str, ...]:
    """The keys of ``stats`` a run keeps: ``STAT_KEYS``, the optional arrays it has stats for and ``CV_KEY``."""
    return STAT_KEYS + tuple(k for k in (*OPTIONAL_STATS, CV_KEY) if k in stats)


def optional_keys(arrays: dict[str, Any]) -> tuple[str, ...]:
    """The optional observation arrays (``OPTIONAL_STATS`` keys) present in ``arrays``."""
    return tuple(k for k in OPTIONAL_STATS if k in arrays)


class Normalizer:
    """Per-feature standardisation of observations and the (T, 3) target chunk."""

    def __init__(self, stats: dict[str, Any], cv_times: np.ndarray | None = None) -> None:
        """``cv_times`` (T,) s: the target is normalised relative to the ego's constant-velocity chunk at those
        waypoint times (``target`` / ``untarget`` then need the ego speed); None: the target itself."""
        self.cv_times = None if cv_times is None else torch.tensor(np.asarray(cv_times, np.float32))
        if cv_times is not None and CV_KEY not in stats:
            raise DataError(f"normalisation stats: missing entry '{CV_KEY}' (a run planning relative to constant "
                            "velocity stores the statistics of the target minus the constant-velocity chunk)")
        missing = [k for k in STAT_KEYS if k not in stats]
        if missing:
            raise DataError(f"normalisation stats: missing entry '{missing[0]}' (need {list(STAT_KEYS)})")
        keys = stat_keys(stats)
        self.stats = {k: {"mean": stats[k]["mean"], "std": stats[k]["std"]} for k in keys}
        self.mean = {k: torch.tensor(np.asarray(stats[k]["mean"], np.float32)) for k in keys}
        self.std = {k: torch.tensor(np.maximum(np.asarray(stats[k]["std"], np.float32), 1e-3)) for k in keys}

    def observation(self, obs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """Raw observation tensors -> normalised ones (same keys and shapes; masks as bool). Optional
        arrays are kept when both ``obs`` and the stats have them, else dropped."""
        hist_mask = obs["ego_history_mask"].bool()
        obj_mask = obs["objects_mask"].bool()
        hist = (obs["ego_history"] - self.mean["ego_history"]) / self.std["ego_history"]  # (B, H, Fh)
        objs = (obs["objects"] - self.mean["objects"]) / self.std["objects"]              # (B, K, Fo)
        extra = {}
        for key, mkey in OPTIONAL_STATS.items():
            if key in self.mean and key in obs:
                mask = obs[mkey].bool()
                extra[key] = (obs[key] - self.mean[key]) / self.std[key] * mask[..., None]
                extra[mkey] = mask
        return {
            "ego_history": hist * hist_mask[..., None],
            "ego_history_mask": hist_mask,
            "ego_state": (obs["ego_state"] - self.mean["ego_state"]) / self.std["ego_state"],
            "objects": objs * obj_mask[..., None],
            "objects_mask": obj_mask,
            "command": obs["command"].long(),
            **extra,
        }

    def _base(self, like: torch.Tensor, speed: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(offset, scale) a chunk shaped like ``like`` (B, ..., T, 3) is normalised with: the target's mean and
        std, or with ``cv_times`` the constant-velocity chunk of each of the B ego speeds ``speed`` (B,) m/s
        plus the residual's mean, and the residual's std."""
        if self.cv_times is None:
            return self.mean["target"], self.std["target"]
        if speed is None:
            raise ValueError("this normaliser plans relative to constant velocity: pass the ego speed")
        return cv_chunk(speed.to(like.dtype), self.cv_times, like.dim()) + self.mean[CV_KEY], self.std[CV_KEY]

    def target(self, target: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, 3) ego-frame x, y, yaw -> normalised (``speed`` (B,): the ego speed, with ``cv_times``)."""
        offset, scale = self._base(target, speed)
        return (target - offset) / scale

    def untarget(self, target_norm: torch.Tensor, speed: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised (B, ..., T, 3) -> ego-frame x (m), y (m), yaw (rad) (``speed`` as in ``target``)."""
        offset, scale = self._base(target_norm, speed)
        return target_norm * scale + offset


def cv_chunk(speed: torch.Tensor, times: torch.Tensor, dim: int = 3) -> torch.Tensor:
    """Ego-frame constant-velocity chunks x = speed * t, y = 0, yaw = 0: speed (B,), times (T,) ->
    (B, 1 x (dim - 3), T, 3)."""
    v = speed.reshape(-1, *([1] * (dim - 2)))                                  # (B, 1.., 1)
    x = v * times.to(speed.dtype)                                              # (B, 1.., T)
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)


def cv_residual_stats(target: np.ndarray, mask: np.ndarray, speed: np.ndarray, times: np.ndarray) -> dict[str, Any]:
    """Mean and std (T, 3) over the valid waypoints of target (N, T, 3) minus the constant-velocity chunk."""
    r = target.astype(np.float64)                                              # (N, T, 3), a copy
    r[..., 0] -= speed.astype(np.float64)[:, None] * np.asarray(times, np.float64)
    w = mask.astype(np.float64)[..., None]                                     # (N, T, 1)
    n = np.maximum(w.sum(0), 1.0)
    mean = (r * w).sum(0) / n
    std = np.sqrt((((r - mean) ** 2) * w).sum(0) / n)
    return {"mean": mean.tolist(), "std": std.tolist()}


def cv_times(cfg: Any, dims: dict[str, int], observation: dict[str, Any] | None) -> np.ndarray | None:
    """The waypoint times (T,) s a VQ-BeT run with ``rvq.residual: cv`` plans against (None otherwise), from
    the run's horizon and its samples' observation config (``future_hz``; the builder's default if none)."""
    if cfg.model != "vqbet" or cfg.rvq.residual != "cv":
        return None
    hz = float((observation or {}).get("future_hz", ObservationConfig.future_hz))
    return np.arange(1, dims["horizon"] + 1, dtype=np.float64) / hz


def feature_dims(arrays: dict[str, np.ndarray]) -> dict[str, int]:
    """The sizes a model is built for, read from observation/target arrays (any batch size)."""
    return {
        "history": int(arrays["ego_history"].shape[1]),
        "history_features": int(arrays["ego_history"].shape[2]),
        "ego_features": int(arrays["ego_state"].shape[1]),
        "objects": int(arrays["objects"].shape[1]),
        "object_features": int(arrays["objects"].shape[2]),
        "horizon": int(arrays["target"].shape[1]) if "target" in arrays else -1,
        **({"lane_rows": int(arrays["lanes_ahead"].shape[1]), "lane_points": int(arrays["lanes_ahead"].shape[2])}
           if "lanes_ahead" in arrays else {}),
        **({"neighbour_slots": int(arrays["neighbours"].shape[1]),
            "neighbour_features": int(arrays["neighbours"].shape[2])} if "neighbours" in arrays else {}),
    }


def check_layout(manifest: dict[str, Any], arrays: dict[str, np.ndarray], where: str) -> dict[str, list[str]]:
    """Check that the manifest names one column per feature of each array; return the names.

    Returns ``{key: [feature name, ...]}`` for ego_history, ego_state, objects and the optional
    arrays present.
    """
    names: dict[str, list[str]] = {}
    for key in FEATURE_KEYS + optional_keys(arrays):
        if key not in manifest.get("features", {}):
            raise DataError(f"{where}: manifest field 'features.{key}' is missing")
        names[key] = [str(f["name"]) for f in manifest["features"][key]]
        width = arrays[key].shape[-1]
        if len(names[key]) != width:
            raise DataError(f"{where}: array '{key}' has {width} features but manifest 'features.{key}' "
                            f"names {len(names[key])}")
    for key in STAT_KEYS + optional_keys(arrays):
        if key not in manifest["stats"]:
            raise DataError(f"{where}: manifest field 'stats.{key}' is missing")
        mean = np.asarray(manifest["stats"][key]["mean"])
        want = arrays[key].shape[1:] if key == "target" or key in OPTIONAL_STATS else arrays[key].shape[-1:]
        if mean.shape != tuple(want):
            raise DataError(f"{where}: manifest 'stats.{key}.mean' has shape {list(mean.shape)}, "
                            f"array '{key}' needs {list(want)}")
    return names


def compare_layout(have: dict[str, Any], want: dict[str, Any], where: str, against: str) -> None:
    """Raise DataError naming the first feature dim or name in ``have`` that differs from ``want``."""
    for key in sorted(set(have) | set(want)):
        if have.get(key) != want.get(key):
            raise DataError(f"{where}: feature layout '{key}' is {have.get(key)!r} but {against} "
                            f"was built for {want.get(key)!r}")
