"""Runs the demo's stage table: each stage once, in order, in this process or a second one, with its wall time."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from drivebet.checkpoint import CHECKPOINT_DIR
from drivebet.errors import DrivebetError
from drivebet.io import write_json
from eval.demo.stages import TRAIN_DONE, Stage

STAGES_FILE = "stages.json"


@dataclass
class _Job:
    """A stage running in a second process; ``ended`` gets the time its process exited."""

    stage: Stage
    start: float
    process: subprocess.Popen
    log: Path
    waiter: threading.Thread
    ended: list[float]


class StageRunner:
    """Runs stages once: a stage whose ``done`` marker exists is skipped; wall times are kept in DIR/stages.json.

    ``times`` holds the wall seconds each stage added to the demo; a stage run in the background adds only
    the time the demo waited for it, and its own wall time goes to ``own``, so the sum of ``times`` is the
    demo's wall time."""

    def __init__(self, out: Path, tag: str = "demo"):
        self.out, self.tag = out, tag
        self.path = out / STAGES_FILE
        saved = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.times: dict[str, float] = saved.get("added_s", saved)
        self.own: dict[str, float] = saved.get("own_s", {})

    def run_all(self, stages: list[Stage]) -> None:
        """Every stage in order; a background stage is waited for before the first stage that reads its
        output, and at the end."""
        jobs: dict[Path, _Job] = {}
        for stage in stages:
            for path in stage.inputs:
                if path in jobs:
                    self._finish(jobs.pop(path))
            if _skip(stage, self.tag):
                continue
            if stage.background:
                jobs[stage.output] = self._start(stage)
            else:
                self._run(stage)
        for job in jobs.values():
            self._finish(job)

    def _save(self) -> None:
        write_json(self.path, {"added_s": self.times, "own_s": self.own})

    def _run(self, stage: Stage) -> None:
        print(f"[{self.tag}] {stage.name} ...", flush=True)
        t0 = time.perf_counter()
        argv = _command(stage)
        print(f"\n$ drivebet {' '.join(argv)}", flush=True)
        from drivebet.cli import main

        with _environment(stage.env):
            rc = main(argv)
        if rc != 0:
            raise DrivebetError(f"{self.tag} stage `{stage.name}` (drivebet {' '.join(argv[:2])}) failed with exit "
                                f"code {rc}")
        _mark_trained(stage)
        self.times[stage.name] = time.perf_counter() - t0
        self.own.pop(stage.name, None)
        self._save()

    def _start(self, stage: Stage) -> _Job:
        """Start ``drivebet COMMAND`` as a second process, its output to DIR/stage_logs/."""
        log = self.out / "stage_logs" / (stage.name.replace(" ", "_").replace(":", "") + ".log")
        log.parent.mkdir(parents=True, exist_ok=True)
        argv = _command(stage)
        print(f"[{self.tag}] {stage.name} in the background (output: {log}) ...\n$ drivebet {' '.join(argv)}", flush=True)
        t0 = time.perf_counter()
        with log.open("w") as f, _environment(stage.env):
            proc = subprocess.Popen([sys.executable, "-m", "drivebet.cli", *argv], stdout=f, stderr=subprocess.STDOUT)
        ended: list[float] = []   # when the process exited: its own wall time, whenever the demo gets to wait
        waiter = threading.Thread(target=lambda: (proc.wait(), ended.append(time.perf_counter())), daemon=True)
        waiter.start()
        return _Job(stage, t0, proc, log, waiter, ended)

    def _finish(self, job: _Job) -> None:
        """Wait for a background stage; a failure raises with its log's path."""
        t_wait = time.perf_counter()
        job.waiter.join()
        rc = job.process.returncode
        if rc != 0:
            tail = "".join(job.log.read_text().splitlines(keepends=True)[-5:])
            raise DrivebetError(f"{self.tag} stage `{job.stage.name}` failed with exit code {rc} (output: {job.log}):\n{tail}")
        _mark_trained(job.stage)
        self.times[job.stage.name] = max(0.0, job.ended[0] - t_wait)
        self.own[job.stage.name] = job.ended[0] - job.start
        self._save()


@contextlib.contextmanager
def _environment(env: dict[str, str] | None) -> Iterator[None]:
    """``env`` set in ``os.environ`` for the block (a variable the process already has keeps its value), then
    the environment as it was."""
    added = {k: v for k, v in (env or {}).items() if k not in os.environ}
    os.environ.update(added)
    try:
        yield
    finally:
        for k in added:
            os.environ.pop(k, None)


def _skip(stage: Stage, tag: str) -> bool:
    """True (and says so) when the stage's output is complete."""
    done = stage.output / stage.done
    if done.exists():
        print(f"[{tag}] {stage.name}: done already ({done}), skipped", flush=True)
    return done.exists()


def _command(stage: Stage) -> list[str]:
    """The stage's command now: a training run (or seed group, ``seed-S/``) with a checkpoint resumes; one
    interrupted before its first checkpoint is removed and starts afresh."""
    if stage.resume is None:
        return stage.command
    if (stage.output / CHECKPOINT_DIR).exists() or any(stage.output.glob(f"seed-*/{CHECKPOINT_DIR}")):
        return stage.resume
    if stage.output.exists():
        shutil.rmtree(stage.output)  # nothing to keep
    return stage.command


def _mark_trained(stage: Stage) -> None:
    """A training stage's completion marker (``drivebet train`` writes none of its own)."""
    if stage.resume is not None:
        write_json(stage.output / TRAIN_DONE, {"run": str(stage.output)})
