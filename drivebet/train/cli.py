"""``drivebet train``: its arguments, the config it trains with (``--config``, or a resumed run's own), the
summary it prints, and ``--seeds``: one run per seed into a seed group (``drivebet.seed_group``)."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from drivebet import distributed
from drivebet.checkpoint import CHECKPOINT_DIR, LOG_FILE, has_header, read_header
from drivebet.cliargs import add_set_argument, positive_int, seed_arg
from drivebet.config import apply_overrides, default_config_path, from_dict, load_config, to_dict
from drivebet.errors import ConfigError, DataError
from drivebet.integrity import read_file_list
from drivebet.model import kernels
from drivebet.seed_group import (
    SEED_GROUP_FILE,
    is_seed_group,
    read_seed_group,
    seed_run_name,
    write_seed_group,
)
from drivebet.train.run import train
from drivebet.train_config import RunConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help="run config YAML (default: configs/vqbet.yaml; with --resume: the run's own config)")
    parser.add_argument("--data", required=True, help="samples folder written by `drivebet data build`")
    parser.add_argument("--out", required=True, help="run folder to create (or to continue with --resume)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the run in --out from its latest checkpoint")
    parser.add_argument("--init", default=None, metavar="RUN",
                        help="warm start from a trained run of the same model (e.g. a DAgger round): its weights "
                             "and normalisation stats, no stage 1; the same as --set train.init=RUN. With --seeds, a "
                             "seed group: each seed's run starts from the group's run of the same seed")
    parser.add_argument("--ddp", type=positive_int, default=None, metavar="N",
                        help="data-parallel training in N processes on this machine (gloo on the CPU, NCCL on "
                             "CUDA; each takes 1/N of every batch of train.batch_size; rank 0 writes the run "
                             "folder). Several machines: torchrun --nnodes M --nproc-per-node N -m drivebet train ...")
    parser.add_argument("--seeds", type=seed_arg, nargs="+", default=None, metavar="S",
                        help="a seed group: one run per seed into OUT/seed-S, one after another, each as "
                             "--out OUT/seed-S --set train.seed=S would train it, then OUT/seeds.json once all are "
                             "complete; with --resume the unfinished runs continue and the finished ones are skipped")
    add_set_argument(parser, "train.steps=200")


def run(args: argparse.Namespace) -> int:
    overrides = list(args.overrides) + ([f"train.init={args.init}"] if args.init else [])
    if args.seeds is not None:
        return run_seeds(args, overrides)
    return train_one(args, resolve_config(args.config, args.out, args.resume, overrides), args.out)


def train_one(args: argparse.Namespace, cfg: RunConfig, out: str | Path) -> int:
    """Train ``cfg`` into ``out`` (data-parallel in ``--ddp`` processes when given); the exit status."""
    if args.ddp:
        return distributed.launch(args.ddp, train_and_report, cfg, args.data, out, args.resume)
    train_and_report(cfg, args.data, out, args.resume)
    return 0


def run_seeds(args: argparse.Namespace, overrides: list[str]) -> int:
    """``--seeds``: train the group's runs in order (skipping, with ``--resume``, those already finished), then
    write ``OUT/seeds.json``. Every seed's config is resolved before the first run starts, so a bad ``--set``
    fails before any training."""
    seeds, out = check_seeds(args.seeds, overrides), Path(args.out)
    if distributed.env_ranks()[1] > 1:
        raise ConfigError("--seeds: under torchrun every process would train the whole group; start one torchrun "
                          "per seed (--out OUT/seed-S --set train.seed=S), or use --seeds with --ddp N")
    if not args.resume and out.exists() and any(out.iterdir()):
        raise DataError(f"{out}: seed group folder exists and is not empty (pass --resume to continue it)")
    if args.resume and is_seed_group(out):
        have = [s for s, _ in read_seed_group(out)]
        if have != seeds:
            raise ConfigError(f"--seeds: {seeds} but {out / SEED_GROUP_FILE} holds seeds {have}")
    folders = [out / seed_run_name(s) for s in seeds]
    started = [f for f in folders if (f / CHECKPOINT_DIR).is_dir() or has_header(f)]
    cfgs = [resolve_config(args.config, f if f in started or not started else started[0], args.resume,
                           init_per_seed(overrides, s) + [f"train.seed={s}"]) for s, f in zip(seeds, folders, strict=True)]
    for i, (seed, folder, cfg) in enumerate(zip(seeds, folders, cfgs, strict=True), 1):
        if args.resume and finished(folder, cfg):
            print(f"seed {seed} ({i}/{len(seeds)}): {folder} is finished, skipped")
            continue
        print(f"seed {seed} ({i}/{len(seeds)}): training {folder}")
        rc = train_one(args, cfg, folder)
        if rc:
            return rc
    path = write_seed_group(out, seeds)
    print(f"wrote {path}: {len(seeds)} runs, seeds {' '.join(map(str, seeds))}")
    return 0


def _override_key(override: str) -> str:
    """The key of a ``--set KEY=VALUE`` override."""
    return override.partition("=")[0].strip()


def init_per_seed(overrides: list[str], seed: int) -> list[str]:
    """``overrides`` for seed ``seed``'s run of a group: a ``train.init`` that names a seed group becomes that
    group's run of the same seed (a ConfigError when the group has none); a single run stays as it is."""
    inits = [i for i, o in enumerate(overrides) if _override_key(o) == "train.init"]
    if not inits:
        return list(overrides)
    init = overrides[inits[-1]].partition("=")[2].strip()
    if not init or not is_seed_group(init):
        return list(overrides)
    runs = dict(read_seed_group(init))
    if seed not in runs:
        raise ConfigError(f"--init {init}: the seed group holds seeds {sorted(runs)}, not seed {seed}")
    return [o for i, o in enumerate(overrides) if i not in inits] + [f"train.init={runs[seed]}"]


def check_seeds(seeds: list[int], overrides: list[str]) -> list[int]:
    """``--seeds`` checked: no seed twice, and no ``--set train.seed`` beside it (each run's seed is its own)."""
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise ConfigError(f"--seeds: seed {twice[0]} is given twice in {seeds}")
    fixed = [o for o in overrides if _override_key(o) == "train.seed"]
    if fixed:
        raise ConfigError(f"--seeds: --set {fixed[0]} fixes the seed of every run; --seeds sets train.seed per run")
    return list(seeds)


def finished(folder: Path, cfg: RunConfig) -> bool:
    """Whether the run in ``folder`` completed its training (its ``files.json`` lists ``log.jsonl``, which the
    run writes last) for ``cfg``'s number of steps (a resumed group may raise ``train.steps``)."""
    listing = read_file_list(folder)
    if listing is None or LOG_FILE in listing["unlisted"] or not has_header(folder):
        return False
    return read_header(folder)[1].train.steps == cfg.train.steps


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
