"""The training loop: ``Trainer`` runs a run's steps (stage 1 where its kind has one, then the policy),
validates, logs and checkpoints; the learning-rate schedule and the validation horizons."""

from __future__ import annotations

import contextlib
import json
import math
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import torch
from tqdm import tqdm

from drivebet import distributed
from drivebet.checkpoint import CHECKPOINT_DIR, LOG_FILE, write_best, write_checkpoint
from drivebet.cpu import SlowdownWatch, ThreadGovernor
from drivebet.device import autocast
from drivebet.io import write_text
from drivebet.model.config import COMMAND_NAMES, FREE_COMMAND
from drivebet.model.protocol import FitsData, PlannerModel, PolicyTargets, Stage1
from drivebet.model.registry import MODEL_KINDS, stage1_steps
from drivebet.normalize import Normalizer
from drivebet.samples import OBS_KEYS, observation_arrays
from drivebet.train.sampling import batch_indices, blocked_tells, command_drops, refused_keeps
from drivebet.train_config import RunConfig


def lr_factor(step: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warmup over ``warmup`` steps, then cosine from 1 to ``min_ratio`` at ``total``."""
    if step < warmup:
        return (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def waypoint_horizons(manifest: dict[str, Any], horizon: int) -> dict[str, int]:
    """{"1s": waypoint index, ...} for each whole second the T waypoints reach (2 Hz unless the
    manifest's observation config says otherwise)."""
    hz = float(manifest["config"].get("observation", {}).get("future_hz", 2.0))
    seconds = int(horizon / hz + 1e-9)
    return {f"{s}s": round(s * hz) - 1 for s in range(1, seconds + 1)}


class Trainer:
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

    def __init__(self, cfg: RunConfig, model: PlannerModel, header: dict[str, Any], stats: dict[str, Any],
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
        self.kind = MODEL_KINDS[cfg.model]        # the optional hooks the model has
        self.stage1_steps = 0 if cfg.train.init else stage1_steps(cfg)   # a warm start keeps its codebooks
        self.total = self.stage1_steps + self.tc.steps
        self.horizons = waypoint_horizons(manifest, horizon)
        self.best: dict[str, Any] = {}

    def fit(self, train: dict[str, torch.Tensor], val: dict[str, torch.Tensor],
            state: dict[str, Any] | None, pool: np.ndarray | None = None,
            refused: np.ndarray | None = None, blocked: np.ndarray | None = None,
            stage1_pool: np.ndarray | None = None) -> dict[str, Any]:
        """Run the steps from ``state``'s (None: step 0) to the end; ``pool``: the sample indices an epoch
        draws from (see ``sample_pool``; default each once); ``refused``: (N,) bool, the refused-wish train
        samples (``refused_command``; needed for ``train.refused_keep``); ``blocked``: (N,) int8, the train
        samples' ``blocked_sides`` (needed for ``train.blocked_told``); ``stage1_pool``: stage 1's own pool
        (``train.rvq_repeat_braking``; default ``pool``). Returns ``train``'s summary."""
        self.pool = np.arange(train["target"].shape[0]) if pool is None else pool
        self.stage1_pool = self.pool if stage1_pool is None else stage1_pool
        self.refused, self.blocked = refused, blocked
        self.bs = min(self.tc.batch_size, len(self.pool))
        self.val_interval = self.tc.val_every or max(1, len(self.pool) // self.bs)
        self.t0 = time.perf_counter()
        if state is None and not self.tc.init and self.kind.fits_data:
            cast(FitsData, self.model).fit_data(train["target"], train["target_mask"], self.normalizer.mean["target"],
                                                self.normalizer.std["target"], self.tc.seed)
        self.model.to(self.device)
        self.group.broadcast_module(self.model)    # one starting point for every process
        train = {k: v.to(self.device) for k, v in train.items()}                # moved once, kept there
        val = {k: v.to(self.device) for k, v in val.items()}
        start, opt, sched = self._restore(state)
        if self.group.main:
            self._truncate_log(start)
        # wall-clock seconds of training so far (carried across resumes): best.json's "wall_s"; kept out
        # of log.jsonl so that a resumed run's log matches an uninterrupted one byte for byte
        self.wall_offset = 0.0 if state is None else state.get("wall_s", 0.0)
        self.stage_seconds: dict[int, float] = {}
        self.stage_cpu: dict[int, float] = {}       # CPU seconds of this process (all its threads) in them
        self.targets: dict[str, torch.Tensor] | None = None   # the frozen stage 1's per-sample policy targets
        bar = tqdm(total=self.total, initial=start, desc=f"train {self.cfg.model}",
                   disable=not self.tc.progress or not self.group.main)
        with (self.out / LOG_FILE).open("a") if self.group.main else contextlib.nullcontext() as log:
            for step in range(start, self.total):
                stage = self._stage(step)
                local = step - (self.stage1_steps if stage == 2 else 0)
                if local == 0 or opt is None:
                    opt, sched = self._optimiser(stage)
                    (self.governor or self.watch).reset()   # a new stage has its own step time
                record = self._step(step, stage, local, opt, sched, train, bar)
                self._after_step(step, stage, local, record, opt, sched, val, log, bar)
        bar.close()
        seconds = time.perf_counter() - self.t0
        done = self.total - start
        return {"best": self.best, "steps": done, "seconds": seconds, "stage_seconds": self.stage_seconds,
                "stage_cpu_seconds": self.stage_cpu,
                "samples_per_s": done * self.bs / seconds if seconds > 0 else 0.0, "threads": self.threads,
                "threads_used": sorted(self.threads_used),
                "precision": self.precision, "device": str(self.device), "rank": self.group.rank,
                "world": self.group.world}

    def _restore(self, state: dict[str, Any] | None) -> tuple[int, Any, Any]:
        """(first step, optimiser, scheduler) from a checkpoint's ``state`` (None: step 0, and the loop makes
        the optimiser); the RNG and the best figure are restored too."""
        if state is None:
            return 0, None, None
        start, self.best = state["step"], state["best"]
        self._restore_rng(state, start)
        if start >= self.total:
            return start, None, None
        opt, sched = self._optimiser(self._stage(start))
        if state["stage"] == self._stage(start) and state["optimizer"] is not None:
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            if state.get("scaler"):
                self.scaler.load_state_dict(state["scaler"])
        return start, opt, sched

    def _step(self, step: int, stage: int, local: int, opt: torch.optim.Optimizer,
              sched: torch.optim.lr_scheduler.LambdaLR, train: dict[str, torch.Tensor], bar: tqdm) -> dict[str, Any]:
        """One optimisation step of ``stage`` (``local``: its index within the stage) -> its log record."""
        if stage == 2 and local == 0 and self.group.rank > 0:
            torch.manual_seed(_rank_seed(self.tc.seed, self.group.rank))   # its own dropout stream
        self._set_mode(stage, training=True)
        if stage == 2 and self.targets is None:  # once per run (or resume): stage 1 is frozen now
            self.targets = (policy_targets(cast(PolicyTargets, self.model), train["target"], train["target_mask"])
                            if self.kind.policy_targets else {})
        t_step, c_step = time.perf_counter(), time.process_time()
        pool = self.stage1_pool if stage == 1 else self.pool
        idx = pool[batch_indices(self.tc.seed, stage, local, len(pool), self.bs)]
        drops = self._command_drops(local, len(idx)) if stage == 2 else None
        keeps = (refused_keeps(self.tc.seed, local, self.refused[idx], self.tc.refused_keep)
                 if stage == 2 and self.refused is not None else None)
        tells = (blocked_tells(self.tc.seed, local, self.blocked[idx], self.tc.blocked_told)
                 if stage == 2 and self.blocked is not None else None)
        if stage == 2:                     # stage 1 runs on the whole batch everywhere (class docstring)
            idx = self.group.shard(idx)
            drops, keeps, tells = (None if m is None else torch.from_numpy(self.group.shard(m)).to(self.device)
                                   for m in (drops, keeps, tells))
        weight = len(idx) / self.bs        # this process's share of the batch
        idx = torch.from_numpy(idx).to(self.device)
        scaler = self.scaler if stage == 2 else self.no_scaler
        if stage == 1:
            loss, logs = cast(Stage1, self.model).stage1_loss(train["target"][idx], train["target_mask"][idx])
        else:
            with autocast(self.device, self.precision):
                extra = {"targets": {k: v[idx] for k, v in self.targets.items()}} if self.targets else {}
                obs = {k: train[k][idx] for k in OBS_KEYS if k in train}
                if tells is not None:      # a blocked keep sample -> told towards the blocked lane (train.blocked_told)
                    obs["command"] = torch.where(tells > 0, tells, obs["command"])
                if keeps is not None:      # a refused-wish command -> keep (train.refused_keep)
                    obs["command"] = obs["command"].masked_fill(keeps, COMMAND_NAMES.index("keep"))
                if drops is not None:      # the hindsight command -> free (train.command_dropout)
                    obs["command"] = obs["command"].masked_fill(drops, FREE_COMMAND)
                loss, logs = self.model.policy_loss(obs, train["target"][idx], train["target_mask"][idx], **extra)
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
        self.stage_seconds[stage] = self.stage_seconds.get(stage, 0.0) + step_seconds
        self.stage_cpu[stage] = self.stage_cpu.get(stage, 0.0) + time.process_time() - c_step
        self._watch_speed(step_seconds, bar)
        return {"step": step + 1, "stage": stage, "loss": loss_value, "lr": lr,
                "grad_norm": float(grad_norm), **dict(zip(logs, log_values, strict=True))}

    def _command_drops(self, local: int, rows: int) -> np.ndarray | None:
        """Which rows of stage-2 step ``local``'s global batch train under the free command (``command_drops``);
        None for a run without a free command."""
        enc = self.cfg.encoder
        return command_drops(self.tc.seed, local, rows, self.tc.command_dropout) if "free" in enc.commands else None

    def _after_step(self, step: int, stage: int, local: int, record: dict[str, Any], opt: torch.optim.Optimizer,
                    sched: torch.optim.lr_scheduler.LambdaLR, val: dict[str, torch.Tensor], log: Any,
                    bar: tqdm) -> None:
        """Log the step's ``record``; validate and checkpoint where due."""
        main = self.group.main
        stage_steps = self.stage1_steps if stage == 1 else self.tc.steps
        if stage == 1 and local + 1 == stage_steps:
            self.group.broadcast_module(self.model)    # stage 2 starts from rank 0's stage 1 everywhere
        if main:
            _write_record(log, record)
        bar.update(1)
        bar.set_postfix({k: f"{v:.3g}" for k, v in record.items()
                         if k in ("loss", "recon_loss", "code0_loss", "offset_loss", "usage0", "usage1")})
        if main and ((local + 1) % self.val_interval == 0 or local + 1 == stage_steps):
            _write_record(log, self._validate(stage, step + 1, val, self._wall(self.t0)))
        if (step + 1) % self.tc.checkpoint_every == 0 or step + 1 in (self.stage1_steps, self.total):
            stage_done = local + 1 == stage_steps
            self._checkpoint(step + 1, stage, None if stage_done else opt, None if stage_done else sched,
                             self._wall(self.t0))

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
        if stage == 2 and self.kind.stage1:
            cast(Stage1, self.model).freeze_stage1()   # frozen: no EMA codebook updates in stage 2

    def _optimiser(self, stage: int) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
        """AdamW over the stage's parameters (decay on matrices only) with warmup + cosine."""
        if stage == 1:
            params, lr, steps = cast(Stage1, self.model).stage1_parameters(), self.tc.rvq_lr, self.stage1_steps
        else:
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
            stage1 = cast(Stage1, self.model)
            _, logs = stage1.stage1_loss(val["target"], mask)
            record.update({k: float(v) for k, v in logs.items()})
            chunk = stage1.stage1_reconstruction(val["target"], mask)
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


def policy_targets(model: PolicyTargets, target: torch.Tensor, mask: torch.Tensor,
                   rows: int = 4096) -> dict[str, torch.Tensor]:
    """``model.policy_targets`` of every sample, target (N, T, 3) normalised and mask (N, T), in blocks
    of ``rows`` (a kind declaring ``policy_targets``: ``drivebet.model.registry``)."""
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
