"""Keep freed heap memory in the process instead of handing it back to the OS.

glibc returns the top of the heap to the OS whenever more than
M_TRIM_THRESHOLD bytes of it are free (dynamically ~2x the mmap threshold,
at most 64 MB). A step of a large scene allocates its measure columns afresh
(a 1,000-agent dense frame: 14 float32 columns of 1 M pairs, 56 MB) and frees
them when the sinks are done, so with the default every step faults its pages
in again. Measured on the 2-core machine (``bridge.benchmarks.engine.
pairs_per_second``, two alternating runs each): all measures on the dense frame
15.1-16.0 M pairs/s with this, 11.0-11.3 M without (page faults 68k vs 280k);
the 10k-agent highway step (200k pairs, 0.8 MB columns, which glibc's dynamic
threshold already keeps) is unchanged within noise (47-57 ms either way; see
docs/performance.md). The cost: up to ``limit`` bytes of freed memory stay
resident.

The service's entry points (the ``risknet`` command, campaign workers) call
:func:`retain_freed_heap` once; the library itself never does (importing
risknet leaves the allocator as the application set it). A MALLOC_TRIM_THRESHOLD_
in the environment wins, and on other C libraries this does nothing.

Kept freed memory fragments, though: the Parquet row groups' buffers (MBs,
allocated and freed every few dozen steps among long-lived small objects) left
holes that glibc cannot trim from the top, and a run's peak grew by 15-35 MiB
(docs/performance.md, "A run's memory"). So a run gives the free pages back once
per row group (:func:`give_back_freed_heap`, glibc's ``malloc_trim``): rarely
enough that the steps in between keep their pages.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import sys

# glibc's mallopt parameter numbers (malloc.h)
M_TRIM_THRESHOLD = -1
M_MMAP_THRESHOLD = -3
# Setting either turns off glibc's dynamic mmap threshold, so both are set: blocks
# up to 32 MB (glibc's largest mmap threshold on 64-bit) come from the heap, whose
# freed top is kept up to ``limit`` bytes. With the trim threshold alone, every
# block over 128 kB would be mmapped and unmapped again: more faults, not fewer.
MMAP_THRESHOLD = 32 << 20  # [bytes]
DEFAULT_LIMIT = 1 << 30  # [bytes]

_applied: int | None = None
_trim = None  # glibc's malloc_trim, once retain_freed_heap took effect


def retain_freed_heap(limit: int = DEFAULT_LIMIT) -> bool:
    """Keep up to ``limit`` freed bytes in the heap; True when it took effect."""
    global _applied, _trim
    if _applied is not None:
        return _applied == limit
    if not sys.platform.startswith("linux") or "MALLOC_TRIM_THRESHOLD_" in os.environ:
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt)
        return False
    mallopt.argtypes = (ctypes.c_int, ctypes.c_int)
    if mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD) != 1 or mallopt(M_TRIM_THRESHOLD, limit) != 1:
        return False
    _applied = int(limit)
    trim = getattr(libc, "malloc_trim", None)
    if trim is not None:
        trim.argtypes = (ctypes.c_size_t,)
        trim.restype = ctypes.c_int
        _trim = trim
    return True


def give_back_freed_heap() -> None:
    """Return the heap's free pages to the OS, where :func:`retain_freed_heap` keeps
    them (glibc's ``malloc_trim(0)``, which also releases whole free pages inside
    the heap); nothing otherwise."""
    if _trim is not None:
        _trim(0)


__all__ = ["DEFAULT_LIMIT", "give_back_freed_heap", "retain_freed_heap"]
