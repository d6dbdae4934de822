"""How many CPU threads a job should use, and with which precision, on this machine.

Why this exists: on a machine with few cores an intra-op thread that another process has
descheduled stalls every parallel region of the step (OpenMP threads meet at a barrier after
each op), so a 2-thread training run next to one busy process ran 13x slower (80 -> 1,029 ms
per step, Intel, session 2; 1.6-2.7x with the C kernels on an AMD EPYC) while a 1-thread run
lost nothing; next to a load that comes and goes (a process busy 30 % of each 100 ms) 2 threads
beat 1 in some measurements and lost in others. ``train.threads: auto`` (opt-in) therefore uses
the cores other processes leave idle when the job starts, and during the run a ``ThreadGovernor``
follows the other processes' load (from /proc/stat, every 50 steps): it gives cores back when
another job keeps one busy, takes them again when it has gone, and settles what a reading cannot
(a slowdown no busy core explains, a light load) by timing 1 thread against the current count.

Results depend on the thread count in the last bits (torch's reductions split differently: the
losses of a few vqbet steps differ at 1 and 2 threads), so ``auto`` makes a run's bits depend on
the machine and its load; the default, a fixed ``train.threads: 1``, does not. A run records the
counts it used.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Callable

import torch

MAX_AUTO_THREADS = 8


def usable_cores() -> int:
    """Cores this process may run on (its affinity mask), at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def _cpu_busy_seconds() -> float | None:
    """Busy CPU seconds of the whole machine since boot from /proc/stat, or None off Linux."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()[1:]
    except OSError:
        return None
    ticks = [int(v) for v in fields]
    idle = ticks[3] + (ticks[4] if len(ticks) > 4 else 0)                   # idle + iowait
    return (sum(ticks[:8]) - idle) / os.sysconf("SC_CLK_TCK")


class OtherLoad:
    """Cores other processes kept busy between one call and the last (the machine's busy time
    from /proc/stat minus this process's CPU time, all its threads): ``load()`` -> cores, or
    None off Linux."""

    def __init__(self) -> None:
        self._mark = self._read()

    @staticmethod
    def _read() -> tuple[float | None, float, float]:
        return _cpu_busy_seconds(), time.process_time(), time.perf_counter()

    def __call__(self) -> float | None:
        (busy0, own0, t0), self._mark = self._mark, self._read()
        busy1, own1, t1 = self._mark
        if busy0 is None or busy1 is None or t1 <= t0:
            return None
        return max(0.0, ((busy1 - busy0) - (own1 - own0)) / (t1 - t0))


def cores_busy_elsewhere(interval: float = 0.3) -> float:
    """Cores kept busy by other processes over the next ``interval`` seconds (0 if unknown)."""
    load = OtherLoad()
    time.sleep(interval)
    return load() or 0.0


def auto_threads(busy_elsewhere: float | None = None, cores: int | None = None) -> int:
    """The thread count ``auto`` means: the cores other processes leave idle (a core counts as
    busy from half a core's load), at least 1, at most 8."""
    cores = usable_cores() if cores is None else cores
    busy = cores_busy_elsewhere() if busy_elsewhere is None else busy_elsewhere
    return max(1, min(MAX_AUTO_THREADS, cores - int(busy + 0.5)))


def resolve_threads(setting: int | str) -> int:
    """``train.threads`` (a number, or ``"auto"``) -> the number of intra-op threads to use."""
    return auto_threads() if setting == "auto" else int(setting)


def bf16_matmul_fast() -> bool:
    """True where the CPU multiplies bfloat16 matrices in hardware (AMX or AVX-512 BF16)."""
    try:
        with open("/proc/cpuinfo") as f:
            flags = next((line for line in f if line.startswith("flags")), "")
    except OSError:
        return False
    names = set(flags.split())
    return "amx_bf16" in names or "avx512_bf16" in names


def resolve_precision(setting: str) -> str:
    """``train.precision`` (``auto``, ``fp32`` or ``bf16``) -> ``"fp32"`` or ``"bf16"``: auto picks
    bf16 autocast where the CPU has bf16 matrix hardware (and the build has oneDNN), else fp32."""
    if setting == "auto":
        return "bf16" if bf16_matmul_fast() and torch.backends.mkldnn.is_available() else "fp32"
    return setting


class SlowdownWatch:
    """Notices when steps suddenly take much longer than they did, the sign that other
    processes now share the cores: ``observe(seconds)`` per step returns True once the median
    of the last ``window`` steps exceeds ``factor`` times the best median seen."""

    def __init__(self, window: int = 20, factor: float = 1.6):
        self.window, self.factor = window, factor
        self.times: list[float] = []
        self.best: float | None = None
        self.last: float | None = None     # the median of the last full window

    def observe(self, seconds: float) -> bool:
        self.times.append(seconds)
        if len(self.times) < self.window:
            return False
        median = self.last = statistics.median_high(self.times)
        self.times.clear()
        if self.best is None or median < self.best:
            self.best = median
            return False
        return median > self.factor * self.best

    def reset(self) -> None:
        """Forget the history (after the thread count changed)."""
        self.times.clear()
        self.best = self.last = None


class ThreadGovernor:
    """``train.threads: auto`` during a run. ``observe(seconds)`` per step returns a message when
    it changed the thread count ``threads`` (the caller then sets torch's) or tested another one:

    - every ``every`` steps it reads the other processes' load since the last reading and moves
      to ``auto_threads`` of it: fewer threads at once when another job keeps cores busy; more
      when it has gone, after ``hold`` readings in a row allow them;
    - a trial decides what the load readings cannot: 1 thread for one window of steps
      (``watch.window``), then whichever of 1 thread and the count before was faster. It runs when
      the step time rises ``watch.factor``-fold with no busy core to explain it (another VM on the
      host, or the whole machine got slower, which these VMs do for minutes at a time), and
      when another process keeps ``LIGHT_LOAD`` or more of a core busy (a load that comes and
      goes, like a browser tab: 2 threads beat 1 next to it in some measurements and lost in
      others). When 1 thread wins, ``hold`` doubles (at most 64); when it loses, the wait before
      the next light-load trial doubles, so neither verdict is retried every few seconds.
    """

    LIGHT_LOAD = 0.15

    def __init__(self, threads: int, cores: int | None = None, every: int = 50,
                 load: Callable[[], float | None] | None = None, watch: SlowdownWatch | None = None):
        self.threads = threads
        self.cores = usable_cores() if cores is None else cores
        self.every = every
        self.load = OtherLoad() if load is None else load
        self.watch = SlowdownWatch() if watch is None else watch
        self.steps = 0
        self.hold = 1               # readings in a row that must allow more threads before they are taken
        self.allowing = 0
        self.explore_wait = 1       # light-load readings in a row before a trial
        self.light = 0
        self.trial: tuple[int, float, list[float]] | None = None   # (threads before, their step time, 1-thread steps)

    def reset(self) -> None:
        """A new stage: its own step time."""
        self.watch.reset()

    def observe(self, seconds: float) -> str | None:
        if self.trial is not None:
            return self._judge(seconds)
        if self.threads > 1 and self.watch.observe(seconds):
            best, slowed = self.watch.best, self.watch.last
            return self._try(slowed, f"steps slowed from {best * 1e3:.0f} to {slowed * 1e3:.0f} ms with "
                                     f"{self.threads} threads")
        self.steps += 1
        if self.steps < self.every:
            return None
        self.steps = 0
        busy = self.load()
        if busy is None:
            return None
        target = auto_threads(busy, self.cores)
        if target < self.threads:
            return self._set(target, f"other processes keep {busy:.1f} cores busy: continuing with {target} "
                                     f"thread{'s' if target > 1 else ''}")
        self.allowing = self.allowing + 1 if target > self.threads else 0
        if self.allowing >= self.hold:
            return self._set(target, f"other processes' load fell to {busy:.1f} cores: continuing with {target} "
                                     "threads")
        self.light = self.light + 1 if self.threads > 1 and target == self.threads and busy >= self.LIGHT_LOAD else 0
        step = self.watch.last            # the median of the last window at this count
        if self.light >= self.explore_wait and step is not None:
            return self._try(step, f"other processes keep {busy:.1f} cores busy now and then, "
                                   f"{step * 1e3:.0f} ms per step with {self.threads} threads")
        return None

    def _try(self, step: float, why: str) -> str:
        self.trial = (self.threads, step, [])
        return self._set(1, f"{why}: trying 1 thread")

    def _judge(self, seconds: float) -> str | None:
        """One step of the 1-thread trial; its verdict after a window of steps."""
        threads, before, times = self.trial
        times.append(seconds)
        if len(times) < self.watch.window:
            return None
        self.trial = None
        one = statistics.median_high(times)
        verdict = f"1 thread: {one * 1e3:.0f} ms per step, {threads} threads: {before * 1e3:.0f}"
        if one < before:
            self.hold = min(64, self.hold * 2)
            return self._set(1, f"{verdict}: other processes share the CPU; continuing with 1 thread")
        self.explore_wait = min(64, self.explore_wait * 2)
        return self._set(threads, f"{verdict}: back to {threads} threads")

    def _set(self, threads: int, text: str) -> str:
        self.threads, self.allowing, self.light, self.steps = threads, 0, 0, 0
        self.watch.reset()
        return text
