"""Stage-2 training speed of 1 process vs N data-parallel processes (README "Scaling out").

Each figure is its own process tree (``--one`` / ``--ddp N`` re-run this script), 1 thread per
process, same global batch; the runs alternate (1, N, 1, N, ...) so that a load change on the
machine shows as a spread rather than as a bias. Prints one line per run: stage-2 ms/step (wall
and rank 0's CPU time: a busy machine stretches the first, hardly the second), samples/s, and
the CPU seconds of the whole process tree (imports and data loading included).

    python scripts/ddp_speed.py --data /work/demo_out/samples --steps 40 --rounds 2
"""

from __future__ import annotations

import argparse
import re
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

from drivebet import distributed
from drivebet.config import default_config_path, load_config
from drivebet.train import train
from drivebet.train_config import RunConfig


def _job(cfg: RunConfig, data: str, out: str) -> None:
    summary = train(cfg, data, out)
    if summary["rank"] == 0:
        seconds, cpu = summary["stage_seconds"][2], summary["stage_cpu_seconds"][2]
        print(f"stage2 {seconds / cfg.train.steps * 1e3:.1f} ms/step "
              f"({cpu / cfg.train.steps * 1e3:.1f} ms CPU per process), "
              f"{cfg.train.steps * cfg.train.batch_size / seconds:.0f} samples/s", flush=True)


def _timing_config(config: str, steps: int, overrides: list[str]) -> RunConfig:
    return load_config(config, RunConfig, ["train.rvq_steps=2", f"train.steps={steps}", "train.threads=1",
                                           "train.val_every=1000000000", "train.checkpoint_every=1000000000",
                                           "train.progress=false", *overrides])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True)
    parser.add_argument("--config", default=str(default_config_path("vqbet.yaml")))
    parser.add_argument("--steps", type=int, default=40, help="stage-2 steps per run")
    parser.add_argument("--procs", type=int, default=2, help="N for the data-parallel runs")
    parser.add_argument("--rounds", type=int, default=2, help="1-process / N-process pairs")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--worker", type=int, default=0, help=argparse.SUPPRESS)
    args = parser.parse_args()
    cfg = _timing_config(args.config, args.steps, args.overrides)
    if args.worker:
        out = str(Path(tempfile.mkdtemp(prefix="ddp-speed-")) / "run")
        if args.worker == 1:
            _job(cfg, args.data, out)
        else:
            sys.exit(distributed.launch(args.worker, _job, cfg, args.data, out))
        return
    print(f"{args.config}: batch {cfg.train.batch_size}, {args.steps} stage-2 steps per run, 1 thread per process")
    for _ in range(args.rounds):
        for n in (1, args.procs):
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            done = subprocess.run([sys.executable, __file__, "--worker", str(n), "--data", args.data,
                                   "--config", args.config, "--steps", str(args.steps)]
                                  + [a for o in args.overrides for a in ("--set", o)],
                                  capture_output=True, text=True, check=True)
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            line = re.search(r"stage2 .*", done.stdout).group(0)
            print(f"{n} process{'es' if n > 1 else ''}: {line} (process tree: {cpu:.1f} CPU s)", flush=True)


if __name__ == "__main__":
    main()
