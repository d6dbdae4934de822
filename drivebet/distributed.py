"""Data-parallel training on several processes: the process group and the few collectives
the trainer needs.

Two launchers set the same environment (``RANK``, ``WORLD_SIZE``, ``LOCAL_RANK``,
``LOCAL_WORLD_SIZE``, ``MASTER_ADDR``, ``MASTER_PORT``): ``torchrun`` (one node or several) and
``drivebet train --ddp N`` (``launch``: N processes on this machine). ``join`` forms the group
from it: gloo on the CPU, NCCL on CUDA. Without those variables everything here is a no-op
for a group of one, so the single-process trainer runs the same code.
"""

from __future__ import annotations

import multiprocessing
import multiprocessing.connection
import os
import sys
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from drivebet.cpu import MAX_AUTO_THREADS, resolve_threads, usable_cores
from drivebet.errors import ConfigError, DrivebetError

ENV_KEYS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "LOCAL_WORLD_SIZE")
FAILURE_GRACE_S = 2.0            # after one process fails, how long the others may take to fail or finish


@dataclass
class Group:
    """This process's place in the group; a group of one when not launched data-parallel."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    owned: bool = False            # this module formed the process group (and leaves it)
    buffer: torch.Tensor | None = field(default=None, repr=False)    # all_reduce_grads' flat buffer

    @property
    def main(self) -> bool:
        """Rank 0: the one process that validates and writes the run folder."""
        return self.rank == 0

    def shard(self, idx: np.ndarray) -> np.ndarray:
        """This rank's contiguous part of a global batch of indices (sizes differ by at most 1)."""
        return np.array_split(idx, self.world)[self.rank] if self.world > 1 else idx

    def all_reduce_grads(self, params: Iterable[nn.Parameter], terms: torch.Tensor, weight: float) -> torch.Tensor:
        """Replace every gradient by the sum over ranks of ``weight * grad`` (weight: this rank's
        share of the global batch, so the result is the global batch's gradient) and return the
        same weighted sum of ``terms`` (logged losses, (n,)). One flat all-reduce per step; a
        parameter keeps ``grad None`` only where every rank left it None."""
        if self.world == 1:
            return terms * weight
        params = list(params)
        values = sum(p.numel() for p in params) + terms.numel()
        flat = self._flat(values + len(params), terms.device, params)   # gradients, terms, presence flags
        torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).float() for p in params]
                  + [terms.float()], out=flat[:values])
        flat[:values].mul_(weight)
        flat[values:] = torch.tensor([p.grad is not None for p in params], dtype=torch.float32)
        dist.all_reduce(flat)
        pos = 0
        for p, seen in zip(params, flat[values:].tolist(), strict=True):
            n = p.numel()
            if seen:
                p.grad = flat[pos:pos + n].view_as(p).to(p.dtype)
            pos += n
        return flat[pos:values]

    def _flat(self, n: int, device: torch.device, params: list[nn.Parameter]) -> torch.Tensor:
        """A float32 buffer of ``n``: last step's, unless a gradient still views it (the trainer's
        ``zero_grad(set_to_none=True)`` drops those views before each backward pass)."""
        buf = self.buffer
        if buf is not None:
            ptr = buf.untyped_storage().data_ptr()
            if any(p.grad is not None and p.grad.untyped_storage().data_ptr() == ptr for p in params):
                buf = None
        if buf is None or buf.numel() != n or buf.device != device:
            buf = self.buffer = torch.empty(n, dtype=torch.float32, device=device)
        return buf

    def broadcast_module(self, module: nn.Module) -> None:
        """Overwrite every parameter and buffer with rank 0's (bool buffers travel as uint8)."""
        if self.world == 1:
            return
        with torch.no_grad():
            for t in list(module.parameters()) + list(module.buffers()):
                if t.dtype == torch.bool:
                    carrier = t.to(torch.uint8)
                    dist.broadcast(carrier, 0)
                    t.copy_(carrier.bool())
                else:
                    dist.broadcast(t.data, 0)

    def gather(self, obj: Any) -> list[Any]:
        """Every rank's ``obj`` (picklable), in rank order, on every rank."""
        if self.world == 1:
            return [obj]
        out: list[Any] = [None] * self.world
        dist.all_gather_object(out, obj)
        return out

    def barrier(self) -> None:
        if self.world > 1:
            dist.barrier()


def env_ranks() -> tuple[int, int, int, int]:
    """(rank, world, local rank, local world) from the launcher's environment; (0, 1, 0, 1) without one."""
    if "WORLD_SIZE" not in os.environ:
        return 0, 1, 0, 1
    try:
        world = int(os.environ["WORLD_SIZE"])
        rank = int(os.environ.get("RANK", "0"))
        local_rank = int(os.environ.get("LOCAL_RANK", str(rank)))
        local_world = int(os.environ.get("LOCAL_WORLD_SIZE", str(world)))
    except ValueError:
        raise ConfigError(f"environment: {', '.join(f'{k}={os.environ.get(k)!r}' for k in ENV_KEYS)} "
                          f"are not all integers") from None
    if not (world >= 1 and 0 <= rank < world and 0 <= local_rank < local_world):
        raise ConfigError(f"environment: RANK={rank}, LOCAL_RANK={local_rank} do not fit WORLD_SIZE={world}, "
                          f"LOCAL_WORLD_SIZE={local_world}")
    return rank, world, local_rank, local_world


def join(device: torch.device) -> Group:
    """This process's group: formed from the launcher's environment (gloo for CPU tensors, NCCL for
    CUDA ones), or a group of one when there is no launcher. Call ``leave`` when done."""
    rank, world, local_rank, local_world = env_ranks()
    if world == 1:
        return Group()
    if device.type == "cuda":
        torch.cuda.set_device(device)
    owned = not dist.is_initialized()
    if owned:
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo", rank=rank, world_size=world)
    return Group(rank, world, local_rank, local_world, owned)


def leave(group: Group, failed: bool = False) -> None:
    """Dissolve the group this module formed (its peers then see this process go at once). After a
    failure only a gloo group: an NCCL one may still run kernels, and the process exit frees it."""
    if group.owned and dist.is_initialized() and not (failed and dist.get_backend() == "nccl"):
        dist.destroy_process_group()


def exit_rank(code: int) -> None:
    """End a data-parallel process whose work is done (files closed, group left) without Python's
    and C++'s teardown: gloo's worker threads can still be alive when static destructors run,
    and torch then aborts the finished process ("terminate called without an active exception",
    exit -6; 3 of ~15 two-process test runs on this machine, in the rank's exit after its last
    line of output). Output is flushed first."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def rank_threads(setting: int | str, local_world: int) -> int:
    """``train.threads`` for one of ``local_world`` processes on this machine: a number as given;
    ``auto`` alone as ``drivebet.cpu.auto_threads`` decides, else the cores split evenly (at least
    1, at most 8; the processes start together, so measuring each other's load would be noise)."""
    if setting != "auto" or local_world == 1:
        return resolve_threads(setting)
    return max(1, min(MAX_AUTO_THREADS, usable_cores() // local_world))


def launch(n: int, target: Callable[..., Any], *args: Any) -> int:
    """Run ``target(*args)`` in ``n`` new local processes forming one group (what torchrun would
    set up on one node), and wait for them. Returns 0 when all succeed, else the exit status of
    the process that failed first (2 for a DrivebetError, whose message is printed once; 130 for
    an interrupt; 128 + N for a kill by signal N), after stopping the others: a process whose peer
    died either fails on the closed connection or would wait for it forever.

    This process hosts the group's rendezvous store (as torchrun's agent does), listening on a port the
    system picks, from before the ranks start until every one has ended: no port is looked up free and
    bound later by a rank (another job could take it between the two), and no rank loses the store
    because rank 0 ended first."""
    if n < 1:
        raise ConfigError(f"--ddp: must be >= 1, got {n}")
    if env_ranks()[1] > 1:
        raise ConfigError(f"--ddp: this process is already rank {os.environ.get('RANK')} of a group of "
                          f"{os.environ['WORLD_SIZE']} (torchrun); use torchrun or --ddp, not both")
    ctx = multiprocessing.get_context("spawn")
    failures = ctx.SimpleQueue()
    store = dist.TCPStore("127.0.0.1", 0, n, is_master=True, wait_for_workers=False)
    procs = [ctx.Process(target=_rank_main, args=(rank, n, store.port, failures, target, args), name=f"rank{rank}")
             for rank in range(n)]
    for p in procs:
        p.start()
    interrupted = False
    try:
        while True:
            codes = [p.exitcode for p in procs]
            running = [p.sentinel for p, code in zip(procs, codes, strict=True) if code is None]
            if not running or any(code not in (None, 0) for code in codes):
                break
            multiprocessing.connection.wait(running)
        deadline = time.monotonic() + FAILURE_GRACE_S      # the others' own failures, to find the first one
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
    except KeyboardInterrupt:
        interrupted = True
    finally:
        for p in procs:
            if p.exitcode is None:
                p.terminate()
        for p in procs:
            p.join()
        del store                                            # closes the listening socket
    reports = []
    while not failures.empty():
        reports.append(failures.get())                      # (monotonic time, rank, exit status, message)
    if interrupted:
        return 130
    if reports:       # the first failure, a config/data error or an interrupt before a crash (status 1): a
        # process whose peer died crashes on the closed connection, maybe before the peer reports its cause
        _, _, status, message = min(reports, key=lambda r: (r[2] == 1, r[0]))
        if message is not None:
            print(f"drivebet: error: {message}", file=sys.stderr)
        return status
    status = next((p.exitcode for p in procs if p.exitcode != 0), 0)
    return status if status >= 0 else 128 - status           # killed by signal N: 128 + N, as a shell says


def _rank_main(rank: int, n: int, port: int, failures: Any, target: Callable[..., Any], args: tuple) -> None:
    # TORCHELASTIC_USE_AGENT_STORE: every rank is a client of the launcher's store (torch's env:// rendezvous)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), WORLD_SIZE=str(n),
                      LOCAL_RANK=str(rank), LOCAL_WORLD_SIZE=str(n), TORCHELASTIC_USE_AGENT_STORE="True")
    try:
        target(*args)
    except DrivebetError as e:
        failures.put((time.monotonic(), rank, 2, str(e)))
        sys.exit(2)
    except KeyboardInterrupt:
        failures.put((time.monotonic(), rank, 130, None))
        sys.exit(130)
    except BaseException:
        failures.put((time.monotonic(), rank, 1, None))
        raise
    exit_rank(0)
