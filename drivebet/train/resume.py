"""Continuing a run from its latest checkpoint (``--resume``) and warm-starting from another run
(``train.init``): both load a run's weights after checking that its config and feature layout match."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from torch import nn

from drivebet.checkpoint import CHECKPOINT_DIR, has_header, load_model, load_training_state
from drivebet.config import to_dict
from drivebet.errors import ConfigError, DataError
from drivebet.normalize import compare_layout
from drivebet.train_config import RunConfig

# keys a resumed run may change: bookkeeping, and train.steps to extend a finished run
RESUMABLE_KEYS = ("train.progress", "train.threads", "train.checkpoint_every", "train.steps", "train.device")


def resume_state(model: nn.Module, cfg: RunConfig, header: dict[str, Any], stats: dict[str, Any],
            out: Path, data: Path) -> dict[str, Any] | None:
    """Load the latest checkpoint's weights into ``model``; check config and data match the run.

    None (train from step 0) when the run stopped before writing its first checkpoint."""
    ckpt = out / CHECKPOINT_DIR
    if not ckpt.is_dir():  # checkpoints appear whole (atomic rename): no folder, no checkpoint
        print(f"{out}: no checkpoint to resume from (the run stopped before its first one); "
              f"training starts from step 0")
        return None
    saved_stats = _load_same_run(model, ckpt, header, cfg, data, f"run {out}",
                                 lambda key: key in RESUMABLE_KEYS,
                                 lambda key, have, want: f"{key}: is {have!r} but run {out} was trained with "
                                                         f"{want!r} (drop --config/--set to resume with the run's own config)")
    if saved_stats != stats:
        raise DataError(f"{data}: manifest 'stats' differ from those run {out} was trained with "
                        f"(resume needs the same samples)")
    return load_training_state(ckpt)


def warm_start(model: nn.Module, cfg: RunConfig, header: dict[str, Any], init: Path,
                data: Path) -> dict[str, Any]:
    """Load run ``init``'s weights into ``model`` and return its normalisation stats, which the new
    run keeps (the weights only mean something in the units they were trained in). The init run
    must be the same model (every config section but ``train``) on the same feature layout."""
    if not has_header(init):
        raise DataError(f"{init}: train.init is not a run folder (no config.json / stats.json)")
    return _load_same_run(model, init, header, cfg, data, f"run {init}", lambda key: key.startswith("train."),
                          lambda key, have, want: f"train.init: {key} is {have!r} but run {init} has {want!r} "
                                                  f"(a warm start needs the same model)")


def _load_same_run(model: nn.Module, folder: Path, header: dict[str, Any], cfg: RunConfig, data: Path, what: str,
                   may_differ: Callable[[str], bool], message: Callable[[str, Any, Any], str]) -> dict[str, Any]:
    """Load the weights in ``folder`` into ``model`` after checking that its feature layout is the
    data's and that its config equals ``cfg`` on every key but those ``may_differ``; its stats."""
    loaded, saved, saved_cfg, saved_stats = load_model(folder)
    compare_layout(header["dims"], saved["dims"], str(data), what)
    compare_layout(header["features"], saved["features"], str(data), what)
    want, have = flatten(to_dict(saved_cfg)), flatten(to_dict(cfg))
    for key in sorted(set(want) | set(have)):
        if not may_differ(key) and want.get(key) != have.get(key):
            raise ConfigError(message(key, have.get(key), want.get(key)))
    model.load_state_dict(loaded.state_dict())
    return saved_stats


def flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            flat.update(flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat
