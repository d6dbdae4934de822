"""Process memory settings for allocation-heavy numpy work (the sample builder)."""

from __future__ import annotations

import ctypes
import functools

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3   # glibc mallopt parameters (malloc.h)
_KEEP_BYTES = 1 << 30


@functools.cache
def keep_freed_memory() -> bool:
    """Let glibc's malloc keep freed memory for reuse: blocks below 1 GiB come from the heap (not
    from fresh mmaps) and the heap is not trimmed below 1 GiB of free space. numpy's temporaries of
    a few hundred kB to a few MB, allocated and freed thousands of times by the builder, then reuse
    pages that are already mapped instead of faulting in zeroed ones each time (the default dynamic
    thresholds return such blocks to the kernel as soon as they are freed: ~300k page faults and
    1-2 s of system time per demo build). The process keeps its peak heap until it exits. Returns
    False where the C library is not glibc (nothing changes). Sets them once per process."""
    try:
        mallopt = ctypes.CDLL(None).mallopt    # the C library the process runs on
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, _KEEP_BYTES)) and bool(mallopt(_M_TRIM_THRESHOLD, _KEEP_BYTES))
