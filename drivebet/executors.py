"""The executors under ``drivebet.parallel.Pool``: where tasks run, in this process (``InProcess``), in local
'spawn' worker processes (``Processes``) or as Ray tasks (``RayExecutor``). Each has ``slots`` (tasks run at
once), ``free()``, ``submit(index, task)``, ``wait()`` -> [(index, kind, payload)] with kind ok / raise /
retry / requeue / failed, and ``close()``."""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from typing import TYPE_CHECKING, Any

from drivebet.errors import ConfigError, DrivebetError

if TYPE_CHECKING:
    from drivebet.parallel import Backend, Task

ATTEMPTS = 2             # a task that fails this many times is given up
RAY_INSTALL_HINT = "pip install -e .[ray]"


def _call(fn: Callable[..., Any], args: tuple) -> tuple[str, Any]:
    """Run one task where it is executed: ("ok", value), ("raise", DrivebetError) or ("retry", reason)."""
    try:
        return "ok", fn(*args)
    except DrivebetError as e:
        return "raise", e
    except Exception as e:  # noqa: BLE001 - any other failure is the task's, reported and retried by the driver
        return "retry", f"{type(e).__name__}: {e}"


def make_executor(backend: Backend, fresh_process: bool, timeout_s: float) -> Executor:
    """The executor of ``backend``: this process for one local worker without ``fresh_process``."""
    if backend.kind == "ray":
        return RayExecutor(backend, fresh_process, timeout_s)
    if backend.workers == 1 and not fresh_process:
        return InProcess()
    return Processes(backend.workers, fresh_process, timeout_s)


class InProcess:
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


class Processes:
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


class RayExecutor:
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


Executor = InProcess | Processes | RayExecutor
