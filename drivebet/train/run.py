"""``train``: one run from the samples folder to the run folder (the module docstring of ``drivebet.train``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from drivebet import distributed
from drivebet.checkpoint import run_header, write_header, write_run_list
from drivebet.device import resolve_device, resolve_precision
from drivebet.errors import ConfigError, DataError
from drivebet.model.config import CHANNELS
from drivebet.model.registry import build_model
from drivebet.normalize import (
    Normalizer,
    check_layout,
    cv_times,
    feature_dims,
    future_times,
    plan_frame,
    plan_key,
    plan_stats,
    stat_keys,
)
from drivebet.samples import ALL_ARRAYS, OBS_KEYS, TARGET_KEYS, load_samples, read_manifest, train_stats_of
from drivebet.train.loop import Trainer
from drivebet.train.resume import resume_state, warm_start
from drivebet.train.sampling import (
    blocked_samples,
    braking_repeats,
    closing_repeats,
    refused_repeats,
    refused_samples,
    sample_pool,
)
from drivebet.train_config import RunConfig


def train(cfg: RunConfig, data: str | Path, out: str | Path, resume: bool = False) -> dict[str, Any]:
    """Train ``cfg`` on the samples folder ``data`` into run folder ``out``; see ``drivebet.train``.

    Returns {"best": validation figures of the best model, "steps" run now, "seconds" (wall),
    "stage_seconds" ({stage: seconds spent in its optimisation steps}), "stage_cpu_seconds" (the
    same in this process's CPU time), "samples_per_s" (all processes together), "threads" (at the end),
    "threads_used" (every count the run trained with, sorted: ``threads: auto`` follows other jobs'
    load), "precision", "device", "rank", "world"}.

    Launched data-parallel (torchrun, or ``launch`` for ``--ddp``), every process calls this; see
    ``Trainer`` for how the work is split.
    """
    _, world, local_rank, local_world = distributed.env_ranks()
    device = resolve_device(cfg.train.device, index=local_rank)
    precision = resolve_precision(cfg.train.precision, device)
    threads = distributed.rank_threads(cfg.train.threads, local_world)
    torch.set_num_threads(threads)
    data, out = Path(data), Path(out)
    samples = read_samples(data, cfg.train.val_limit)
    header = run_header(cfg, samples.dims, samples.features, samples.manifest["config"].get("observation"))
    times, frame = cv_times(cfg, samples.dims, header.get("observation")), plan_frame(cfg)
    stats = run_stats(cfg, samples, times, frame)

    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg, samples.dims)
    if cfg.train.init:
        stats = warm_start(model, cfg, header, Path(cfg.train.init), data)
    state: dict[str, Any] | None = None
    if resume:
        state = resume_state(model, cfg, header, stats, out, data)
    elif out.exists() and any(out.iterdir()):
        raise DataError(f"{out}: run folder exists and is not empty (pass --resume to continue it)")
    refused = (refused_samples(samples.train, str(data), "train.refused_keep") if cfg.train.refused_keep > 0
               else None)                  # computed once: the pool's repeats and the keep draws read the same
    blocked = (blocked_samples(samples.train, str(data), "train.blocked_told") if cfg.train.blocked_told > 0
               else None)                  # the pool finds them itself for train.repeat_blocked alone
    pool = train_pool(cfg, samples, data, world, refused, blocked)
    stage1_pool = braking_pool(cfg, samples, data, pool, header.get("observation"))

    group = distributed.join(device)
    group.barrier()                        # every process has checked the run folder before rank 0 writes to it
    if group.main:
        out.mkdir(parents=True, exist_ok=True)
        write_header(out, header, stats)
        write_run_list(out)
    normalizer = Normalizer(stats, times, frame)
    trainer = Trainer(cfg, model, header, stats, normalizer, out, samples.manifest, samples.dims["horizon"], threads,
                      device, precision, group)
    try:
        summary = trainer.fit(split_tensors(samples.train, normalizer), split_tensors(samples.val, normalizer),
                              state, pool, refused, blocked, stage1_pool)
        if group.main:
            write_run_list(out, finished=True)
    except BaseException:
        distributed.leave(group, failed=True)
        raise
    distributed.leave(group)
    return summary


@dataclass
class Samples:
    """What training reads of a samples folder: its manifest, the train and val arrays (val cut to
    ``train.val_limit``), the feature names per array and the feature sizes the model is built for."""

    manifest: dict[str, Any]
    train: dict[str, np.ndarray]
    val: dict[str, np.ndarray]
    features: dict[str, list[str]]
    dims: dict[str, int]


def read_samples(data: Path, val_limit: int) -> Samples:
    """The samples folder ``data`` read and checked for training; an evaluation-only build (no train
    split) is a DataError."""
    manifest = read_manifest(data)
    train_stats_of(manifest, data)
    train_arrays = load_split(data, "train", None)
    val_arrays = load_split(data, "val", val_limit)
    features = check_layout(manifest, train_arrays, str(data))
    return Samples(manifest, train_arrays, val_arrays, features, feature_dims(train_arrays))


def run_stats(cfg: RunConfig, samples: Samples, times: np.ndarray | None, frame: str) -> dict[str, Any]:
    """The normalisation statistics the run keeps: the manifest's, plus those of the target as the model sees
    it (``plan_key``: relative to constant velocity at ``times``, in ``frame``) unless a warm start brings its
    run's own."""
    stats = {k: samples.manifest["stats"][k] for k in stat_keys(samples.manifest["stats"])}
    key = plan_key(times is not None, frame)
    if key != "target" and not cfg.train.init:
        t = samples.train
        stats[key] = plan_stats(t["target"], t["target_mask"], t["ego_state"], times, frame)
    return stats


def train_pool(cfg: RunConfig, samples: Samples, data: Path, world: int,
               refused: np.ndarray | None = None, blocked: np.ndarray | None = None) -> np.ndarray:
    """The sample indices an epoch draws from (``sample_pool`` with ``train.repeat``, ``train.repeat_closing``,
    ``train.repeat_refused`` and ``train.repeat_blocked``, per-sample factors multiplied; ``refused`` / ``blocked``:
    the train split's refused-wish samples / ``blocked_sides`` where already known); a ConfigError when a step's
    batch cannot be split over the ``world`` processes."""
    tc = cfg.train
    if tc.repeat_blocked > 1 and blocked is None:
        blocked = blocked_samples(samples.train, str(data), "train.repeat_blocked")
    per_sample = [r for r in (closing_repeats(samples.train, tc.repeat_closing, tc.closing_ttc_s, str(data),
                                              tc.closing_kept),
                              refused_repeats(samples.train, tc.repeat_refused, str(data), refused),
                              None if tc.repeat_blocked == 1 else np.where(blocked > 0, tc.repeat_blocked, 1))
                  if r is not None]
    pool = sample_pool(samples.manifest, load_samples(data, "train", keys=["scene_index"])["scene_index"], tc.repeat,
                       str(data), np.prod(per_sample, axis=0) if per_sample else None)
    if min(tc.batch_size, len(pool)) < world:
        raise ConfigError(f"train.batch_size: {min(tc.batch_size, len(pool))} samples per step cannot be "
                          f"split over {world} processes")
    return pool


def braking_pool(cfg: RunConfig, samples: Samples, data: Path, pool: np.ndarray,
                 observation: dict[str, Any] | None) -> np.ndarray | None:
    """Stage 1's own pool: ``pool`` with the braking targets' draws multiplied by ``train.rvq_repeat_braking``
    (``braking_repeats``); None where that is 1 (stage 1 draws from ``pool``)."""
    braking = braking_repeats(samples.train, cfg.train.rvq_repeat_braking, cfg.train.braking_m,
                              future_times(samples.dims, observation), str(data))
    return None if braking is None else np.repeat(pool, braking[pool])   # every entry W times: counts multiply


def load_split(data: Path, split: str, limit: int | None) -> dict[str, np.ndarray]:
    """The observation and target arrays of one split, checked for dtype and a common length."""
    arrays = load_samples(data, split, limit=limit, keys=OBS_KEYS + TARGET_KEYS, mmap=True)
    where = f"{data}/{split}"
    n = arrays["ego_state"].shape[0]
    if n == 0:
        raise DataError(f"{where}: split has no samples (training needs train and val samples)")
    for key, a in arrays.items():
        dtype, ndim = ALL_ARRAYS[key]
        if a.dtype != np.dtype(dtype) or a.ndim != ndim or a.shape[0] != n:
            raise DataError(f"{where}: array '{key}' is {a.dtype}{list(a.shape)}, expected {dtype} "
                            f"with {ndim} dims and {n} samples")
    if arrays["target"].shape[-1] != CHANNELS:
        raise DataError(f"{where}: array 'target' has {arrays['target'].shape[-1]} channels, expected "
                        f"{CHANNELS} (x, y, yaw)")
    return arrays


def split_tensors(arrays: dict[str, np.ndarray], normalizer: Normalizer) -> dict[str, torch.Tensor]:
    """Normalised tensors of a whole split: the observation keys plus target, target_mask, target_raw."""
    raw = {k: torch.from_numpy(np.array(arrays[k])) for k in OBS_KEYS + TARGET_KEYS if k in arrays}
    out = normalizer.observation(raw)
    out["target_raw"] = raw["target"]
    out["ego_raw"] = raw["ego_state"]
    out["target"] = normalizer.target(raw["target"], out["ego_raw"])
    out["target_mask"] = raw["target_mask"]
    return out
