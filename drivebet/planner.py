"""The inference API every evaluator codes against: ``Planner.load(run_dir).plan(obs)``.

``obs`` is exactly what the observation builder produces (or ``load_samples`` returns; extra
keys are ignored). Trajectories are in the ego frame at the anchor: x forward (m), y left
(m), yaw (rad), at the samples' waypoint times (0.5 .. 6.0 s by default).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from drivebet.checkpoint import load_model
from drivebet.config import with_overrides
from drivebet.device import resolve_device
from drivebet.errors import ConfigError, DataError
from drivebet.model.config import COMMAND_NAMES, FREE_COMMAND
from drivebet.model.registry import MODEL_KINDS, build_model
from drivebet.normalize import Normalizer, cv_times, feature_dims, plan_frame
from drivebet.samples import REQUIRED_OBS_KEYS, observation_arrays
from drivebet.train_config import RunConfig

if TYPE_CHECKING:
    from drivebet.onnx_planner import OnnxPlanner


@dataclass
class Plan:
    trajectories: np.ndarray   # (B, S, T, 3) float32 ego frame x, y, yaw
    codes: np.ndarray | None   # (B, S, Nq) int64 chosen codes (None for non-VQ planners)
    probs: np.ndarray | None   # (B, S) float32 probability of the chosen code tuple


def rebuilt(model: nn.Module, cfg: RunConfig, dims: dict[str, int], where: str) -> nn.Module:
    """A fresh model of ``cfg`` holding ``model``'s trained tensors, in eval mode; a ConfigError naming
    ``where`` when ``cfg`` asks for other tensors than those trained."""
    fresh = build_model(cfg, dims)
    try:
        fresh.load_state_dict(model.state_dict())
    except RuntimeError as e:
        raise ConfigError(f"{where}: change the model's tensors, not only how it plans: "
                          f"{str(e).splitlines()[0]}") from None
    return fresh.eval()


def check_sampling(num_samples: int, temperature: float, top_k: int | None) -> None:
    """ConfigError naming the first of ``plan``'s sampling arguments out of range."""
    if num_samples < 1:
        raise ConfigError(f"num_samples: must be >= 1, got {num_samples}")
    if not temperature > 0.0:
        raise ConfigError(f"temperature: must be > 0, got {temperature}")
    if top_k is not None and top_k < 1:
        raise ConfigError(f"top_k: must be >= 1 or None, got {top_k}")


def checked_observation(obs: dict[str, np.ndarray], dims: dict[str, int]) -> dict[str, np.ndarray]:
    """The observation arrays of ``obs`` (extra keys dropped), checked against a model's feature ``dims``:
    a missing array, a feature size other than the model's or a batch size differing between arrays is a
    DataError naming it."""
    missing = [k for k in REQUIRED_OBS_KEYS if k not in obs]
    if missing:
        raise DataError(f"observation: missing array '{missing[0]}' (need {list(REQUIRED_OBS_KEYS)})")
    have = feature_dims(obs)
    for key, want in dims.items():
        if key != "horizon" and key not in have:
            raise DataError(f"observation: no array gives '{key}' (the model was trained with {want}; build "
                            f"the observation with the run's observation config, e.g. lanes_ahead / neighbours)")
        if key != "horizon" and have[key] != want:
            raise DataError(f"observation: '{key}' is {have[key]} but the model was trained with {want}")
    obs = observation_arrays(obs)
    b = obs["ego_state"].shape[0]
    for key in obs:
        if obs[key].shape[0] != b:
            raise DataError(f"observation: array '{key}' has {obs[key].shape[0]} rows, 'ego_state' has {b}")
    return obs


def command_ids(command: Any, b: int) -> np.ndarray:
    """(B,) int64 command ids of ``command``: a ``COMMAND_NAMES`` name or id for all B rows, or B of them; a
    ConfigError naming a command that is none."""
    arr = np.asarray(command)
    flat = arr.reshape(-1)
    try:
        ids = np.array([COMMAND_NAMES.index(c) if isinstance(c, str) else int(c) for c in flat.tolist()], np.int64)
    except ValueError:
        ids = np.array([-1])
    if ids.size == 0 or (ids < 0).any() or (ids >= len(COMMAND_NAMES)).any() or flat.size not in (1, b):
        raise ConfigError(f"command: {command!r} is not one command of {list(COMMAND_NAMES)} (or their ids 0-"
                          f"{len(COMMAND_NAMES) - 1}) or {b} of them")
    return np.broadcast_to(ids, (b,)).copy()


def with_command(obs: dict[str, np.ndarray], command: Any, commands: tuple[str, ...]) -> dict[str, np.ndarray]:
    """``obs`` planned under ``command`` by a model reading ``commands`` (``EncoderConfig.commands``).

    None: the observation's own ``command`` array (the samples' hindsight label in open-loop evaluation; the
    observation builder's zeros, keep, online unless its caller gives one). A model reading no command plans
    freely: "free" is what it does anyway, another command is a ConfigError, as is "free" for a model trained
    with the 3 hindsight commands only. The observation's own ids are checked against ``commands`` too."""
    if "ego_state" not in obs or "command" not in obs:
        return obs                                  # checked_observation names the missing array
    ids = None if command is None else command_ids(command, np.asarray(obs["ego_state"]).shape[0])
    if not commands:
        if ids is not None and (ids != FREE_COMMAND).any():
            raise ConfigError(f"command: {COMMAND_NAMES[int(ids[ids != FREE_COMMAND][0])]!r} asked of a planner "
                              "that reads no command (trained with encoder.use_command: false); only 'free'")
        return obs
    check = np.asarray(obs["command"]).reshape(-1) if ids is None else ids
    wrong = (check < 0) | (check >= len(commands))
    if wrong.any():
        bad = int(check[wrong][0])
        name = COMMAND_NAMES[bad] if 0 <= bad < len(COMMAND_NAMES) else bad
        raise ConfigError(f"command: {name!r} is not one of this run's commands {list(commands)}"
                          + (" (trained before the free command: encoder.command_free false)" if name == "free" else ""))
    return obs if ids is None else {**obs, "command": ids}


def planner_commands(planner: Any) -> tuple[str, ...]:
    """The commands a planner takes: a ``Planner``'s or ``OnnxPlanner``'s run's (``EncoderConfig.commands``);
    () for one without a run config (the references: constant velocity, the expert)."""
    cfg = getattr(planner, "cfg", None)
    return cfg.encoder.commands if isinstance(cfg, RunConfig) else ()


class Planner:
    """A trained model with its normalisation; ``name`` is its kind (a ``MODEL_KINDS`` key)."""

    def __init__(self, model: nn.Module, cfg: RunConfig, dims: dict[str, int], stats: dict[str, Any],
                 device: str | torch.device = "cpu", observation: dict[str, Any] | None = None):
        self.device = device if isinstance(device, torch.device) else resolve_device(device, "device")
        self.model = model.eval().to(self.device)
        self.cfg = cfg
        self.dims = dims
        self.normalizer = Normalizer(stats, cv_times(cfg, dims, observation), plan_frame(cfg))
        self.name: str = cfg.model

    @property
    def commands(self) -> tuple[str, ...]:
        """The commands ``plan`` takes (``COMMAND_NAMES``' first ones; () when the run reads none)."""
        return self.cfg.encoder.commands

    @classmethod
    def load(cls, run_dir: str | Path, device: str | torch.device = "cpu", backend: str = "torch",
             overrides: dict[str, Any] | None = None) -> Planner | OnnxPlanner:
        """Read ``run_dir/config.json``, ``model.safetensors`` and ``stats.json`` (any model kind).

        ``device``: ``cpu`` (the default: fastest at batch 1), ``cuda``, ``auto`` (CUDA when torch
        sees a GPU) or a torch.device. Inputs are normalised on the CPU and moved there; plans come
        back as numpy arrays either way. ``backend``: what runs the network: ``torch``, or ``onnx``
        (``drivebet.onnx_planner.OnnxPlanner``, the same ``plan``: a run folder is exported in memory, an
        export folder - ``drivebet export`` - is read as it is, and always runs on onnxruntime).
        ``overrides``: dotted RunConfig keys set before the model is built, for settings that keep the
        trained weights, e.g. ``{"ditflow.steps": 3}`` (an unknown key, a bad value or one that changes
        the tensors is a ConfigError naming it); the run folder is not touched."""
        if backend not in ("torch", "onnx"):
            raise ConfigError(f"backend {backend!r}: expected 'torch' or 'onnx'")
        from drivebet.export import is_export
        if is_export(run_dir):
            from drivebet.onnx_planner import OnnxPlanner
            return OnnxPlanner.load(run_dir, str(device), overrides=overrides)
        model, header, cfg, stats = load_model(run_dir)
        if overrides:
            cfg = with_overrides(cfg, overrides, f"{run_dir}: overrides")
            model = rebuilt(model, cfg, header["dims"], f"{run_dir}: overrides {sorted(overrides)}")
        if backend == "onnx":
            from drivebet.onnx_planner import OnnxPlanner
            return OnnxPlanner.from_model(model, header, cfg, stats, str(run_dir), str(device))
        return cls(model, cfg, header["dims"], stats, device, header.get("observation"))

    def observation_tensors(self, obs: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
        """Check shapes against the model's feature layout; numpy -> normalised torch tensors."""
        obs = checked_observation(obs, self.dims)
        raw = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in obs.items()}
        raw = {k: v.float() if v.is_floating_point() else v for k, v in raw.items()}
        return {k: v.to(self.device) for k, v in self.normalizer.observation(raw).items()}

    def plan(self, obs: dict[str, np.ndarray], num_samples: int = 1, greedy: bool = False,
             temperature: float = 1.0, top_k: int | None = None, seed: int | None = None,
             primary_bias: np.ndarray | None = None, command: Any = None) -> Plan:
        """Plan S trajectories for each of B observations in one batched forward pass.

        greedy: the most likely code at each layer (deterministic; every sample equal).
        Otherwise codes are drawn from softmax(logits / temperature) over the top_k codes, with a
        private generator seeded by ``seed`` (reproducible) or torch's global one when None.
        A regressor (the MLP baseline) returns its one prediction S times, with ``codes`` and ``probs`` None.
        primary_bias (B, K): log-odds added to the primary code's logits before choosing (kinds declaring
        ``primary_bias``: VQ-BeT; the closed-loop driver's hysteresis towards the code it chose last time).
        command: "keep", "left", "right" or "free" (or its id; one, or one per row) replaces the observation's
        ``command`` array; None plans under the observation's own (``with_command``; ``commands`` says which a run takes).
        """
        check_sampling(num_samples, temperature, top_k)
        obs = with_command(obs, command, self.commands)
        generator = torch.Generator(self.device).manual_seed(seed) if seed is not None else None
        with torch.inference_mode():
            x = self.observation_tensors(obs)
            extra = {}
            if primary_bias is not None:
                if not MODEL_KINDS[self.name].primary_bias:
                    raise ConfigError(f"primary_bias: model kind {self.name!r} has no primary codes")
                extra["primary_bias"] = torch.as_tensor(primary_bias, dtype=torch.float32, device=self.device)
            chunk, codes, probs = self.model.plan(x, num_samples, greedy, temperature, top_k, generator, **extra)
            ego = torch.as_tensor(np.asarray(obs["ego_state"], np.float32))
            traj = self.normalizer.untarget(chunk.cpu(), ego)                  # (B, S, T, 3)
        return Plan(
            trajectories=traj.numpy().astype(np.float32),
            codes=None if codes is None else codes.cpu().numpy().astype(np.int64),
            probs=None if probs is None else probs.cpu().numpy().astype(np.float32),
        )
