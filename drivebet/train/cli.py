"""``drivebet train``: its arguments, the config it trains with (``--config``, or a resumed run's own) and the
summary it prints."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from drivebet import distributed
from drivebet.checkpoint import CHECKPOINT_DIR, has_header, read_header
from drivebet.cliargs import add_set_argument, positive_int
from drivebet.config import apply_overrides, default_config_path, from_dict, load_config, to_dict
from drivebet.errors import ConfigError
from drivebet.model import kernels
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
