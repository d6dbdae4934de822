"""Small C kernels for CPU hot spots, compiled with the machine's C compiler on first use.

``library(name)`` compiles ``kernels/<name>.c`` into a shared library in a per-user cache
(``$DRIVEBET_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/drivebet/kernels``, else
``~/.cache/drivebet/kernels``), keyed by the source and the headers beside it, the flags, the
compiler's version and the CPU's instruction-set flags (the code is built for this CPU), and loads it with ctypes. It
returns None where the kernel is off, where no compiler is found or where compiling fails (the
reason is kept in ``unavailable_reason``): callers then use their plain torch version, which
computes the same function.

The kernels are opt-in: ``DRIVEBET_KERNELS=1`` turns all on, a comma-separated list of names
(e.g. ``attention,pool``) only those; unset or 0, every caller runs torch ops. They make a CPU
training step faster, but their dropout masks differ from the torch path's and their sums are
ordered differently, so a run's bits depend on whether they ran (and on this machine's compiler
and CPU): the default keeps a run's bits a function of its seed and config. ``for_tensors`` is the check every caller
makes: the kernel, where all the given tensors are CPU float32 / bfloat16 ones.

No torch headers are needed: the kernels take raw pointers to contiguous float32 / bfloat16 /
uint8 buffers, so compiling takes well under a second.

Threads: where torch runs its intra-op threads on GNU OpenMP (libgomp, as the Linux wheels do),
the kernels are built with ``-fopenmp`` and split their loops over ``torch.get_num_threads()``
threads of that same runtime (the dynamic loader reuses the libgomp torch loaded, so there is one
thread pool and no second set of spinning workers); elsewhere, or where ``-fopenmp`` does not
build, they are built single-threaded (``THREADED_FLAGS`` vs ``FLAGS``). The kernels split work
by sample or by element, never inside a sum, so their results do not depend on the thread count.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch

FLAGS = ("-O3", "-march=native", "-fno-math-errno", "-fopenmp-simd", "-shared", "-fPIC", "-std=c11")
THREADED_FLAGS = tuple(f if f != "-fopenmp-simd" else "-fopenmp" for f in FLAGS)
SOURCES = Path(__file__).resolve().parent
_lock = threading.Lock()
_loaded: dict[str, ctypes.CDLL | None] = {}
_declared: set[str] = set()          # libraries whose functions got their argument types
_threaded: set[str] = set()          # libraries built with -fopenmp (their loops use torch's threads)
_only: set[str] | None = None          # set by ``only``: these kernels and no others, whatever the environment
unavailable_reason: dict[str, str] = {}
DTYPES = (torch.float32, torch.bfloat16)   # what the kernels read and write


def enabled(name: str | None = None) -> bool:
    """Whether kernel ``name`` (any kernel, when None) may be used: ``DRIVEBET_KERNELS`` 1, on, true,
    yes or all -> every kernel; unset, 0, off, false, no or empty -> none; else a comma-separated
    list of the kernels to use (the others run as torch ops)."""
    if _only is not None:
        return bool(_only) if name is None else name in _only
    setting = os.environ.get("DRIVEBET_KERNELS", "0").strip().lower()
    if setting in ("1", "on", "true", "yes", "all"):
        return True
    if setting in ("0", "off", "false", "no", ""):
        return False
    chosen = {part.strip() for part in setting.split(",")}
    return bool(chosen) if name is None else name in chosen


def cache_dir() -> Path:
    if os.environ.get("DRIVEBET_KERNEL_CACHE"):
        return Path(os.environ["DRIVEBET_KERNEL_CACHE"])
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "drivebet" / "kernels"


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return name
    return None


@functools.cache
def _compiler_version(cc: str) -> str:
    return subprocess.run([cc, "--version"], capture_output=True, text=True, check=False).stdout


@functools.cache
def _cpu_flags() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return os.uname().machine


def torch_uses_libgomp() -> bool:
    """True where torch's intra-op threads are GNU OpenMP's and its libgomp is loaded in this process:
    a kernel built with ``-fopenmp`` then shares torch's thread pool."""
    if "OpenMP" not in torch.__config__.parallel_info():
        return False
    try:
        return "libgomp" in Path("/proc/self/maps").read_text()
    except OSError:
        return False


def _compile(cc: str, source: Path, flags: tuple[str, ...], target: Path) -> str | None:
    """Compile ``source`` into ``target`` (via a temporary name and a rename: processes starting
    together, data-parallel ranks, never load a half-written library); the compiler's error or None."""
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=target.parent)
    os.close(fd)
    try:
        done = subprocess.run([cc, *flags, "-o", tmp, str(source), "-lm"], capture_output=True, text=True, check=False)
        if done.returncode != 0:
            return f"{cc} failed on {source}: {done.stderr.strip()[-500:]}"
        os.replace(tmp, target)
        return None
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _build(name: str) -> ctypes.CDLL:
    source = SOURCES / f"{name}.c"
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) on PATH")
    texts = [source.read_text()] + [h.read_text() for h in sorted(SOURCES.glob("*.h"))]
    error = None
    for flags in ((THREADED_FLAGS, FLAGS) if torch_uses_libgomp() else (FLAGS,)):
        key = hashlib.sha256("\0".join([*texts, " ".join(flags), _compiler_version(cc), _cpu_flags()]).encode())
        target = cache_dir() / f"{name}-{key.hexdigest()[:16]}.so"
        if target.exists() or (error := _compile(cc, source, flags, target)) is None:
            if flags is THREADED_FLAGS:
                _threaded.add(name)
            return ctypes.CDLL(str(target))
    raise RuntimeError(error)


def threads(name: str) -> int:
    """The thread count to pass kernel ``name``: torch's intra-op count where it was built threaded, else 1."""
    return torch.get_num_threads() if name in _threaded else 1


def library(name: str, setup: Callable[[ctypes.CDLL], None] | None = None) -> ctypes.CDLL | None:
    """The compiled ``kernels/<name>.c``, or None (see the module docstring). ``setup`` (declaring
    the functions' argument types) runs once per library, at the first call that passes it.
    Cheap after the first call: callers ask on every use, so ``only`` takes effect at once."""
    if not enabled(name):
        return None
    if name not in _loaded:
        with _lock:
            if name not in _loaded:
                try:
                    _loaded[name] = _build(name)
                except (OSError, RuntimeError) as err:
                    _loaded[name] = None
                    unavailable_reason[name] = str(err)
    lib = _loaded[name]
    if lib is not None and setup is not None and name not in _declared:
        with _lock:
            if name not in _declared:
                setup(lib)
                _declared.add(name)
    return lib


def for_tensors(name: str, setup: Callable[[ctypes.CDLL], None], *tensors: torch.Tensor) -> ctypes.CDLL | None:
    """``library(name, setup)`` where every one of ``tensors`` is a CPU float32 / bfloat16 tensor, else None
    (the caller's torch version then runs: other devices, other dtypes)."""
    if all(t.device.type == "cpu" and t.dtype in DTYPES for t in tensors):
        return library(name, setup)
    return None


@contextmanager
def only(names: Iterable[str]) -> Iterator[None]:
    """Use just these kernels (the others as torch ops) inside the block: for A/B timings in one process."""
    global _only
    before, _only = _only, set(names)
    try:
        yield
    finally:
        _only = before


def names() -> list[str]:
    """Every kernel there is a source for."""
    return sorted(p.stem for p in SOURCES.glob("*.c"))


def describe() -> str:
    """One line for benchmarks: which kernels this process uses, or why none."""
    if not enabled():
        return "C kernels off (opt-in: DRIVEBET_KERNELS=1): torch ops"
    every = names()
    built = [n for n in every if library(n) is not None]
    missing = [f"{n} ({unavailable_reason.get(n, 'off by DRIVEBET_KERNELS')})" for n in every if n not in built]
    text = f"C kernels: {', '.join(n + ('' if n in _threaded else ' (1 thread)') for n in built) or 'none'}"
    return text + (f"; not built: {'; '.join(missing)}" if missing else "")
