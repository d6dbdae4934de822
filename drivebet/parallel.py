"""Run independent tasks (one per scene or episode) in-process, in local worker processes or on Ray.

A task is a picklable top-level function and its arguments. ``run_tasks`` yields the outcomes
in task order, whatever order they finish in, so a driver that writes each result as it comes
writes the same bytes for any backend and worker count. Backends (``Backend``):

- ``local`` (default): with one worker and no ``fresh_process`` the tasks run in this process;
  otherwise in 'spawn' worker processes of this machine (a fresh process per task with
  ``fresh_process``, e.g. libsumo's one simulation per process).
- ``ray``: Ray tasks, on the cluster at ``address`` (``ray start --head`` prints it) or on a
  local Ray instance started with ``workers`` CPUs. ``ray`` is an optional extra
  (``pip install -e .[ray]``) imported (by ``drivebet.executors``) only when this backend is chosen.

Failures: a task whose worker dies (killed, segfault) or that raises is retried once (on Ray
the worker deaths are retried by Ray's ``max_retries``); one that fails twice, or runs longer
than ``timeout_s`` (killed, not retried), comes back as a failed ``Outcome`` naming the reason.
A ``drivebet.errors.DrivebetError`` raised by a task (bad input, bad config) is not retried: it
is raised in the driver at once, as it would be in-process.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from drivebet.errors import ConfigError, DataError, DrivebetError
from drivebet.executors import ATTEMPTS, RAY_INSTALL_HINT, Executor, make_executor
from drivebet.scenelog import SceneMeta, write_scene_agents

BACKENDS = ("local", "ray")
LOOKAHEAD_PER_WORKER = 4  # tasks started ahead of the first unconsumed one: bounds the results held


@dataclass(frozen=True)
class Task:
    """One unit of work: ``fn(*args)`` (``fn`` a module-level function), named ``name`` in reports."""

    name: str
    fn: Callable[..., Any]
    args: tuple = ()


@dataclass(frozen=True)
class Backend:
    """Where tasks run: ``kind`` in BACKENDS, ``workers`` (local processes, or the CPUs of a local Ray
    instance) and the Ray cluster ``address`` (None: start a local instance)."""

    kind: str = "local"
    workers: int = 1
    address: str | None = None

    def __post_init__(self) -> None:
        if self.kind not in BACKENDS:
            raise ConfigError(f"--backend: unknown backend {self.kind!r} (known: {', '.join(BACKENDS)})")
        if self.workers < 1:
            raise ConfigError(f"--workers: must be >= 1, got {self.workers}")
        if self.address is not None and self.kind != "ray":
            raise ConfigError("--address: only with --backend ray (the Ray cluster to join)")
        if self.kind == "ray" and importlib.util.find_spec("ray") is None:
            raise ConfigError(f"--backend ray: ray is not installed ({RAY_INSTALL_HINT})")


@dataclass
class Outcome:
    """What became of task ``index`` (named ``name``): its ``value``, or ``error`` (the reason it failed)."""

    index: int
    name: str
    value: Any = None
    error: str | None = None

    @property
    def failed(self) -> bool:
        return self.error is not None


class TasksFailed(DrivebetError):
    """Tasks that failed twice (or timed out) were left out; raised after the others' outputs are written."""

    def __init__(self, what: str, failures: list[Outcome]):
        self.failures = failures
        listed = "; ".join(f"{f.name} ({f.error})" for f in failures)
        super().__init__(f"{len(failures)} {what} failed and {'was' if len(failures) == 1 else 'were'} "
                         f"left out: {listed}")


def add_backend_arguments(parser: argparse.ArgumentParser, unit: str) -> None:
    """``--backend`` and ``--address`` (the command's ``--workers`` says how many local workers)."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help=f"where the {unit}s run: local processes (default) or Ray tasks, one per {unit}; "
                             f"the output is identical ({RAY_INSTALL_HINT} for ray)")
    parser.add_argument("--address", default=None, metavar="ADDR",
                        help="with --backend ray: the Ray cluster to join (HOST:PORT as printed by "
                             "'ray start --head', or 'auto'); default: start a local Ray instance with --workers CPUs")


def backend_from_args(args: argparse.Namespace) -> Backend:
    """The ``Backend`` that ``--backend``, ``--address`` and ``--workers`` ask for."""
    return Backend(args.backend, args.workers, args.address)


def raise_failures(what: str, failures: list[Outcome]) -> None:
    """Raise ``TasksFailed`` when ``failures`` is not empty (after the outputs of the others are written)."""
    if failures:
        raise TasksFailed(what, failures)


def write_scene_outcomes(outcomes: Iterable[Outcome], folder: str | Path, what: str
                         ) -> tuple[list[SceneMeta], list[Outcome]]:
    """Write the scenes of each successful outcome (its value: a (meta, agent table) pair or a list of
    them) into scene-log folder ``folder`` as they come; return (their metas, the failed outcomes).
    DataError when every task failed (nothing to write; ``what`` names the tasks)."""
    metas, failures = [], []
    for done in outcomes:
        if done.failed:
            failures.append(done)
            continue
        for meta, df in [done.value] if isinstance(done.value, tuple) else done.value:
            write_scene_agents(folder, meta.scene_id, df)
            metas.append(meta)
    if failures and not metas:
        raise DataError(f"{folder}: every {what} failed; first: {failures[0].name}: {failures[0].error}")
    return metas, failures


def run_tasks(tasks: Sequence[Task], backend: Backend, desc: str, unit: str, progress: bool = True,
              fresh_process: bool = False, timeout_s: float = 0.0) -> Iterator[Outcome]:
    """``Pool(backend, fresh_process, timeout_s).run(tasks, desc, unit, progress)`` with a pool of its own."""
    with Pool(backend, fresh_process, timeout_s) as pool:
        yield from pool.run(tasks, desc, unit, progress)


class Pool:
    """Workers of ``backend`` kept for several ``run`` calls (a two-pass job starts them once).

    ``fresh_process``: every task in a new process (never in this one). ``timeout_s`` > 0: a
    task running longer is killed and fails. Use as a context manager (``close`` ends the workers).
    """

    def __init__(self, backend: Backend, fresh_process: bool = False, timeout_s: float = 0.0):
        self.backend, self.fresh_process, self.timeout_s = backend, fresh_process, timeout_s
        self.executor: Executor | None = None

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self.executor is not None:
            self.executor.close()
            self.executor = None

    def run(self, tasks: Sequence[Task], desc: str, unit: str, progress: bool = True) -> Iterator[Outcome]:
        """Run ``tasks``; yield one ``Outcome`` per task, in task order.

        A progress bar counts results as they arrive; a failure is also printed as one line on
        stderr (``<unit> <name> failed: <reason>``).
        """
        n = len(tasks)
        if n == 0:
            return
        if self.executor is None:
            self.executor = make_executor(self.backend, self.fresh_process, self.timeout_s)
        executor = self.executor
        queue = deque(range(n))
        attempts = [0] * n
        done: dict[int, Outcome] = {}
        lookahead = LOOKAHEAD_PER_WORKER * executor.slots
        nxt = 0
        bar = tqdm(total=n, desc=desc, unit=unit, disable=not progress)
        try:
            while nxt < n:
                while queue and executor.free() and queue[0] < nxt + lookahead:
                    i = queue.popleft()
                    attempts[i] += 1
                    executor.submit(i, tasks[i])
                for i, kind, payload in executor.wait():
                    if kind == "raise":
                        raise payload
                    if kind == "retry" and attempts[i] < ATTEMPTS:
                        queue.appendleft(i)
                        continue
                    if kind == "requeue":  # sent to a worker that died running another task: not charged
                        attempts[i] -= 1
                        queue.appendleft(i)
                        continue
                    done[i] = Outcome(i, tasks[i].name, payload if kind == "ok" else None,
                                      None if kind == "ok" else payload)
                    if kind != "ok":
                        tqdm.write(f"{unit} {tasks[i].name} failed: {payload}", file=sys.stderr)
                    bar.update()
                while nxt in done:
                    yield done.pop(nxt)
                    nxt += 1
        finally:
            bar.close()
            if nxt < n:  # stopped early (an error): tasks may still be in flight, so these workers go
                self.close()


