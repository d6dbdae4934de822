"""Run folders and checkpoints: ``config.json`` + ``model.safetensors`` + ``stats.json``.

A model folder (the run folder itself, holding the best model by validation L2, or its
``checkpoint/`` sub-folder, holding the latest training state) is self-contained:

- ``config.json``: ``{"format", "version", "model", "run": <RunConfig>, "dims": {...},
  "features": {array key: [feature name, ...]}}``; ``version`` is the format of ``run``
  (``drivebet.train_config.RUN_VERSION``): ``read_header`` migrates an older one on load
- ``stats.json``: the train split's normalisation statistics the model was trained with
- ``model.safetensors``: every parameter and buffer (RVQ codebooks and EMA statistics included)

A training checkpoint adds ``training_state.pt``: optimiser, scheduler, RNG state, step,
stage and the best validation figure so far, enough to resume to identical results.

Both hold ``files.json``, every file's size and sha256 (``drivebet.integrity``): a checkpoint's is
written with it; a run folder's is rewritten by the trainer whenever its files change
(``write_run_list``: at the start, with each new best model, at the end). ``read_header``, ``load_model`` and ``load_training_state`` check the sizes of
the files they read against it (sha256 too with ``DRIVEBET_VERIFY=1``).
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from drivebet.config import to_dict
from drivebet.device import to_cpu
from drivebet.errors import ConfigError, DataError
from drivebet.integrity import checked_read, write_file_list
from drivebet.io import atomic_path, read_json_object, write_json
from drivebet.model.registry import build_model
from drivebet.samples import stored_observation
from drivebet.train_config import RUN_VERSION, RunConfig, run_config

FORMAT = "drivebet-run"
VERSION = RUN_VERSION
CONFIG_FILE, STATS_FILE, WEIGHTS_FILE, STATE_FILE = "config.json", "stats.json", "model.safetensors", "training_state.pt"
BEST_FILE, LOG_FILE, CHECKPOINT_DIR = "best.json", "log.jsonl", "checkpoint"


def run_header(cfg: RunConfig, dims: dict[str, int], features: dict[str, list[str]],
               observation: dict[str, Any] | None = None) -> dict[str, Any]:
    """The content of ``config.json``.

    ``observation`` is the observation-builder config of the training samples: online callers
    (the closed-loop harness) must build features exactly as they were built for training.
    """
    header = {"format": FORMAT, "version": VERSION, "model": cfg.model, "run": to_dict(cfg),
              "dims": dims, "features": features}
    if observation is not None:
        header["observation"] = observation
    return header


def write_header(folder: Path, header: dict[str, Any], stats: dict[str, Any]) -> None:
    """Write ``config.json`` and ``stats.json`` (each atomically)."""
    write_json(folder / CONFIG_FILE, header)
    write_json(folder / STATS_FILE, stats)


def write_weights(folder: Path, model: nn.Module) -> None:
    """Write ``model.safetensors`` atomically."""
    state = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}    # loads anywhere
    with atomic_path(folder / WEIGHTS_FILE) as tmp:
        save_file(state, str(tmp))


def write_best(folder: Path, model: nn.Module, best: dict[str, Any]) -> None:
    """Write the run's best model so far: ``model.safetensors``, ``best.json`` (its validation figures), then
    the run's file list (``write_run_list``)."""
    write_weights(folder, model)
    write_json(folder / BEST_FILE, best)
    write_run_list(folder)


def write_run_list(folder: Path, finished: bool = False) -> None:
    """Write a run folder's ``files.json``: every file but the ``checkpoint/`` sub-folder (it has its own
    list) and, unless training has ``finished``, the ``log.jsonl`` it still appends to."""
    write_file_list(folder, (CHECKPOINT_DIR,) if finished else (CHECKPOINT_DIR, LOG_FILE))


def write_checkpoint(folder: Path, header: dict[str, Any], stats: dict[str, Any], model: nn.Module,
                     state: dict[str, Any]) -> None:
    """Write a complete training checkpoint folder atomically (all files, ``files.json`` last, appear together)."""
    with atomic_path(folder) as tmp:
        tmp.mkdir(parents=True)
        write_header(tmp, header, stats)
        write_weights(tmp, model)
        with atomic_path(tmp / STATE_FILE) as f:
            torch.save(to_cpu(state), f)                                     # CPU tensors: loads anywhere
        write_file_list(tmp)


def has_header(folder: str | Path) -> bool:
    """Whether ``folder`` holds a run header (``config.json`` and ``stats.json``), valid or not."""
    folder = Path(folder)
    return (folder / CONFIG_FILE).is_file() and (folder / STATS_FILE).is_file()


def read_header(folder: str | Path) -> tuple[dict[str, Any], RunConfig, dict[str, Any]]:
    """-> (config.json content, its RunConfig, stats) of a run or checkpoint folder; a header of an older
    ``version`` (none: 1) comes back migrated to ``VERSION``, its ``run`` entry that of the RunConfig, its
    ``observation`` entry completed (``drivebet.samples.stored_observation``)."""
    folder = Path(folder)
    cpath, spath = folder / CONFIG_FILE, folder / STATS_FILE
    for p in (cpath, spath):
        if not p.is_file():
            raise DataError(f"{p}: missing (not a drivebet run folder, or its training never wrote a model)")
    with checked_read(folder, [CONFIG_FILE, STATS_FILE]):
        return _read_header(cpath, spath)


def _read_header(cpath: Path, spath: Path) -> tuple[dict[str, Any], RunConfig, dict[str, Any]]:
    header, stats = read_json_object(cpath), read_json_object(spath)
    if header.get("format") != FORMAT:
        raise DataError(f"{cpath}: field 'format' is {header.get('format')!r}, expected {FORMAT!r}")
    for key in ("run", "dims", "features"):
        if key not in header:
            raise DataError(f"{cpath}: missing field '{key}'")
    try:
        cfg = run_config(header["run"], header.get("version", 1))
    except ConfigError as e:
        raise DataError(f"{cpath}: {e}") from None
    if isinstance(header.get("observation"), dict):
        header = {**header, "observation": stored_observation(header["observation"])}
    return {**header, "version": VERSION, "run": to_dict(cfg)}, cfg, stats


def load_model(folder: str | Path) -> tuple[nn.Module, dict[str, Any], RunConfig, dict[str, Any]]:
    """-> (model in eval mode with its weights, config.json content, RunConfig, stats)."""
    folder = Path(folder)
    header, cfg, stats = read_header(folder)
    try:
        model = build_model(cfg, header["dims"])
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{folder / CONFIG_FILE}: field 'dims' does not describe the model: "
                        f"{type(e).__name__}: {e}") from None
    wpath = folder / WEIGHTS_FILE
    if not wpath.is_file():
        raise DataError(f"{wpath}: missing")
    with checked_read(folder, [WEIGHTS_FILE]):
        try:
            weights = load_file(str(wpath))
        except (SafetensorError, OSError, ValueError) as e:
            raise DataError(f"{wpath}: unreadable (truncated or corrupt): {_first_line(e)}") from None
    try:
        missing, unexpected = model.load_state_dict(weights, strict=False)
    except RuntimeError as e:  # a tensor of the wrong shape
        raise DataError(f"{wpath}: tensors do not match config.json's model: {e}") from None
    if missing or unexpected:
        raise DataError(f"{wpath}: tensors do not match config.json's model "
                        f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
    return model.eval(), header, cfg, stats


def load_training_state(folder: str | Path) -> dict[str, Any]:
    """The optimiser / scheduler / RNG / step state of a checkpoint folder."""
    path = Path(folder) / STATE_FILE
    if not path.is_file():
        raise DataError(f"{path}: missing (no checkpoint to resume from)")
    with checked_read(folder, [STATE_FILE]):
        try:
            return torch.load(path, weights_only=True, map_location="cpu")
        except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as e:
            raise DataError(f"{path}: unreadable (truncated or corrupt): {_first_line(e)}") from None


def _first_line(e: Exception) -> str:
    return (str(e).strip().splitlines() or [type(e).__name__])[0]
