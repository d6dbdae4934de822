"""Process memory settings for allocation-heavy numpy work (the sample builder)."""

from __future__ import annotations

import ctypes
import functools

import numpy as np

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3   # glibc mallopt parameters (malloc.h)
_KEEP_BYTES = 1 << 30


@functools.cache
def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed memory for reuse: blocks below 1 GiB come from the heap (not
    from fresh mmaps) and the heap is not trimmed below 1 GiB of free space. numpy's temporaries of
    a few hundred kB to a few MB, allocated and freed thousands of times by the builder, then reuse
    pages that are already mapped instead of faulting in zeroed ones each time (the default dynamic
    thresholds return such blocks to the kernel as soon as they are freed: ~300k page faults and
    1-2 s of system time per demo build). The process keeps its peak heap until it exits.

    Also stops numpy asking for transparent huge pages on its large arrays (``madvise``): with the
    kernel's THP defrag policy ``madvise`` (a common default) a huge-page fault on a machine whose
    free memory is fragmented compacts memory first, and a scene's dense arrays of tens of MB then
    cost up to 0.6 s of system time per build (4 kB pages: ~0.03 s per 100 MB, every time).

    Returns False where the C library is not glibc (malloc unchanged). Sets them once per process."""
    _numpy_huge_pages(False)
    try:
        mallopt = ctypes.CDLL(None).mallopt    # the C library the process runs on
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _KEEP_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, _KEEP_BYTES))


def _numpy_huge_pages(enabled: bool) -> bool | None:
    """Turn numpy's ``madvise(MADV_HUGEPAGE)`` of large arrays on or off (Linux); the previous setting,
    None where this numpy has no such switch."""
    switch = getattr(getattr(getattr(np, "_core", None), "multiarray", None), "_set_madvise_hugepage", None)
    return None if switch is None else bool(switch(enabled))
