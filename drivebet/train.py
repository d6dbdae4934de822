"""``drivebet train``: stage 1 RVQ-VAE, then encoders + GPT + heads (or the MLP baseline).

The run folder RUN gets

- ``config.json``, ``stats.json``, ``model.safetensors``: the best model so far by validation
  L2 (mean of L2 at 1..6 s of the greedy plan), what ``Planner.load(RUN)`` reads;
- ``checkpoint/``: the latest training state (the same three files + ``training_state.pt``),
  written atomically every ``train.checkpoint_every`` steps, what ``--resume`` continues from;
- ``log.jsonl``: one record per step (each loss term, lr, grad norm, codebook usage,
  perplexity and dead codes) and one per validation (``"split": "val"``);
- ``best.json``: the validation figures of the model in ``model.safetensors``, and ``wall_s``,
  the wall-clock seconds of training (one-shot fits included) when it was validated.
- ``files.json``: each file's size and sha256 (``drivebet.integrity``; ``log.jsonl`` from the end of
  training on, ``checkpoint/`` in its own list).

Batches are a pure function of (seed, stage, step), dropout and dead-code re-initialisation
draw from torch's global RNG, which every checkpoint saves: a resumed run reproduces an
uninterrupted one bit for bit.

``train.device`` picks the CPU or a GPU (``drivebet.device``); the splits are moved there once.
Data-parallel runs (``torchrun ... -m drivebet train`` or ``drivebet train --ddp N``) split each
global batch over the processes; see ``_Trainer`` for what runs where.
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from drivebet import distributed
from drivebet.checkpoint import (
    CHECKPOINT_DIR,
    LOG_FILE,
    build_model,
    has_header,
    load_model,
    load_training_state,
    read_header,
    run_header,
    write_best,
    write_checkpoint,
    write_header,
    write_run_list,
)
from drivebet.cliargs import add_set_argument, positive_int
from drivebet.config import apply_overrides, default_config_path, from_dict, load_config, to_dict
from drivebet.cpu import SlowdownWatch, ThreadGovernor
from drivebet.device import autocast, resolve_device, resolve_precision
from drivebet.errors import ConfigError, DataError
from drivebet.io import write_text
from drivebet.model import kernels
from drivebet.model.config import CHANNELS
from drivebet.model.registry import fit_data, stage1_steps
from drivebet.normalize import (
    Normalizer,
    check_layout,
    compare_layout,
    cv_times,
    feature_dims,
    plan_frame,
    plan_key,
    plan_stats,
    stat_keys,
)
from drivebet.observation import NEIGHBOUR_SLOTS
from drivebet.samples import (
    ALL_ARRAYS,
    OBS_KEYS,
    TARGET_KEYS,
    load_samples,
    observation_arrays,
    read_manifest,
    train_stats_of,
)
from drivebet.train_config import RunConfig

# keys a resumed run may change: bookkeeping, and train.steps to extend a finished run
RESUMABLE_KEYS = ("train.progress", "train.threads", "train.checkpoint_every", "train.steps", "train.device")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help="run config YAML (default: configs/vqbet.yaml; with --resume: the run's own config)")
    parser.add_argument("--data", required=True, help="samples folder written by `drivebet data build`")
    parser.add_argument("--out", required=True, help="run folder to create (or to continue with --resume)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--init", default=None, metavar="RUN",
                        help="warm start from a trained run of the same model (e.g. a DAgger round): its weights "
                             "and normalisation stats, no stage 1; the same as --set train.init=RUN")
    parser.add_argument("--ddp", type=positive_int, default=None, metavar="N",
                        help="data-parallel training in N processes on this machine (gloo on the CPU, NCCL on "
                             "CUDA; each takes 1/N of every batch of train.batch_size; rank 0 writes the run "
                             "folder). Several machines: torchrun --nnodes M --nproc-per-node N -m drivebet train ...")
    add_set_argument(parser, "train.steps=200")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"train.init={args.init}"] if args.init else [])
    cfg = resolve_config(args.config, args.out, args.resume, overrides)
    if args.ddp:
        return distributed.launch(args.ddp, train_and_report, cfg, args.data, args.out, args.resume)
    train_and_report(cfg, args.data, args.out, args.resume)
    return 0


def train_and_report(cfg: RunConfig, data: str | Path, out: str | Path, resume: bool) -> None:
    """``train`` and, on rank 0, print the best validation figures and the speed."""
    summary = train(cfg, data, out, resume=resume)
    if summary["rank"] != 0:
        return
    best = summary["best"]
    if best:
        figures = "  ".join(f"{k[3:]}={best[k]:.3f}" for k in best if k.startswith("l2_") and k != "l2_avg")
        print(f"best val L2 (m, greedy, at t): {figures}  avg={best['l2_avg']:.3f} at step {best['step']}")
    procs = f"{summary['world']} processes x " if summary["world"] > 1 else ""
    on_cpu = summary["device"] == "cpu"
    print(f"{summary['steps']} steps in {summary['seconds']:.1f} s "
          f"({summary['samples_per_s']:.0f} samples/s, {procs}{threads_text(summary)} threads, {summary['precision']}, "
          f"{summary['device']}{'; ' + kernels.describe() if on_cpu else ''}); run folder {out}")


def threads_text(summary: dict[str, Any]) -> str:
    """The thread counts a run used, from ``train``'s summary: "2", or "1-2 (ended with 2)" where
    ``threads: auto`` changed it."""
    used = summary["threads_used"]
    return f"{used[0]}-{used[-1]} (ended with {summary['threads']})" if len(used) > 1 else str(used[0])


def resolve_config(path: str | None, out: str | Path, resume: bool, overrides: list[str]) -> RunConfig:
    """The config to train with: --config (default configs/vqbet.yaml), or a resumed run's own."""
    source = Path(out) / CHECKPOINT_DIR
    if resume and path is None and not source.is_dir():  # stopped before its first checkpoint
        source = Path(out) if has_header(out) else None  # the config it started with, if it got that far
    if resume and path is None and source is not None:
        _, cfg, _ = read_header(source)
        data = apply_overrides(to_dict(cfg), overrides)
        try:
            return from_dict(RunConfig, data)
        except ConfigError as e:
            raise ConfigError(f"--set: {e}") from None
    return load_config(path or default_config_path("vqbet.yaml"), RunConfig, overrides)


def train(cfg: RunConfig, data: str | Path, out: str | Path, resume: bool = False) -> dict[str, Any]:
    """Train ``cfg`` on the samples folder ``data`` into run folder ``out``; see the module docstring.

    Returns {"best": validation figures of the best model, "steps" run now, "seconds" (wall),
    "stage_seconds" ({stage: seconds spent in its optimisation steps}), "stage_cpu_seconds" (the
    same in this process's CPU time), "samples_per_s" (all processes together), "threads" (at the end),
    "threads_used" (every count the run trained with, sorted: ``threads: auto`` follows other jobs'
    load), "precision", "device", "rank", "world"}.

    Launched data-parallel (torchrun, or ``launch`` for ``--ddp``), every process calls this; see
    ``_Trainer`` for how the work is split.
    """
    _, world, local_rank, local_world = distributed.env_ranks()
    device = resolve_device(cfg.train.device, index=local_rank)
    precision = resolve_precision(cfg.train.precision, device)
    threads = distributed.rank_threads(cfg.train.threads, local_world)
    torch.set_num_threads(threads)
    data, out = Path(data), Path(out)
    manifest = read_manifest(data)
    train_stats_of(manifest, data)  # refuses an evaluation-only build (no train split)
    train_arrays = _load_split(data, "train", None)
    val_arrays = _load_split(data, "val", cfg.train.val_limit)
    features = check_layout(manifest, train_arrays, str(data))
    dims = feature_dims(train_arrays)
    stats = {k: manifest["stats"][k] for k in stat_keys(manifest["stats"])}
    header = run_header(cfg, dims, features, manifest["config"].get("observation"))
    times, frame = cv_times(cfg, dims, header.get("observation")), plan_frame(cfg)
    key = plan_key(times is not None, frame)
    if key != "target" and not cfg.train.init:  # a warm start keeps its run's statistics, these included
        stats[key] = plan_stats(train_arrays["target"], train_arrays["target_mask"], train_arrays["ego_state"],
                                times, frame)

    torch.manual_seed(cfg.train.seed)
    model = build_model(cfg, dims)
    if cfg.train.init:
        stats = _warm_start(model, cfg, header, Path(cfg.train.init), data)
    state: dict[str, Any] | None = None
    if resume:
        state = _resume(model, cfg, header, stats, out, data)
    elif out.exists() and any(out.iterdir()):
        raise DataError(f"{out}: run folder exists and is not empty (pass --resume to continue it)")
    pool = sample_pool(manifest, load_samples(data, "train", keys=["scene_index"])["scene_index"], cfg.train.repeat,
                       str(data), closing_repeats(train_arrays, cfg.train.repeat_closing, cfg.train.closing_ttc_s,
                                              str(data)))
    if min(cfg.train.batch_size, len(pool)) < world:
        raise ConfigError(f"train.batch_size: {min(cfg.train.batch_size, len(pool))} samples per step cannot be "
                          f"split over {world} processes")

    group = distributed.join(device)
    group.barrier()                        # every process has checked the run folder before rank 0 writes to it
    if group.main:
        out.mkdir(parents=True, exist_ok=True)
        write_header(out, header, stats)
        write_run_list(out)
    normalizer = Normalizer(stats, times, frame)
    trainer = _Trainer(cfg, model, header, stats, normalizer, out, manifest, dims["horizon"], threads,
                       device, precision, group)
    try:
        summary = trainer.fit(_tensors(train_arrays, normalizer), _tensors(val_arrays, normalizer), state, pool)
        if group.main:
            write_run_list(out, finished=True)
    except BaseException:
        distributed.leave(group, failed=True)
        raise
    distributed.leave(group)
    return summary


CLOSING_MIN_MPS = 0.5  # m/s: a leader closing in slower than this is no closing leader


def closing_leader(neighbours: np.ndarray, mask: np.ndarray, ttc_s: float) -> np.ndarray:
    """(B,) bool: the in-lane leader (``NEIGHBOUR_SLOTS`` slot ego_ahead) is present and closes in at more
    than ``CLOSING_MIN_MPS`` with gap / closing speed < ``ttc_s`` (a gap <= 0 counts: the boxes overlap)."""
    slot = NEIGHBOUR_SLOTS.index("ego_ahead")
    gap, closing = neighbours[:, slot, 0].astype(np.float64), neighbours[:, slot, 1].astype(np.float64)
    return mask[:, slot] & (closing > CLOSING_MIN_MPS) & (gap < ttc_s * closing)


def closing_repeats(arrays: dict[str, np.ndarray], times: int, ttc_s: float, where: str) -> np.ndarray | None:
    """Per-sample draw counts from ``train.repeat_closing`` (None when 1: every sample once)."""
    if times == 1:
        return None
    if "neighbours" not in arrays:
        raise ConfigError(f"train.repeat_closing: {where} has no neighbours array (build the samples with "
                          "observation.neighbours: true)")
    return np.where(closing_leader(arrays["neighbours"], arrays["neighbours_mask"], ttc_s), times, 1)


def sample_pool(manifest: dict[str, Any], scene_index: np.ndarray, repeat: dict[str, int], where: str,
                sample_repeats: np.ndarray | None = None) -> np.ndarray:
    """The train-sample indices one epoch draws from: every sample once, those of a scene whose
    source is in ``repeat`` that many times (oversampling a small source such as DAgger labels),
    times ``sample_repeats`` (per sample, e.g. ``closing_repeats``) where given."""
    sources = np.array([s.get("source", "") for s in manifest["scenes"]] or [""])
    unknown = sorted(set(repeat) - set(sources.tolist()))
    if unknown:
        raise ConfigError(f"train.repeat: source {unknown[0]!r} has no scenes in {where} "
                          f"(sources: {', '.join(sorted(set(sources.tolist())))})")
    counts = np.ones(len(scene_index), np.int64)
    for source, times in repeat.items():
        counts[sources[scene_index] == source] = times
    if sample_repeats is not None:
        counts = counts * sample_repeats
    return np.repeat(np.arange(len(scene_index)), counts)


def _load_split(data: Path, split: str, limit: int | None) -> dict[str, np.ndarray]:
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


def _tensors(arrays: dict[str, np.ndarray], normalizer: Normalizer) -> dict[str, torch.Tensor]:
    """Normalised tensors of a whole split: the observation keys plus target, target_mask, target_raw."""
    raw = {k: torch.from_numpy(np.array(arrays[k])) for k in OBS_KEYS + TARGET_KEYS if k in arrays}
    out = normalizer.observation(raw)
    out["target_raw"] = raw["target"]
    out["ego_raw"] = raw["ego_state"]
    out["target"] = normalizer.target(raw["target"], out["ego_raw"])
    out["target_mask"] = raw["target_mask"]
    return out


def _resume(model: nn.Module, cfg: RunConfig, header: dict[str, Any], stats: dict[str, Any],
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


def _warm_start(model: nn.Module, cfg: RunConfig, header: dict[str, Any], init: Path,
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
    want, have = _flatten(to_dict(saved_cfg)), _flatten(to_dict(cfg))
    for key in sorted(set(want) | set(have)):
        if not may_differ(key) and want.get(key) != have.get(key):
            raise ConfigError(message(key, have.get(key), want.get(key)))
    model.load_state_dict(loaded.state_dict())
    return saved_stats


def _flatten(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict):
            flat.update(_flatten(v, f"{prefix}{k}."))
        else:
            flat[f"{prefix}{k}"] = v
    return flat


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warmup over ``warmup`` steps, then cosine from 1 to ``min_ratio`` at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def batch_indices(seed: int, stage: int, step: int, n: int, batch_size: int) -> np.ndarray:
    """The sample indices of ``step`` within ``stage``: epoch-wise permutations, no partial batches."""
    bs = min(batch_size, n)
    per_epoch = n // bs
    epoch, pos = divmod(step, per_epoch)
    return _epoch_permutation(seed, stage, epoch, n)[pos * bs:(pos + 1) * bs].copy()


@functools.lru_cache(maxsize=2)
def _epoch_permutation(seed: int, stage: int, epoch: int, n: int) -> np.ndarray:
    """One epoch's order of the ``n`` samples, drawn once per epoch (each step only slices it: drawing
    a permutation of ~100k samples took ~3.5 ms, a tenth of a stage-2 step). Read-only: shared."""
    perm = np.random.default_rng([seed, stage, epoch]).permutation(n)
    perm.flags.writeable = False
    return perm


def waypoint_horizons(manifest: dict[str, Any], horizon: int) -> dict[str, int]:
    """{"1s": waypoint index, ...} for each whole second the T waypoints reach (2 Hz unless the
    manifest's observation config says otherwise)."""
    hz = float(manifest["config"].get("observation", {}).get("future_hz", 2.0))
    seconds = int(horizon / hz + 1e-9)
    return {f"{s}s": round(s * hz) - 1 for s in range(1, seconds + 1)}


class _Trainer:
    """One run's loop state: model, optimiser of the current stage, log, best validation figure.

    Data-parallel (``group.world`` > 1): every process holds the whole data set on its device and
    draws the same global batch (``batch_indices``). Stage 1 runs on the whole batch in every
    process: its EMA codebook updates and dead-code re-initialisations need every vector of the
    batch, and the RVQ-VAE is small; rank 0's weights and buffers are broadcast when it ends, so
    stage 2 starts identical everywhere even where floating point differs between machines.
    Stage 2 gives each rank its contiguous shard (``Group.shard``); gradients and logged terms are
    summed over ranks weighted by shard size (the global batch's mean loss for per-sample means;
    masked means such as the offset loss weight each shard's valid steps by shard, not by count).
    Rank 0 alone validates and writes ``log.jsonl``, checkpoints and the best weights. torch's
    RNG (dropout, dead codes): rank 0 carries the run's stream; rank r > 0 is re-seeded from
    (seed, r) when stage 2 starts; checkpoints save every rank's state, so resuming with the same
    number of processes continues each stream (with another number, ranks without a saved state
    are re-seeded from (seed, rank, step)).
    """

    def __init__(self, cfg: RunConfig, model: nn.Module, header: dict[str, Any], stats: dict[str, Any],
                 normalizer: Normalizer, out: Path, manifest: dict[str, Any], horizon: int, threads: int,
                 device: torch.device | None = None, precision: str = "fp32", group: distributed.Group | None = None):
        self.cfg, self.tc = cfg, cfg.train
        self.threads = threads
        self.threads_used = {threads}
        self.watch = SlowdownWatch()          # pinned counts: a sudden slowdown is reported once
        self.slow_warned = False
        self.device = device or torch.device("cpu")
        self.group = group or distributed.Group()
        # auto in a lone CPU process follows the machine's load; data-parallel ranks keep their share
        self.governor = (ThreadGovernor(threads) if cfg.train.threads == "auto" and self.group.local_world == 1
                         and self.device.type == "cpu" else None)
        self.precision = precision
        self.scaler = torch.amp.GradScaler(self.device.type, enabled=precision == "fp16")   # stage 2 under fp16
        self.no_scaler = torch.amp.GradScaler(self.device.type, enabled=False)
        self.model, self.header, self.stats, self.normalizer, self.out = model, header, stats, normalizer, out
        self.stage1_steps = 0 if cfg.train.init else stage1_steps(cfg)   # a warm start keeps its codebooks
        self.total = self.stage1_steps + self.tc.steps
        self.horizons = waypoint_horizons(manifest, horizon)
        self.best: dict[str, Any] = {}

    def fit(self, train: dict[str, torch.Tensor], val: dict[str, torch.Tensor],
            state: dict[str, Any] | None, pool: np.ndarray | None = None) -> dict[str, Any]:
        """``pool``: the sample indices an epoch draws from (see ``sample_pool``; default each once)."""
        pool = np.arange(train["target"].shape[0]) if pool is None else pool
        n = len(pool)
        bs = min(self.tc.batch_size, n)
        val_interval = self.tc.val_every or max(1, n // bs)
        start = 0
        opt = sched = None
        t0 = time.perf_counter()
        if state is None and not self.tc.init:
            fit_data(self.model, train["target"], train["target_mask"], self.normalizer.mean["target"],
                     self.normalizer.std["target"], self.tc.seed)                # BeT bins, ARBeT merges
        self.model.to(self.device)
        self.group.broadcast_module(self.model)    # one starting point for every process
        train = {k: v.to(self.device) for k, v in train.items()}                # moved once, kept there
        val = {k: v.to(self.device) for k, v in val.items()}
        if state is not None:
            start, self.best = state["step"], state["best"]
            self._restore_rng(state, start)
            if start < self.total:
                opt, sched = self._optimiser(self._stage(start))
                if state["stage"] == self._stage(start) and state["optimizer"] is not None:
                    opt.load_state_dict(state["optimizer"])
                    sched.load_state_dict(state["scheduler"])
                    if state.get("scaler"):
                        self.scaler.load_state_dict(state["scaler"])
        if self.group.main:
            self._truncate_log(start)
        # wall-clock seconds of training so far (carried across resumes): best.json's "wall_s"; kept out
        # of log.jsonl so that a resumed run's log matches an uninterrupted one byte for byte
        self.wall_offset = 0.0 if state is None else state.get("wall_s", 0.0)
        stage_seconds: dict[int, float] = {}
        stage_cpu: dict[int, float] = {}            # CPU seconds of this process (all its threads) in them
        bar = tqdm(total=self.total, initial=start, desc=f"train {self.cfg.model}",
                   disable=not self.tc.progress or not self.group.main)
        main = self.group.main
        targets = None                             # the frozen stage 1's per-sample policy targets
        with (self.out / LOG_FILE).open("a") if main else contextlib.nullcontext() as log:
            for step in range(start, self.total):
                stage = self._stage(step)
                local = step - (self.stage1_steps if stage == 2 else 0)
                if local == 0 or opt is None:
                    opt, sched = self._optimiser(stage)
                    (self.governor or self.watch).reset()   # a new stage has its own step time
                if stage == 2 and local == 0 and self.group.rank > 0:
                    torch.manual_seed(_rank_seed(self.tc.seed, self.group.rank))   # its own dropout stream
                self._set_mode(stage, training=True)
                if stage == 2 and targets is None:  # once per run (or resume): the RVQ-VAE is frozen now
                    targets = policy_targets(self.model, train["target"], train["target_mask"])
                t_step, c_step = time.perf_counter(), time.process_time()
                idx = pool[batch_indices(self.tc.seed, stage, local, n, bs)]
                if stage == 2:                     # stage 1 runs on the whole batch everywhere (class docstring)
                    idx = self.group.shard(idx)
                weight = len(idx) / bs             # this process's share of the batch
                idx = torch.from_numpy(idx).to(self.device)
                scaler = self.scaler if stage == 2 else self.no_scaler
                if stage == 1:
                    loss, logs = self.model.rvq_loss(train["target"][idx], train["target_mask"][idx])
                else:
                    with autocast(self.device, self.precision):
                        extra = {"targets": {k: v[idx] for k, v in targets.items()}} if targets else {}
                        loss, logs = self.model.policy_loss({k: train[k][idx] for k in OBS_KEYS if k in train},
                                                            train["target"][idx], train["target_mask"][idx], **extra)
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                params = [p for g in opt.param_groups for p in g["params"]]
                terms = torch.stack([loss.detach().float()] + [v.detach().float() for v in logs.values()])
                if stage == 2:                     # the global batch's gradient and logged terms
                    terms = self.group.all_reduce_grads(params, terms, weight)
                scaler.unscale_(opt)
                clip = self.tc.grad_clip if self.tc.grad_clip > 0 else float("inf")
                grad_norm = torch.nn.utils.clip_grad_norm_(params, clip, foreach=True)
                scaler.step(opt)
                scaler.update()
                lr = opt.param_groups[0]["lr"]
                sched.step()
                loss_value, *log_values = terms.tolist()
                step_seconds = time.perf_counter() - t_step
                stage_seconds[stage] = stage_seconds.get(stage, 0.0) + step_seconds
                stage_cpu[stage] = stage_cpu.get(stage, 0.0) + time.process_time() - c_step
                self._watch_speed(step_seconds, bar)
                record = {"step": step + 1, "stage": stage, "loss": loss_value, "lr": lr,
                          "grad_norm": float(grad_norm), **dict(zip(logs, log_values, strict=True))}
                stage_steps = self.stage1_steps if stage == 1 else self.tc.steps
                if stage == 1 and local + 1 == stage_steps:
                    self.group.broadcast_module(self.model)    # stage 2 starts from rank 0's RVQ-VAE everywhere
                if main:
                    _write_record(log, record)
                bar.update(1)
                bar.set_postfix({k: f"{v:.3g}" for k, v in record.items()
                                 if k in ("loss", "recon_loss", "code0_loss", "offset_loss", "usage0", "usage1")})
                if main and ((local + 1) % val_interval == 0 or local + 1 == stage_steps):
                    _write_record(log, self._validate(stage, step + 1, val, self._wall(t0)))
                if (step + 1) % self.tc.checkpoint_every == 0 or step + 1 in (self.stage1_steps, self.total):
                    stage_done = local + 1 == stage_steps
                    self._checkpoint(step + 1, stage, None if stage_done else opt, None if stage_done else sched,
                                     self._wall(t0))
        bar.close()
        seconds = time.perf_counter() - t0
        done = self.total - start
        return {"best": self.best, "steps": done, "seconds": seconds, "stage_seconds": stage_seconds,
                "stage_cpu_seconds": stage_cpu,
                "samples_per_s": done * bs / seconds if seconds > 0 else 0.0, "threads": self.threads,
                "threads_used": sorted(self.threads_used),
                "precision": self.precision, "device": str(self.device), "rank": self.group.rank,
                "world": self.group.world}

    def _watch_speed(self, seconds: float, bar: tqdm) -> None:
        """Follow other processes' load: with ``threads: auto`` the ``ThreadGovernor`` changes the
        thread count (a busy neighbour cannot stall one thread); with a pinned count a sudden
        slowdown is reported once."""
        if self.governor is not None:
            text = self.governor.observe(seconds)
            if text is not None:
                bar.write(f"train: {text}")
                self.threads = self.governor.threads
                self.threads_used.add(self.threads)
                torch.set_num_threads(self.threads)
            return
        if self.threads == 1 or self.slow_warned or not self.watch.observe(seconds):
            return
        best = self.watch.best * 1e3
        bar.write(f"train: steps slowed from {best:.0f} ms to >{self.watch.factor * best:.0f} ms with {self.threads} "
                  "threads: other processes share the CPU; --set train.threads=1 or auto is robust to that")
        self.slow_warned = True                # warn once; a pinned count stays

    def _wall(self, t0: float) -> float:
        return self.wall_offset + time.perf_counter() - t0

    def _stage(self, step: int) -> int:
        return 1 if step < self.stage1_steps else 2

    def _set_mode(self, stage: int, training: bool) -> None:
        self.model.train(training)
        if stage == 2 and hasattr(self.model, "rvq"):
            self.model.rvq.eval()          # frozen: no EMA codebook updates in stage 2

    def _optimiser(self, stage: int) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
        """AdamW over the stage's parameters (decay on matrices only) with warmup + cosine."""
        if stage == 1:
            params, lr, steps = self.model.stage1_parameters(), self.tc.rvq_lr, self.stage1_steps
        else:
            if hasattr(self.model, "rvq"):
                self.model.rvq.requires_grad_(False)
            params, lr, steps = self.model.policy_parameters(), self.tc.lr, self.tc.steps
        groups = [{"params": [p for p in params if p.dim() >= 2], "weight_decay": self.tc.weight_decay},
                  {"params": [p for p in params if p.dim() < 2], "weight_decay": 0.0}]
        opt = torch.optim.AdamW(groups, lr=lr, betas=self.tc.betas, fused=True)
        warmup, ratio = min(self.tc.warmup_steps, steps // 2), self.tc.min_lr_ratio
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, warmup, steps, ratio))
        return opt, sched

    @torch.no_grad()
    def _validate(self, stage: int, step: int, val: dict[str, torch.Tensor], wall_s: float) -> dict[str, Any]:
        """Stage 1: reconstruction error and code usage; stage 2: loss and greedy-plan L2 at 1..6 s."""
        self._set_mode(stage, training=False)
        record: dict[str, Any] = {"step": step, "stage": stage, "split": "val"}
        mask = val["target_mask"]
        if stage == 1:
            _, logs = self.model.rvq_loss(val["target"], mask)
            record.update({k: float(v) for k, v in logs.items()})
            chunk = self.model.rvq(val["target"], mask)["recon"]
            record["recon_ade_m"] = float(_masked_l2(self._metres(chunk, val["ego_raw"]), val["target_raw"], mask)
                                          .sum() / mask.sum().clamp_min(1))
            return record
        obs = observation_arrays(val)
        loss, logs = self.model.policy_loss(obs, val["target"], mask)
        record["loss"] = float(loss)
        record.update({k: float(v) for k, v in logs.items()})
        chunk, _, _ = self.model.plan(obs, 1, True, 1.0, None, None)
        err = _masked_l2(self._metres(chunk[:, 0], val["ego_raw"]), val["target_raw"], mask)   # (B, T)
        per_step = err.sum(0) / mask.sum(0).clamp_min(1)                                  # (T,)
        for name, k in self.horizons.items():
            record[f"l2_{name}"] = float(per_step[k])
        record["l2_avg"] = float(np.mean([record[f"l2_{name}"] for name in self.horizons]))
        if not self.best or record["l2_avg"] < self.best["l2_avg"]:
            self.best = {**{k: v for k, v in record.items() if k != "split"}, "wall_s": wall_s}
            write_best(self.out, self.model, self.best)
        return record

    def _metres(self, chunk: torch.Tensor, ego_state: torch.Tensor) -> torch.Tensor:
        """Normalised chunks (B, ..., T, 3) on the device, raw ego states (B, F) -> metres / radians there (the
        normaliser's statistics stay on the CPU; validation is rare enough for the round trip)."""
        return self.normalizer.untarget(chunk.cpu(), ego_state.cpu()).to(self.device)

    def _checkpoint(self, step: int, stage: int, opt: torch.optim.Optimizer | None,
                    sched: torch.optim.lr_scheduler.LambdaLR | None, wall_s: float) -> None:
        cuda = self.device.type == "cuda"
        rngs = self.group.gather({"cpu": torch.get_rng_state(),
                                  "cuda": torch.cuda.get_rng_state(self.device) if cuda else None})
        if not self.group.main:
            return
        state = {"step": step, "stage": stage, "best": self.best, "rng": rngs[0]["cpu"], "rng_ranks": rngs,
                 "wall_s": wall_s, "optimizer": None if opt is None else opt.state_dict(),
                 "scheduler": None if sched is None else sched.state_dict(),
                 "scaler": self.scaler.state_dict() if self.scaler.is_enabled() else None}
        write_checkpoint(self.out / CHECKPOINT_DIR, self.header, self.stats, self.model, state)

    def _restore_rng(self, state: dict[str, Any], step: int) -> None:
        """This process's RNG state from a checkpoint (see the class docstring)."""
        saved = state.get("rng_ranks") or [{"cpu": state["rng"], "cuda": None}]
        if len(saved) != self.group.world and self.group.rank > 0:
            print(f"train: rank {self.group.rank}: the checkpoint holds the RNG state of {len(saved)} processes, "
                  f"not {self.group.world}; this one's stream restarts from (seed, rank, step)")
            torch.manual_seed(_rank_seed(self.tc.seed, self.group.rank, step))
            return
        mine = saved[self.group.rank] if len(saved) == self.group.world else saved[0]
        torch.set_rng_state(mine["cpu"])
        if mine["cuda"] is not None and self.device.type == "cuda":
            torch.cuda.set_rng_state(mine["cuda"], self.device)

    def _truncate_log(self, step: int) -> None:
        """Drop log records after ``step`` (a killed run may have logged past its last checkpoint)."""
        path = self.out / LOG_FILE
        if not path.is_file():
            return
        keep = [line for line in path.read_text().splitlines() if line and json.loads(line)["step"] <= step]
        write_text(path, "".join(line + "\n" for line in keep))


def policy_targets(model: nn.Module, target: torch.Tensor, mask: torch.Tensor,
                   rows: int = 4096) -> dict[str, torch.Tensor]:
    """``model.policy_targets`` of every sample, target (N, T, 3) normalised and mask (N, T), in blocks
    of ``rows``; {} for a kind without them (see ``drivebet.model.registry``)."""
    if not hasattr(model, "policy_targets"):
        return {}
    parts = [model.policy_targets(target[i:i + rows], mask[i:i + rows]) for i in range(0, target.shape[0], rows)]
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def _masked_l2(pred: torch.Tensor, target: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """(B, T, 3) plans and targets in metres -> (B, T) x-y distance, 0 where mask is False."""
    return torch.linalg.vector_norm(pred[..., :2] - target[..., :2], dim=-1) * mask


def _rank_seed(seed: int, rank: int, step: int = 0) -> int:
    """The torch seed of data-parallel process ``rank`` (> 0) from the run's seed."""
    return int(np.random.SeedSequence([seed, rank, step]).generate_state(1)[0])


def _write_record(log, record: dict[str, Any]) -> None:
    log.write(json.dumps(record) + "\n")
    log.flush()

