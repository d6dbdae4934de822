"""Fault drills: kill -9 every pipeline stage at seeded random moments, rerun it, compare with an uninterrupted run.

    python scripts/fault_drills.py --moments 10 --work /tmp/drills [--only build train]

For each command (tiny configs, see ``commands``): one uninterrupted reference run, timed; then for
each of ``--moments`` moments drawn from a seeded RNG in (0.05, 0.9) x the reference duration: start the command
in its own process group, SIGKILL the whole group at that moment (workers included), check that
what it left is not taken as complete unless it equals the reference (``accepted_half_written``),
rerun the same command (``train`` with ``--resume``), and compare with the reference: every data
file byte for byte; for training ``log.jsonl`` line for line (bit-exact losses) and the weights; for
the closed loop every figure of ``metrics.json`` except wall-clock timings. Leftover temporary
siblings of the output (``.NAME.tmp-*`` and the like) after the rerun are counted as ``stale``.

Prints one line of counts per command and exits 1 if any rerun failed, differed, or a half-written
output was accepted. Heavy job: run it under the heavy lock on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
TINY = REPO / "configs" / "tiny"
TIMING_KEYS = {"plan_s", "sim_s", "wall_s", "steps_per_s", "planner_share", "timing", "config_path"}


@dataclass
class Drill:
    """One command under test: its argv (``{out}`` and ``{ref}`` are filled in), how its output is judged."""

    name: str
    argv: list[str]
    kind: str                      # "scenes" | "samples" | "run" | "report"
    rerun_extra: list[str] = field(default_factory=list)


def commands() -> list[Drill]:
    """The five drilled commands on the tiny configs; build, train and closed loop read reference outputs."""
    return [
        Drill("record-sumo", ["data", "record-sumo", "--config", str(TINY / "sumo.yaml"), "--scenes", "2",
                              "--workers", "2", "--seed", "0", "--out", "{out}"], "scenes"),
        Drill("record-highway", ["data", "record-highway", "--config", str(TINY / "highway.yaml"), "--episodes", "3",
                                 "--seed", "0", "--out", "{out}"], "scenes"),
        Drill("build", ["data", "build", "--config", str(TINY / "samples.yaml"), "--logs", "{ref}/record-highway",
                        "{ref}/record-sumo", "--out", "{out}", "--no-progress"], "samples"),
        Drill("train", ["train", "--config", str(TINY / "vqbet.yaml"), "--data", "{ref}/build", "--out", "{out}"],
              "run", ["--resume"]),
        Drill("closed-loop", ["eval", "closed-loop", "--planner", "expert", "--planner", "vqbet={ref}/train",
                              "--env", "highway-fast-v0", "--episodes", "2", "--seed", "1000", "--config",
                              str(TINY / "closed_loop.yaml"), "--out", "{out}"], "report"),
    ]


def _argv(drill: Drill, out: Path, ref: Path, rerun: bool = False) -> list[str]:
    args = [a.replace("{out}", str(out)).replace("{ref}", str(ref)) for a in drill.argv]
    return [sys.executable, "-m", "drivebet.cli", *args, *(drill.rerun_extra if rerun else [])]


def _env() -> dict[str, str]:
    return dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")


def run_to_end(argv: list[str]) -> tuple[int, float, str]:
    """Run a command to its end: (exit code, seconds, last stderr line)."""
    t0 = time.perf_counter()
    r = subprocess.run(argv, cwd=REPO, env=_env(), capture_output=True, text=True)
    return r.returncode, time.perf_counter() - t0, (r.stderr.strip().splitlines() or [""])[-1]


def run_and_kill(argv: list[str], after_s: float) -> tuple[bool, float]:
    """Start a command in its own process group and SIGKILL the group after ``after_s``: (True if it was still
    running (killed), False if it had already finished; the seconds it ran)."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(argv, cwd=REPO, env=_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    try:
        proc.wait(timeout=after_s)
        return False, time.perf_counter() - t0
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        return True, time.perf_counter() - t0


def kill_at_fraction(argv: list[str], out: Path, fraction: float, seconds: float,
                     tries: int = 3) -> tuple[bool, float]:
    """Kill a run at ``fraction`` of its length, estimated as ``seconds`` (the reference run's). A run that
    finishes first measured its own length (the machine's load changed since the reference): it is removed
    and run again, killed at ``fraction`` of that length, up to ``tries`` runs in all. Returns (killed, the
    latest length estimate)."""
    for _ in range(tries):
        shutil.rmtree(out, ignore_errors=True)
        killed, ran = run_and_kill(argv, fraction * seconds)
        if killed:
            return True, seconds
        seconds = ran
    return False, seconds


def _files(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def _figures(metrics: dict) -> dict:
    """metrics.json without wall-clock timings (the reproducible figures)."""
    if isinstance(metrics, dict):
        return {k: _figures(v) for k, v in metrics.items() if k not in TIMING_KEYS}
    if isinstance(metrics, list):
        return [_figures(v) for v in metrics]
    return metrics


def same_output(kind: str, out: Path, ref: Path) -> bool:
    """Whether ``out`` equals the reference output ``ref`` in what the command promises to reproduce."""
    if not out.is_dir():
        return False
    if kind in ("scenes", "samples"):
        return _files(out) == _files(ref)
    if kind == "run":
        files = ("log.jsonl", "model.safetensors", "checkpoint/model.safetensors")
        same = all((out / f).is_file() and (out / f).read_bytes() == (ref / f).read_bytes() for f in files)
        return same and _best(out) == _best(ref)
    return _figures(json.loads((out / "metrics.json").read_text())) == \
        _figures(json.loads((ref / "metrics.json").read_text()))


def _best(run: Path) -> dict:
    best = json.loads((run / "best.json").read_text())
    return {k: v for k, v in best.items() if k not in TIMING_KEYS}


def accepted_half_written(kind: str, out: Path, ref: Path) -> bool:
    """Whether what a kill left at ``out`` would be taken as complete by the next stage while it is not the
    reference (a reader that accepts the folder must find exactly the finished output)."""
    sys.path.insert(0, str(REPO))
    from drivebet.checkpoint import load_model, load_training_state
    from drivebet.errors import DrivebetError
    from drivebet.samples import read_manifest
    from drivebet.scenelog import read_scenes_index

    if not out.exists():
        return False
    try:
        if kind == "scenes":
            read_scenes_index(out)
        elif kind == "samples":
            read_manifest(out)
        elif kind == "report":
            json.loads((out / "metrics.json").read_text())
        else:  # a run: its checkpoint must load whole; the run is complete only once its last checkpoint is
            ckpt = out / "checkpoint"
            if ckpt.exists():
                load_model(ckpt)
                load_training_state(ckpt)
            if (out / "model.safetensors").exists():
                load_model(out)
            return False
    except (DrivebetError, OSError, ValueError):
        return False
    return not same_output(kind, out, ref)


def stale_temporaries(out: Path) -> list[str]:
    """Hidden siblings a killed writer left next to ``out`` (temporary, old or scratch copies)."""
    return sorted(p.name for p in out.parent.glob(f".{out.name}.*"))


def drill(d: Drill, work: Path, moments: int, seed: int) -> dict[str, int]:
    """Run one command's drills (its reference must already be in ``work/ref``); return the counts."""
    ref = work / "ref"
    counts = {"moments": 0, "killed": 0, "finished_before_kill": 0, "rerun_ok": 0, "rerun_differs": 0,
              "rerun_failed": 0, "accepted_half_written": 0, "stale": 0}
    code, reference, last = run_to_end(_argv(d, ref / d.name, ref))
    seconds = reference                      # the run's length as last measured
    if code != 0:
        raise SystemExit(f"{d.name}: reference run failed ({code}): {last}")
    rng = np.random.default_rng([seed, sum(map(ord, d.name))])
    for i, fraction in enumerate(rng.uniform(0.05, 0.9, moments)):
        out = work / f"{d.name}-{i}"
        counts["moments"] += 1
        killed, seconds = kill_at_fraction(_argv(d, out, ref), out, fraction, seconds)
        at = fraction * seconds
        counts["killed" if killed else "finished_before_kill"] += 1
        if accepted_half_written(d.kind, out, ref / d.name):
            counts["accepted_half_written"] += 1
            print(f"  {d.name} kill {i} at {at:.2f} s: a half-written output reads as complete", file=sys.stderr)
        code, _, last = run_to_end(_argv(d, out, ref, rerun=True))
        if code != 0:
            counts["rerun_failed"] += 1
            print(f"  {d.name} kill {i} at {at:.2f} s: rerun exited {code}: {last}", file=sys.stderr)
        elif same_output(d.kind, out, ref / d.name):
            counts["rerun_ok"] += 1
        else:
            counts["rerun_differs"] += 1
            print(f"  {d.name} kill {i} at {at:.2f} s: rerun differs from the uninterrupted run", file=sys.stderr)
        stale = stale_temporaries(out)
        if stale:
            counts["stale"] += 1
            print(f"  {d.name} kill {i} at {at:.2f} s: stale temporaries {stale}", file=sys.stderr)
        shutil.rmtree(out, ignore_errors=True)
    counts["reference_s"] = round(reference, 1)
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--moments", type=int, default=10, help="kills per command (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill moments (default 0)")
    parser.add_argument("--work", type=Path, required=True, help="scratch folder (emptied first)")
    parser.add_argument("--only", nargs="+", default=None, help="drill only these commands (their references "
                        "and those they read are still made)")
    args = parser.parse_args(argv)
    shutil.rmtree(args.work, ignore_errors=True)
    args.work.mkdir(parents=True)
    failed = False
    for d in commands():
        counts = drill(d, args.work, args.moments if args.only is None or d.name in args.only else 0, args.seed)
        if counts["moments"]:
            print(f"{d.name:<15} " + "  ".join(f"{k} {v}" for k, v in counts.items()), flush=True)
        failed |= bool(counts["rerun_failed"] or counts["rerun_differs"] or counts["accepted_half_written"])
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
