"""Scaling curve of the task-parallel jobs: 1 vs 2 workers, local and Ray backends (README "Scaling out").

Runs each job as its own ``drivebet`` process per (backend, workers) and prints one markdown row
each: wall-clock seconds and the CPU seconds of the process and its waited-for children (local
workers; a Ray instance's workers are not its children, so their CPU is not counted). Checks that
every run of a job wrote the same bytes as the first (closed loop: metrics.json less timings).

    python scripts/scaling_curve.py --jobs record build closed-loop --out /tmp/curve
"""

from __future__ import annotations

import argparse
import hashlib
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

RUNS = [("local", 1), ("local", 2), ("ray", 1), ("ray", 2)]


def _digest(folder: Path) -> str:
    """Hash of every file under ``folder`` (metrics.json without the wall-clock timings)."""
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if not p.is_file() or p.suffix in (".png", ".gif") or p.name == "report.md":
            continue
        data = p.read_bytes()
        if p.name == "metrics.json":
            m = json.loads(data)
            for d in m["drivers"].values():
                d.pop("timing")
            data = json.dumps(m, sort_keys=True).encode()
        h.update(str(p.relative_to(folder)).encode() + data)
    return h.hexdigest()[:12]


def job_args(job: str, out: Path, episodes: int, run: str | None, logs: list[str] | None) -> list[str]:
    if job == "record":
        return ["data", "record-highway", "--config", "configs/highway-fast.yaml", "--episodes", str(episodes),
                "--seed", "0"]
    if job == "build":
        return ["data", "build", "--logs", *(logs or [str(out / "record-local-1")]), "--no-progress"]
    drivers = ["--planner", f"mlp={run}"] if run else ["--planner", "expert"]
    return ["eval", "closed-loop", *drivers, "--episodes", str(episodes), "--seed", "0"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", nargs="+", choices=["record", "build", "closed-loop"], default=["record"])
    parser.add_argument("--out", type=Path, required=True, help="scratch folder for the outputs")
    parser.add_argument("--episodes", type=int, default=8, help="episodes recorded / driven (default 8)")
    parser.add_argument("--run", default=None, help="closed loop: an mlp run folder (default: the expert drives)")
    parser.add_argument("--logs", nargs="+", default=None,
                        help="build: scene-log folders (default: the record job's local:1 output)")
    parser.add_argument("--runs", nargs="+", default=[f"{b}:{w}" for b, w in RUNS], metavar="BACKEND:WORKERS",
                        help="which runs (default: local:1 local:2 ray:1 ray:2)")
    parser.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="config override passed to every run (repeatable)")
    args = parser.parse_args()
    runs = [(r.split(":")[0], int(r.split(":")[1])) for r in args.runs]
    print("| job | backend | workers | wall s | CPU s (process + local workers) | output |")
    print("| --- | --- | ---: | ---: | ---: | --- |")
    for job in args.jobs:
        first = None
        for backend, workers in runs:
            out = args.out / f"{job}-{backend}-{workers}"
            cmd = [sys.executable, "-m", "drivebet.cli", *job_args(job, args.out, args.episodes, args.run, args.logs),
                   "--out", str(out), "--workers", str(workers), "--backend", backend,
                   *(x for o in args.overrides for x in ("--set", o))]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            wall = time.perf_counter() - t0
            after = resource.getrusage(resource.RUSAGE_CHILDREN)
            cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
            digest = _digest(out)
            first = first or digest
            same = f"{digest}, same bytes" if digest == first else f"{digest}: DIFFERENT from {first}"
            print(f"| {job} | {backend} | {workers} | {wall:.1f} | {cpu:.1f} | {same} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
