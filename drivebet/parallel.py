"""Run independent tasks (one per scene or episode) in-process, in local worker processes or on Ray.

A task is a picklable top-level function and its arguments. ``run_tasks`` yields the outcomes
in task order, whatever order they finish in, so a driver that writes each result as it comes
writes the same bytes for any backend and worker count. Backends (``Backend``):

- ``local`` (default): with one worker and no ``fresh_process`` the tasks run in this process;
  otherwise in 'spawn' worker processes of this machine (a fresh process per task with
  ``fresh_process``, e.g. libsumo's one simulation per process).
- ``ray``: Ray tasks, on the cluster at ``address`` (``ray start --head`` prints it) or on a
  local Ray instance started with ``workers`` CPUs. ``ray`` is an optional extra
  (``pip install -e .[ray]``) imported only here, only when this backend is chosen.

Failures: a task whose worker dies (killed, segfault) or that raises is retried once (on Ray
the worker deaths are retried by Ray's ``max_retries``); one that fails twice, or runs longer
than ``timeout_s`` (killed, not retried), comes back as a failed ``Outcome`` naming the reason.
A ``drivebet.errors.DrivebetError`` raised by a task (bad input, bad config) is not retried: it
is raised in the driver at once, as it would be in-process.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import logging
import multiprocessing as mp
import socket
import sys
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any

from tqdm import tqdm

from drivebet.errors import ConfigError, DataError, DrivebetError
from drivebet.scenelog import SceneMeta, write_scene_agents

BACKENDS = ("local", "ray")
ATTEMPTS = 2             # a task that fails this many times is given up
LOOKAHEAD_PER_WORKER = 4  # tasks started ahead of the first unconsumed one: bounds the results held
RAY_INSTALL_HINT = "pip install -e .[ray]"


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
        self.executor: _InProcess | _Processes | _RayExecutor | None = None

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
            self.executor = _executor(self.backend, self.fresh_process, self.timeout_s)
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


def _call(fn: Callable[..., Any], args: tuple) -> tuple[str, Any]:
    """Run one task where it is executed: ("ok", value), ("raise", DrivebetError) or ("retry", reason)."""
    try:
        return "ok", fn(*args)
    except DrivebetError as e:
        return "raise", e
    except Exception as e:  # noqa: BLE001 - any other failure is the task's, reported and retried by the driver
        return "retry", f"{type(e).__name__}: {e}"


def _executor(backend: Backend, fresh_process: bool, timeout_s: float) -> _InProcess | _Processes | _RayExecutor:
    if backend.kind == "ray":
        return _RayExecutor(backend, fresh_process, timeout_s)
    if backend.workers == 1 and not fresh_process:
        return _InProcess()
    return _Processes(backend.workers, fresh_process, timeout_s)


class _InProcess:
    """Runs each task in this process when it is submitted."""

    slots = 1

    def __init__(self) -> None:
        self.result: tuple[int, str, Any] | None = None

    def free(self) -> bool:
        return self.result is None

    def submit(self, index: int, task: Task) -> None:
        self.result = (index, *_call(task.fn, task.args))

    def wait(self) -> list[tuple[int, str, Any]]:
        out, self.result = [self.result], None
        return out

    def close(self) -> None:
        pass


def _worker_loop(conn: Connection) -> None:
    """Body of a local worker process: run the tasks sent on ``conn`` in order until a None or EOF."""
    while True:
        try:
            msg = conn.recv()
        except EOFError:  # the driver went away
            return
        if msg is None:
            return
        index, fn, args = msg
        conn.send((index, "started", None))  # the task's time limit counts from here, not from the spawn
        result = _call(fn, args)
        try:
            conn.send((index, *result))
        except Exception as e:  # noqa: BLE001 - e.g. a value that does not pickle
            conn.send((index, "retry", f"result could not be sent back: {type(e).__name__}: {e}"))


@dataclass
class _Worker:
    """A local worker process, its end of the pipe, the tasks sent to it (run in that order; the
    first is running) and when the first started (inf until the worker says so)."""

    proc: Any
    conn: Connection
    tasks: deque = field(default_factory=deque)
    started: float = float("inf")


class _Processes:
    """Up to ``slots`` 'spawn' worker processes, each sent up to ``depth`` tasks ahead (so it never
    waits for the driver between two); a dead or timed-out worker is replaced."""

    def __init__(self, slots: int, fresh_process: bool, timeout_s: float):
        self.slots, self.timeout_s = slots, timeout_s
        self.fresh = fresh_process
        self.depth = 1 if fresh_process else 2
        self.ctx = mp.get_context("spawn")
        self.workers: list[_Worker] = []

    def free(self) -> bool:
        return len(self.workers) < self.slots or any(len(w.tasks) < self.depth for w in self.workers)

    def submit(self, index: int, task: Task) -> None:
        if len(self.workers) < self.slots and all(w.tasks for w in self.workers):
            conn, child = self.ctx.Pipe()
            proc = self.ctx.Process(target=_worker_loop, args=(child,), daemon=True)
            proc.start()
            child.close()  # the worker holds the only other end, so its death ends the pipe (EOFError)
            self.workers.append(_Worker(proc, conn))
        worker = min(self.workers, key=lambda w: len(w.tasks))
        with contextlib.suppress(OSError):  # it just died: ``wait`` sees its pipe end and requeues this task
            worker.conn.send((index, task.fn, task.args))
        worker.tasks.append(index)

    def wait(self) -> list[tuple[int, str, Any]]:
        busy = [w for w in self.workers if w.tasks]
        timeout = None
        if self.timeout_s > 0 and any(w.started < float("inf") for w in busy):
            timeout = max(0.0, min(w.started for w in busy) + self.timeout_s - time.monotonic())
        ready = set(wait([w.conn for w in busy], timeout))
        out = []
        for w in busy:
            if w.conn in ready:
                try:
                    result = w.conn.recv()
                except (EOFError, OSError):  # the process died running its first task
                    w.proc.join()
                    out.append((w.tasks.popleft(), "retry", f"process died (exit code {w.proc.exitcode})"))
                    self._drop(w, out)
                    continue
                if result[1] == "started":
                    w.started = time.monotonic()
                    continue
                w.tasks.popleft()
                w.started = float("inf")  # until the next task says it started
                out.append(result)
                if self.fresh:
                    self._drop(w, out)
            elif self.timeout_s > 0 and time.monotonic() - w.started >= self.timeout_s:
                out.append((w.tasks.popleft(), "failed", f"timed out after {self.timeout_s:g} s (killed)"))
                self._drop(w, out)
        return out

    def _drop(self, w: _Worker, out: list[tuple[int, str, Any]]) -> None:
        """End worker ``w``; the tasks still sent to it go back to the queue (``requeue``)."""
        if w.proc.is_alive():
            if self.fresh and not w.tasks:
                with contextlib.suppress(OSError):
                    w.conn.send(None)
                w.proc.join(timeout=5)
            w.proc.kill()
        w.proc.join()
        w.conn.close()
        out.extend((i, "requeue", None) for i in w.tasks)
        self.workers.remove(w)

    def close(self) -> None:
        for w in self.workers:
            if not w.tasks:
                with contextlib.suppress(OSError):
                    w.conn.send(None)  # an idle worker ends by itself
        for w in self.workers:
            w.proc.join(timeout=0 if w.tasks else 5)
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            w.conn.close()
        self.workers.clear()


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ConfigError(f"--backend ray: ray is not installed ({RAY_INSTALL_HINT})") from None
    return ray


def _check_address(address: str, timeout_s: float = 5.0) -> None:
    """ConfigError unless something listens at ``address`` (HOST:PORT; ``auto`` and ``ray://`` are left to
    Ray): ``ray.init`` would otherwise retry an address where no cluster runs for minutes."""
    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as e:
        raise ConfigError(f"--address {address}: no Ray cluster answers there ({e.strerror or e}); start one "
                          f"with 'ray start --head' and pass the address it prints") from None


class _RayExecutor:
    """Ray tasks, as many in flight as the cluster has CPUs; worker deaths are retried by Ray."""

    def __init__(self, backend: Backend, fresh_process: bool, timeout_s: float):
        ray = self.ray = _import_ray()
        self.started_ray = not ray.is_initialized()
        if self.started_ray:
            if backend.address:
                _check_address(backend.address)
            kwargs: dict[str, Any] = {"address": backend.address} if backend.address else {"num_cpus": backend.workers}
            try:
                ray.init(include_dashboard=False, logging_level=logging.ERROR, log_to_driver=False, **kwargs)
            except ConnectionError as e:
                raise ConfigError(f"--address {backend.address}: cannot join the Ray cluster: {e}") from None
        self.slots = max(1, int(ray.cluster_resources().get("CPU", 1)))
        options: dict[str, Any] = {"max_retries": ATTEMPTS - 1, "num_cpus": 1}
        if fresh_process:
            options["max_calls"] = 1
        self.remote = ray.remote(**options)(_call)
        self.timeout_s = timeout_s
        self.inflight: dict[Any, tuple[int, float]] = {}  # ObjectRef -> (index, submitted)

    def free(self) -> bool:
        return len(self.inflight) < self.slots

    def submit(self, index: int, task: Task) -> None:
        self.inflight[self.remote.remote(task.fn, task.args)] = (index, time.monotonic())

    def wait(self) -> list[tuple[int, str, Any]]:
        ray = self.ray
        timeout = None
        if self.timeout_s > 0:
            timeout = max(0.0, min(t for _, t in self.inflight.values()) + self.timeout_s - time.monotonic())
        ready, _ = ray.wait(list(self.inflight), num_returns=1, timeout=timeout)
        out = []
        for ref in ready:
            index, _ = self.inflight.pop(ref)
            try:
                out.append((index, *ray.get(ref)))
            except ray.exceptions.RayError as e:  # the worker died on every attempt Ray made
                first = str(e).strip().splitlines()[0] if str(e).strip() else ""
                out.append((index, "failed", f"{type(e).__name__} on {ATTEMPTS} attempts: {first}".rstrip(": ")))
        if self.timeout_s > 0:
            now = time.monotonic()
            for ref, (index, t) in list(self.inflight.items()):
                if now - t >= self.timeout_s:
                    ray.cancel(ref, force=True)
                    del self.inflight[ref]
                    out.append((index, "failed", f"timed out after {self.timeout_s:g} s (killed)"))
        return out

    def close(self) -> None:
        for ref in self.inflight:
            self.ray.cancel(ref, force=True)
        self.inflight.clear()
        if self.started_ray:
            self.ray.shutdown()
