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
from drivebet.observation import EGO_STATE_FEATURES, ObservationConfig

STAT_KEYS = ("ego_history", "ego_state", "objects", "target")
# optional observation array -> its mask; stats per position (shape array.shape[1:])
OPTIONAL_STATS = {"lanes_ahead": "lanes_ahead_mask", "neighbours": "neighbours_mask"}
# observation arrays whose last-axis columns the manifest names (one name per feature)
FEATURE_KEYS = ("ego_history", "ego_state", "objects")


CV_KEY = "target_cv"  # stats of target minus the constant-velocity chunk (runs with rvq.residual: cv)
# stats of the target in the ego's lane frame (rvq.frame: lane), without / with the constant-velocity residual
LANE_KEY, LANE_CV_KEY = "target_lane", "target_lane_cv"
PLAN_KEYS = (CV_KEY, LANE_KEY, LANE_CV_KEY)
_EGO = {name: i for i, (name, _) in enumerate(EGO_STATE_FEATURES)}
SPEED, LANE_LATERAL, LANE_YAW = _EGO["speed"], _EGO["lane_lateral"], _EGO["lane_yaw"]


def plan_key(cv: bool, frame: str) -> str:
    """The stats entry a run's target is standardised with: ``target`` (ego frame, the chunk itself) or one of
    ``PLAN_KEYS``, which training computes from the train split (``plan_stats``) and stores in the run.
    ``frame`` is "ego" or "lane" (``RVQConfig`` checks it)."""
    return "target" + ("_lane" if frame == "lane" else "") + ("_cv" if cv else "")


def stat_keys(stats: dict[str, Any]) -> tuple[str, ...]:
    """The keys of ``stats`` a run keeps: ``STAT_KEYS``, the optional arrays and the ``PLAN_KEYS`` it has."""
    return STAT_KEYS + tuple(k for k in (*OPTIONAL_STATS, *PLAN_KEYS) if k in stats)


def optional_keys(arrays: dict[str, Any]) -> tuple[str, ...]:
    """The optional observation arrays (``OPTIONAL_STATS`` keys) present in ``arrays``."""
    return tuple(k for k in OPTIONAL_STATS if k in arrays)


class Normalizer:
    """Per-feature standardisation of observations and the (T, 3) target chunk."""

    def __init__(self, stats: dict[str, Any], cv_times: np.ndarray | None = None, frame: str = "ego") -> None:
        """``cv_times`` (T,) s: the target is normalised relative to the ego's constant-velocity chunk at those
        waypoint times; ``frame`` "lane": the target is first turned into the ego's lane frame (``to_lane_frame``).
        Either way ``target`` / ``untarget`` then need the raw ego state; defaults: the ego-frame chunk itself."""
        self.cv_times = None if cv_times is None else torch.tensor(np.asarray(cv_times, np.float32))
        self.frame = frame
        self.key = plan_key(cv_times is not None, frame)
        missing = [k for k in STAT_KEYS if k not in stats]
        if missing:
            raise DataError(f"normalisation stats: missing entry '{missing[0]}' (need {list(STAT_KEYS)})")
        if self.key not in stats:
            how = " and ".join(w for w, on in (("relative to constant velocity", cv_times is not None),
                                                ("in the lane frame", frame == "lane")) if on)
            raise DataError(f"normalisation stats: missing entry '{self.key}' (a run planning {how} stores the "
                            "statistics of its target as its model sees it)")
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

    def _base(self, like: torch.Tensor, ego_state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """(offset, scale) a chunk shaped like ``like`` (B, ..., T, 3), in the run's frame, is standardised with:
        the stats entry's mean and std, plus (with ``cv_times``) the constant-velocity chunk of each of the B
        ego speeds of ``ego_state`` (B, F)."""
        if self.cv_times is None:
            return self.mean[self.key], self.std[self.key]
        speed = self._ego(ego_state)[:, SPEED]
        return cv_chunk(speed.to(like.dtype), self.cv_times, like.dim()) + self.mean[self.key], self.std[self.key]

    def _ego(self, ego_state: torch.Tensor | None) -> torch.Tensor:
        if ego_state is None:
            raise ValueError("this normaliser plans relative to the ego (constant velocity or its lane frame): "
                             "pass the raw ego state")
        return ego_state

    def target(self, target: torch.Tensor, ego_state: torch.Tensor | None = None) -> torch.Tensor:
        """(B, T, 3) ego-frame x, y, yaw -> normalised (``ego_state`` (B, F) raw: with ``cv_times`` or the lane
        frame)."""
        if self.frame == "lane":
            ego = self._ego(ego_state)
            target = to_lane_frame(target, ego[:, LANE_LATERAL], ego[:, LANE_YAW])
        offset, scale = self._base(target, ego_state)
        return (target - offset) / scale

    def untarget(self, target_norm: torch.Tensor, ego_state: torch.Tensor | None = None) -> torch.Tensor:
        """Normalised (B, ..., T, 3) -> ego-frame x (m), y (m), yaw (rad) (``ego_state`` as in ``target``)."""
        offset, scale = self._base(target_norm, ego_state)
        chunk = target_norm * scale + offset
        if self.frame == "lane":
            ego = self._ego(ego_state)
            chunk = from_lane_frame(chunk, ego[:, LANE_LATERAL], ego[:, LANE_YAW])
        return chunk


def _per_sample(v: torch.Tensor, dim: int) -> torch.Tensor:
    """(B,) -> (B, 1, ..., 1) broadcasting against a (B, ..., T) tensor of ``dim - 1`` dims."""
    return v.reshape(-1, *([1] * (dim - 2)))


def to_lane_frame(chunk: torch.Tensor, lateral: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """Ego-frame chunks (B, ..., T, 3) -> the ego's lane frame: origin at the ego's foot point on its lane's
    centreline, x along the lane's direction there, y to its left, yaw from that direction. ``lateral`` (B,) m
    is the ego's offset from the lane centre (left positive) and ``yaw`` (B,) rad the ego's yaw minus the lane
    direction (``ego_state``'s lane_lateral and lane_yaw): rotate by +yaw, shift by +lateral. A keep-lane chunk
    ends at y = 0 whatever the ego's offset and heading error now; a lane change at y = +-lane width."""
    c, s = _per_sample(torch.cos(yaw), chunk.dim()), _per_sample(torch.sin(yaw), chunk.dim())
    x, y, h = chunk.unbind(-1)
    return torch.stack([c * x - s * y, s * x + c * y + _per_sample(lateral, chunk.dim()),
                        h + _per_sample(yaw, chunk.dim())], dim=-1)


def from_lane_frame(chunk: torch.Tensor, lateral: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """The inverse of ``to_lane_frame``: lane-frame chunks (B, ..., T, 3) -> ego frame."""
    c, s = _per_sample(torch.cos(yaw), chunk.dim()), _per_sample(torch.sin(yaw), chunk.dim())
    x, y, h = chunk.unbind(-1)
    y = y - _per_sample(lateral, chunk.dim())
    return torch.stack([c * x + s * y, -s * x + c * y, h - _per_sample(yaw, chunk.dim())], dim=-1)


def cv_chunk(speed: torch.Tensor, times: torch.Tensor, dim: int = 3) -> torch.Tensor:
    """Constant-velocity chunks x = speed * t, y = 0, yaw = 0 (in the run's frame: straight ahead of the ego,
    or along its lane's centre in the lane frame): speed (B,), times (T,) -> (B, 1 x (dim - 3), T, 3)."""
    x = _per_sample(speed, dim) * times.to(speed.dtype)                        # (B, 1.., T)
    return torch.stack([x, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)


def plan_stats(target: np.ndarray, mask: np.ndarray, ego_state: np.ndarray, times: np.ndarray | None,
               frame: str) -> dict[str, Any]:
    """Mean and std (T, 3) over the valid waypoints of target (N, T, 3) as the model sees it: in ``frame``,
    minus the constant-velocity chunk at ``times`` (None: not). ``ego_state`` (N, F) raw."""
    r = torch.from_numpy(np.asarray(target, np.float64))                      # (N, T, 3)
    ego = torch.from_numpy(np.asarray(ego_state, np.float64))
    if frame == "lane":
        r = to_lane_frame(r, ego[:, LANE_LATERAL], ego[:, LANE_YAW])
    if times is not None:
        r = r - cv_chunk(ego[:, SPEED], torch.from_numpy(np.asarray(times, np.float64)))
    r = r.numpy()
    w = mask.astype(np.float64)[..., None]                                     # (N, T, 1)
    n = np.maximum(w.sum(0), 1.0)
    mean = (r * w).sum(0) / n
    std = np.sqrt((((r - mean) ** 2) * w).sum(0) / n)
    return {"mean": mean.tolist(), "std": std.tolist()}


def cv_times(cfg: Any, dims: dict[str, int], observation: dict[str, Any] | None) -> np.ndarray | None:
    """The waypoint times (T,) s a run whose ``plan_residual`` is "cv" (VQ-BeT's ``rvq.residual: cv``) plans
    against (None otherwise), from the run's horizon and its samples' observation config (``future_hz``; the
    builder's default if none)."""
    return future_times(dims, observation) if cfg.plan_residual == "cv" else None


def future_times(dims: dict[str, int], observation: dict[str, Any] | None) -> np.ndarray:
    """The target's waypoint times (T,) s after now, from the horizon and the samples' observation config
    (``future_hz``; the builder's default if none)."""
    hz = float((observation or {}).get("future_hz", ObservationConfig.future_hz))
    return np.arange(1, dims["horizon"] + 1, dtype=np.float64) / hz


def plan_frame(cfg: Any) -> str:
    """The frame a run's model sees its target in: its ``plan_frame`` ("ego", or "lane": VQ-BeT's ``rvq.frame``)."""
    return cfg.plan_frame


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
